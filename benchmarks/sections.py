"""The sections of `avfleet bench`, each measuring one speed figure against its baseline in the same
run: simulation, evaluation, training, the fleet per mode, and scaling to the dense presets (what
each measures: avfleet/bench.py's docstring and docs/BENCHMARKS.md)."""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from benchmarks import training_copy
from benchmarks.libsumo_episodes import libsumo_episode, libsumo_parallel
from fleet_launch import fleet_options

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "docs" / "BENCHMARKS.md"
# The periodic default's own training run (the bundled default's is a study's logs): its weights,
# optimiser state and settings.
TRAINING_RUN = REPO / "checkpoints" / "demand" / "merge2_attention_s0"
SCALING = ("merge2", "merge2-x2", "merge2-x4", "merge2-x8")


def shown(path: Path) -> str:
    """A path as a user of the repository would type it."""
    path = path.resolve()
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


@dataclass(frozen=True)
class Plan:
    """How much of each section to run: --quick is the same sections with fewer repeats and shorter episodes."""
    repeats: int
    fleet_repeats: int
    train_iterations: int
    scaling_horizon: int | None  # None: the scenario's
    overhead_repeats: int  # each context's episodes through libsumo and MergeSimulation (overhead section)

    @classmethod
    def of(cls, quick: bool) -> Plan:
        return cls(2, 1, 3, 400, 2) if quick else cls(5, 3, 6, None, 7)


# -- 1. simulation -----------------------------------------------------------------------------------

def idm_episode(cfg, command_all: bool = False) -> dict:
    """What `avfleet baseline` runs, reading every AV's observation each step as a policy would.
    ``command_all``: every AV also gets an action each step, as under a policy (a proportional pull
    towards 15 m/s, which the simulation clips): different traffic, so its arrivals differ from libsumo's."""
    from merge_scenario import MergeSimulation

    w0, c0 = time.perf_counter(), time.process_time()
    sim = MergeSimulation(cfg)
    sim.reset()
    while not sim.done:
        obs = sim.observations()
        sim.step({vid: 0.5 * (15.0 - o.speed) for vid, o in obs.items()} if command_all else None)
    m = sim.metrics()
    sim.close()
    return {"wall_s": time.perf_counter() - w0, "cpu_s": time.process_time() - c0, "steps": cfg.horizon,
            "arrivals": m.arrivals, "mean_avs": m.mean_avs, "mean_vehicles": m.mean_vehicles}


def section_sim(plan: Plan, cfg) -> dict:
    libsumo_episode(cfg), idm_episode(cfg)  # warm the file cache, imports and page cache
    lib, idm = [], []
    for _ in range(plan.repeats):  # alternating, so a slow moment of the machine hits both
        lib.append(libsumo_episode(cfg))
        idm.append(idm_episode(cfg))
    if lib[0]["arrivals"] != idm[0]["arrivals"]:
        raise RuntimeError(f"libsumo and MergeSimulation ran different traffic: {lib[0]['arrivals']} and "
                           f"{idm[0]['arrivals']} arrivals")
    return {"libsumo": _rate(lib), "idm": _rate(idm)}


def _rate(runs: list[dict]) -> dict:
    wall = statistics.median(r["wall_s"] for r in runs)
    return {"runs": runs, "wall_s": wall, "cpu_s": statistics.median(r["cpu_s"] for r in runs),
            "steps_per_s": runs[0]["steps"] / wall}


# -- 2. evaluation -----------------------------------------------------------------------------------

def section_eval(plan: Plan, cfg, policy_path: str, pool: int = 20) -> dict:
    from fleet_control.comms import CommConfig
    from fleet_launch.drivers import load_policy
    from training.envs import EnvSpec
    from training.evaluate import evaluate

    policy = load_policy(policy_path)
    spec = EnvSpec(cfg.name, {"seed": cfg.seed})
    out = {}
    for name, fleet in (("per_vehicle", (pool, CommConfig())), ("batched", None)):
        evaluate(policy, spec, 1, cfg.seed, fleet=fleet)  # warm-up
        runs = []
        for _ in range(plan.repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            res = evaluate(policy, spec, 1, cfg.seed, fleet=fleet)
            runs.append({"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
                         "steps": res["episodes"][0]["steps"]})
        out[name] = _rate(runs) | {"episode": res["episodes"][0]}
    return out


# -- 3. training ---------------------------------------------------------------------------------------

def section_train(plan: Plan, run_dir: Path) -> dict:
    cores = os.cpu_count() or 1
    run = training_copy.read_run(run_dir)
    episodes = 4 if plan.repeats < 5 else 8
    one = libsumo_parallel(run.config.scenario, episodes, 1)
    every = libsumo_parallel(run.config.scenario, episodes, cores)
    # today's default update, and the one the run was trained with where that differs, on the same weights
    update = training_copy.default_update(run)
    train = training_copy.train_copy(run, plan.train_iterations, update=update)
    own = training_copy.train_copy(run, plan.train_iterations) if update else None
    return {"run": shown(run_dir), "scenario": run.config.scenario, "cores": cores,
            "libsumo_one_process": one, "libsumo_all_cores": every,
            "train": train, "ratio": train["steps_per_s"] / every["steps_per_s"], "run_update": own}


# -- 4 and 5. the fleet --------------------------------------------------------------------------------

def cpu_seconds(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def memory_kib(pid: int) -> tuple[int, int] | None:
    """(RSS, PSS) in KiB: controllers forked from one fork server share most of their pages, which RSS
    counts in every process and PSS divides among them."""
    try:
        rollup = Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()
    except OSError:
        return None
    vals = {line.split(":")[0]: int(line.split()[1]) for line in rollup[1:] if line.split()[1].isdigit()}
    return vals.get("Rss", 0), vals.get("Pss", 0)


def fleet_run(out: Path, scenario: str, pool: int, driver: tuple[str, ...], *, mode: tuple[str, ...],
              horizon: int | None = None, seed: int = 0, domain_id: int | None = None) -> dict:
    """One `avfleet run` in lockstep, its processes watched through /proc: CPU from "fleet ready" to the
    end per process, and each controller process's memory, sampled every 0.5 s (the last sample)."""
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("pids.json", "bridge.log", "results.json"):
        (out / stale).unlink(missing_ok=True)
    cmd = [str(Path(sys.executable).with_name("avfleet")), "run", "--scenario", scenario, "--pool", str(pool),
           *driver, "--seed", str(seed), "--out", str(out), *mode]
    if horizon is not None:
        cmd += ["--horizon", str(horizon)]
    if domain_id is not None:
        cmd += ["--domain-id", str(domain_id)]
    launcher = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    pids: dict[str, int] = {}
    last: dict[str, float] = {}
    at_ready: dict[str, float] | None = None
    memory: dict[str, tuple[int, int]] = {}
    ready_at = None
    try:
        while launcher.poll() is None:
            if not pids and (out / "pids.json").exists():
                try:
                    j = json.loads((out / "pids.json").read_text())
                    pids = {"bridge": j["bridge"]} | {f"agents {k}": v for k, v in j["agents"].items()}
                except (json.JSONDecodeError, KeyError):
                    pass  # still being written
            for name, pid in pids.items():
                if (c := cpu_seconds(pid)) is not None:
                    last[name] = c  # the last reading before the process exits
            if at_ready is None and pids and "fleet ready" in (out / "bridge.log").read_text():
                at_ready, ready_at = dict(last), time.monotonic()
            if ready_at is not None and time.monotonic() >= ready_at:  # every 0.5 s while the episode runs
                ready_at += 0.5
                sample = {k: m for k, pid in pids.items() if k != "bridge" and (m := memory_kib(pid))}
                if len(sample) == len(pids) - 1:
                    memory = sample
            time.sleep(0.05)
    finally:
        if launcher.poll() is None:
            from fleet_launch import processes

            processes.stop(launcher, grace_s=20)
    if launcher.returncode != 0 or at_ready is None:
        err = launcher.stderr.read().decode()[-2000:]
        raise RuntimeError(f"avfleet run failed (exit {launcher.returncode}): {err}")
    res = json.loads((out / "results.json").read_text())
    used = {k: last[k] - at_ready.get(k, 0.0) for k in last}
    steps = sum(ep["steps"] for ep in res["episodes"])
    av_steps = res["commands_applied"] + res["commands_missing"]
    nodes = sum(_slots(k) for k in memory)
    cfg = fleet_options.scenario_config(argparse.Namespace(scenario=scenario, set=[], seed=seed, horizon=horizon))
    return {
        "scenario": scenario, "pool": pool, "mode": " ".join(mode), "wall_s": res["wall_s"], "steps": steps,
        "av_steps": av_steps, "avs_uncontrolled": res["avs_uncontrolled"],
        "mean_avs": statistics.fmean(ep["mean_avs"] for ep in res["episodes"]),
        "latency_ms": res["control_latency_ms"], "fleet_ready_s": res["fleet_ready_s"],
        "cpu_s": used, "cpu_total_s": sum(used.values()),
        "cpu_per_av_step_ms": 1e3 * sum(used.values()) / max(av_steps, 1),
        "bridge_cpu_per_step_ms": 1e3 * used.get("bridge", 0.0) / steps,
        "step_wall_ms": 1e3 * res["wall_s"] / steps,
        "real_time_factor": steps * cfg.control_dt / res["wall_s"],
        "memory_kib_per_controller": None if not nodes else {
            "rss": sum(m[0] for m in memory.values()) / nodes, "pss": sum(m[1] for m in memory.values()) / nodes},
        "episode": res["episodes"][0],
    }


def _slots(name: str) -> int:
    """'agents 4-7' -> 4 nodes, 'agents 3' -> 1."""
    group = name.split(" ", 1)[1]
    lo, _, hi = group.partition("-")
    return int(hi or lo) - int(lo) + 1


FLEET_MODES = {"processes": ("--mode", "processes"), "threads": ("--mode", "threads"),
               "hybrid (5 per process)": ("--mode", "processes", "--nodes-per-process", "5")}


def section_fleet(plan: Plan, cfg, policy: str, pool: int, work: Path, domain_id: int | None,
                  per_vehicle: dict | None) -> dict:
    from merge_scenario.metrics import METRIC_KEYS

    if per_vehicle is None:
        per_vehicle = section_eval(plan, cfg, policy, pool)["per_vehicle"]
    rows = {}
    for name, mode in FLEET_MODES.items():
        runs = [fleet_run(work / f"fleet_{i}", cfg.name, pool, ("--policy", policy), mode=mode, seed=cfg.seed,
                          domain_id=domain_id)
                for i in range(plan.fleet_repeats)]
        def med(key, runs=runs):
            return statistics.median(r[key] for r in runs)

        rows[name] = {
            "runs": runs, "wall_s": med("wall_s"), "ratio_to_eval": med("wall_s") / per_vehicle["wall_s"],
            "latency_p50_ms": statistics.median(r["latency_ms"]["p50"] for r in runs),
            "latency_p99_ms": statistics.median(r["latency_ms"]["p99"] for r in runs),
            "fleet_ready_s": med("fleet_ready_s"), "cpu_per_av_step_ms": med("cpu_per_av_step_ms"),
            "memory_kib_per_controller": runs[-1]["memory_kib_per_controller"],
            "parity": all(r["episode"][k] == per_vehicle["episode"][k] for r in runs for k in METRIC_KEYS),
        }
    return {"scenario": cfg.name, "pool": pool, "eval_per_vehicle_wall_s": per_vehicle["wall_s"], "modes": rows}


SCALING_PROCESSES = 4  # controller processes of every scaling run: the table compares like with like


def scaling_pool(scenario: str) -> tuple[int, int]:
    """(pool, nodes per process) for a preset: a slot for the most AVs seen at once under IDM (the
    scenario's num_rl, at least 20), in SCALING_PROCESSES processes."""
    from merge_scenario import get_scenario

    pool = max(get_scenario(scenario).num_rl, 20)
    return pool, -(-pool // SCALING_PROCESSES)


SCALING_DRIVER = ("--controller", "follower-stopper")


def section_scaling(plan: Plan, work: Path, domain_id: int | None) -> dict:
    rows = {}
    for scenario in SCALING:
        pool, k = scaling_pool(scenario)
        rows[scenario] = fleet_run(work / f"scale_{scenario}", scenario, pool, SCALING_DRIVER,
                                   mode=("--mode", "processes", "--nodes-per-process", str(k)),
                                   horizon=plan.scaling_horizon, domain_id=domain_id) | {"nodes_per_process": k}
    return rows
