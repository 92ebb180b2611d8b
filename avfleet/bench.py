"""`avfleet bench [--quick] [--json PATH] [--out docs/BENCHMARKS.md]`: every speed figure of the product.

Measures, on this machine, one section after the other (each speed also as a ratio to its baseline,
measured in the same run):

1. simulation: true libsumo stepping (every AV on IDM, no observations: ``bench_libsumo``) against the
   IDM baseline through ``MergeSimulation`` (observations read every step, as a policy would);
2. evaluation: ``avfleet eval`` of the bundled policy per vehicle (each AV alone, as the fleet decides)
   and batched (one forward over all AVs), against the IDM baseline;
3. training: PPO iterations of a copy of the bundled default's training run against libsumo in one
   process and in one process per core side by side;
4. the fleet per mode (processes, threads, hybrid) on merge2 in lockstep against the per-vehicle
   evaluation of the same episode: wall time and ratio, parity, control latency p50/p99, fleet ready
   time, memory per controller, CPU per AV-step;
5. scaling: merge2 and its dense presets (2x, 4x, 8x the AVs on the road) through the hybrid fleet:
   AVs on the road, bridge step time, CPU per AV-step, latency and the real-time factor reached.
   Its AVs are driven by the FollowerStopper (``SCALING_DRIVER``): the merge2 policy holds the dense
   presets' AVs back at their entrances (docs/scenario.md), so it would not put their AVs on the road.

Repeated sections report medians. The targets (docs/BENCHMARKS.md) are checked at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from avfleet import bench_ray, bench_training, fleet_options
from avfleet.bench_libsumo import libsumo_episode, libsumo_parallel
from avfleet.bench_load import LoadWatch
from fleet_contract import report

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "docs" / "BENCHMARKS.md"
# The bundled default's own training run: its weights, optimiser state and settings.
TRAINING_RUN = REPO / "checkpoints" / "demand" / "merge2_attention_s0"
SCALING = ("merge2", "merge2-x2", "merge2-x4", "merge2-x8")


@dataclass(frozen=True)
class Plan:
    """How much of each section to run: --quick is the same sections with fewer repeats and shorter episodes."""
    repeats: int
    fleet_repeats: int
    train_iterations: int
    scaling_horizon: int | None  # None: the scenario's

    @classmethod
    def of(cls, quick: bool) -> Plan:
        return cls(2, 1, 3, 400) if quick else cls(5, 3, 6, None)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="measure every speed figure and write docs/BENCHMARKS.md",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true",
                   help="fewer repeats and shorter dense episodes (under 10 minutes on 2 cores)")
    p.add_argument("--out", default=str(DEFAULT_OUT), metavar="MD",
                   help=f"the report to write (default {DEFAULT_OUT.relative_to(REPO)})")
    p.add_argument("--json", metavar="PATH", help="also write every figure as JSON")
    p.add_argument("--compare", metavar="JSON",
                   help="an earlier run's --json: the report gives every headline figure beside it, as a ratio")
    p.add_argument("--sections", default="sim,eval,train,fleet,scaling",
                   help="comma list of sections to run (default all: sim,eval,train,fleet,scaling)")
    p.add_argument("--policy", default=str(fleet_options.DEFAULT_POLICY), metavar="CKPT",
                   help="the policy of the eval and fleet sections (default the bundled one)")
    p.add_argument("--scenario", default="merge2",
                   help="the scenario of the sim, eval and fleet sections (default merge2; scaling runs merge2 and "
                        "its dense presets)")
    p.add_argument("--pool", type=fleet_options.bounded_int(1, fleet_options.PROCESS_MAX), default=20,
                   help="controller slots of the eval and fleet sections (default 20, as avfleet run)")
    p.add_argument("--training-run", default=str(TRAINING_RUN), metavar="DIR",
                   help="the training run whose copy the train section times (default the bundled default's, "
                        f"{TRAINING_RUN.relative_to(REPO)})")
    p.add_argument("--domain-id", type=fleet_options.bounded_int(0, fleet_options.DOMAIN_ID_MAX),
                   help="ROS_DOMAIN_ID of the fleet runs (default: the environment's, else 0)")
    p.add_argument("--ray-address", metavar="HOST:PORT",
                   help="the Ray cluster of the ray section (rollouts with 1, 2 and 4 Ray actors; not in the default "
                        "sections)")
    p.set_defaults(func=run)


# -- 1. simulation -----------------------------------------------------------------------------------

def idm_episode(cfg) -> dict:
    """What `avfleet baseline` runs, reading every AV's observation each step as a policy would."""
    from merge_scenario import MergeSimulation

    w0, c0 = time.perf_counter(), time.process_time()
    sim = MergeSimulation(cfg)
    sim.reset()
    while not sim.done:
        sim.observations()
        sim.step(None)
    m = sim.metrics()
    sim.close()
    return {"wall_s": time.perf_counter() - w0, "cpu_s": time.process_time() - c0, "steps": cfg.horizon,
            "arrivals": m.arrivals, "mean_avs": m.mean_avs}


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
    from avfleet.agent_cmd import load_policy
    from fleet_control.comms import CommConfig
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
    run = bench_training.read_run(run_dir)
    episodes = 4 if plan.repeats < 5 else 8
    one = libsumo_parallel(run.config.scenario, episodes, 1)
    every = libsumo_parallel(run.config.scenario, episodes, cores)
    train = bench_training.train_copy(run, plan.train_iterations)
    return {"run": _shown(run_dir), "scenario": run.config.scenario, "cores": cores,
            "libsumo_one_process": one, "libsumo_all_cores": every,
            "train": train, "ratio": train["steps_per_s"] / every["steps_per_s"]}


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
            from avfleet import processes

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


# -- targets and the report ----------------------------------------------------------------------------

def targets(res: dict) -> list[tuple[str, str, bool | None]]:
    """(target, measured, met) of issue-level goals; None where the section did not run. A figure
    from a section measured on a loaded machine says so beside its value."""
    out = []
    fleet = res.get("fleet", {}).get("modes", {}).get("processes")
    scale = res.get("scaling", {})

    def measured(section: str, text: str) -> str:
        loaded = res.get("load", {}).get(section, {}).get("loaded")
        return f"{text} (loaded machine)" if loaded else text

    if fleet:
        out.append((f"control latency p99 < 20 ms at merge2 size ({res['fleet']['scenario']}, processes mode, "
                    f"pool {res['fleet']['pool']})",
                    measured("fleet", f"{fleet['latency_p99_ms']:.1f} ms"), fleet["latency_p99_ms"] < 20))
    if "merge2-x4" in scale:
        p99 = scale["merge2-x4"]["latency_ms"]["p99"]
        out.append(("control latency p99 < 50 ms at 4x (merge2-x4)", measured("scaling", f"{p99:.1f} ms"), p99 < 50))
    if "merge2-x8" in scale:
        rtf = scale["merge2-x8"]["real_time_factor"]
        out.append(("lockstep at 8x at least 10x real time (merge2-x8)", measured("scaling", f"{rtf:.1f}x"),
                    rtf >= 10))
    if "merge2-x4" in scale and "merge2" in scale:
        a, b = scale["merge2-x4"]["cpu_per_av_step_ms"], scale["merge2"]["cpu_per_av_step_ms"]
        out.append(("CPU per AV-step at 4x no more than at 1x",
                    measured("scaling", f"{a:.2f} against {b:.2f} ms ({a / b:.2f}x)"), a <= b))
    if "train" in res:
        r = res["train"]["ratio"]
        out.append((f"training at least 50% of libsumo on all {res['train']['cores']} cores",
                    measured("train", f"{100 * r:.0f}%"), r >= 0.5))
    return out


def headline(res: dict) -> dict[str, float]:
    """The figures a rerun is compared on (``--compare``), by name."""
    out = {}
    for key in ("libsumo", "idm"):
        if "sim" in res:
            out[f"simulation: {key} steps/s"] = res["sim"][key]["steps_per_s"]
    for key in ("per_vehicle", "batched"):
        if "eval" in res:
            out[f"eval {key.replace('_', ' ')}: s per episode"] = res["eval"][key]["wall_s"]
    if "train" in res:
        out["training: steps/s"] = res["train"]["train"]["steps_per_s"]
        out["training: share of libsumo on all cores"] = res["train"]["ratio"]
    for name, r in res.get("fleet", {}).get("modes", {}).items():
        out[f"fleet {name}: episode s"] = r["wall_s"]
        out[f"fleet {name}: p99 ms"] = r["latency_p99_ms"]
        out[f"fleet {name}: CPU per AV-step ms"] = r["cpu_per_av_step_ms"]
    for name, r in res.get("scaling", {}).items():
        out[f"{name}: step wall ms"] = r["step_wall_ms"]
        out[f"{name}: CPU per AV-step ms"] = r["cpu_per_av_step_ms"]
        out[f"{name}: p99 ms"] = r["latency_ms"]["p99"]
        out[f"{name}: real-time factor"] = r["real_time_factor"]
    return {k: v for k, v in out.items() if v is not None}


def comparison(res: dict, earlier: dict, name: str) -> list[str]:
    """The report's table of ``res``'s headline figures against those of ``earlier`` (another run's JSON)."""
    now, then = headline(res), headline(earlier)
    shared = [k for k in now if then.get(k)]
    if not shared:
        return []
    ratios = [now[k] / then[k] for k in shared]
    spread = sorted(max(r, 1 / r) - 1 for r in ratios)  # symmetric: a halving counts as a doubling
    lines = [f"## Against an earlier run ({name})", "",
             f"The earlier run's load average at its start: "
             f"{', '.join(f'{x:.2f}' for x in earlier['machine']['loadavg_start'])}. Of {len(shared)} figures, "
             f"half moved less than {100 * statistics.median(spread):.0f}%, and the most {100 * spread[-1]:.0f}%.", "",
             "| figure | this run | earlier | ratio |", "|---|---|---|---|"]
    g = lambda v: f"{v:.0f}" if abs(v) >= 100 else f"{v:.3g}"  # noqa: E731
    lines += [f"| {k} | {g(now[k])} | {g(then[k])} | {r:.2f} |" for k, r in zip(shared, ratios)]
    return lines + [""]


def machine() -> dict:
    import libsumo
    import torch

    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.machine())
    mem = int(Path("/proc/meminfo").read_text().split()[1]) / 2**20
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gib": round(mem, 1), "python": platform.python_version(),
            "sumo": libsumo.getVersion()[1].removeprefix("SUMO "), "torch": torch.__version__,
            "kernel": platform.release(), "loadavg_start": os.getloadavg()}


def _shown(path: Path) -> str:
    """A path as a user of the repository would type it."""
    path = path.resolve()
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


# The report's hand-written part: kept from the file being replaced, from this heading to the end.
NOTES_HEADING = "## Where the time goes"


def kept_notes(out: Path) -> str:
    text = out.read_text() if out.exists() else ""
    return text[text.index(NOTES_HEADING):] if NOTES_HEADING in text else ""


def load_note(res: dict, section: str) -> list[str]:
    """The line under a section's table: the machine's load around it, and a flag when it was loaded."""
    load = res.get("load", {}).get(section)
    if load is None:
        return []
    line = (f"Load: average {load['loadavg_before']:.2f} before, {load['loadavg_after']:.2f} after; threads of other "
            f"processes runnable: {load['others_runnable_mean']:.1f} on average (at most "
            f"{load['others_runnable_max']}) on {load['cores']} cores.")
    if load["loaded"]:
        line += (" **Measured on a loaded machine (above the cores' count): these figures are not results; "
                 "rerun on a quiet machine.**")
    return ["", line]


def markdown(res: dict, command: str, notes: str = "", compared: list[str] = ()) -> str:
    f = lambda v, d=2: "n/a" if v is None else f"{v:.{d}f}"  # noqa: E731
    m = res["machine"]
    lines = ["# Benchmarks", "",
             f"Written by `{command}` (medians of repeated runs where a section repeats; every speed beside its",
             "baseline measured in the same run). Rerun it to refresh this file; `--compare` an earlier run's JSON",
             "gives every headline figure beside that run's, which shows how far they move between runs on this",
             f"machine. The section \"{NOTES_HEADING[3:]}\" at the end is written by",
             "hand, each figure with its command, and kept when the file is rewritten.", "",
             f"Machine: {m['cpu']}, {m['cores']} cores, {m['memory_gib']} GiB; Linux {m['kernel']}; Python "
             f"{m['python']}, SUMO {m['sumo']}, torch {m['torch']}; load average at the start "
             f"{', '.join(f'{x:.2f}' for x in m['loadavg_start'])}, at the end "
             f"{', '.join(f'{x:.2f}' for x in res['loadavg_end'])}. Plan: {res['plan']}.", ""]
    if "sim" in res:
        s = res["sim"]
        lines += [f"## Simulation ({res['scenario']}, one episode of {s['libsumo']['runs'][0]['steps']} control steps)",
                  "",
                  "| run | wall s | CPU s | control steps/s | vs libsumo |", "|---|---|---|---|---|"]
        for name, key in (("libsumo (IDM, no observations)", "libsumo"),
                          ("IDM baseline through MergeSimulation", "idm")):
            lines.append(f"| {name} | {f(s[key]['wall_s'], 3)} | {f(s[key]['cpu_s'], 3)} | "
                         f"{s[key]['steps_per_s']:.0f} | {s[key]['wall_s'] / s['libsumo']['wall_s']:.2f}x time |")
        lines += [*load_note(res, "sim"), ""]
    if "eval" in res:
        e = res["eval"]
        base = res.get("sim", {}).get("idm")
        lines += [f"## Evaluation (`avfleet eval --policy {res['policy']}`, {res['scenario']} seed 0)", "",
                  "| evaluation | wall s per episode | control steps/s | vs IDM baseline |", "|---|---|---|---|"]
        for name, key in (("per vehicle (each AV decides alone, as the fleet)", "per_vehicle"),
                          ("batched (one forward over all AVs)", "batched")):
            ratio = f"{e[key]['wall_s'] / base['wall_s']:.2f}x time" if base else "n/a"
            lines.append(f"| {name} | {f(e[key]['wall_s'], 3)} | {e[key]['steps_per_s']:.0f} | {ratio} |")
        lines += [*load_note(res, "eval"), ""]
    if "train" in res:
        t = res["train"]
        lines += ["## Training throughput", "",
                  f"PPO iterations of a copy of `{t['run']}` (the bundled default's run: its weights, optimiser",
                  f"state and settings), {t['train']['steady_iterations']} timed after one warm-up iteration, against",
                  f"libsumo stepping {t['scenario']} with every AV on IDM (`bench_libsumo`), in one process and in",
                  f"{t['cores']} at once (every core).", "",
                  "| what | env steps/s | vs libsumo on all cores |", "|---|---|---|",
                  f"| libsumo, 1 process | {t['libsumo_one_process']['steps_per_s']:.0f} | "
                  f"{t['libsumo_one_process']['steps_per_s'] / t['libsumo_all_cores']['steps_per_s']:.2f} |",
                  f"| libsumo, {t['cores']} processes | {t['libsumo_all_cores']['steps_per_s']:.0f} | 1.00 |",
                  f"| training (2 rollout workers + PPO update) | {t['train']['steps_per_s']:.0f} | "
                  f"**{100 * t['ratio']:.0f}%** |", "",
                  f"Per iteration: collection {t['train']['collect_s_per_iter']:.2f} s, update "
                  f"{t['train']['update_s_per_iter']:.2f} s.", *load_note(res, "train"), ""]
    if "fleet" in res:
        fl = res["fleet"]
        lines += [f"## The fleet per mode ({fl['scenario']}, pool {fl['pool']}, lockstep, seed 0)", "",
                  f"Against the per-vehicle evaluation of the same episode ({f(fl['eval_per_vehicle_wall_s'], 3)} s).",
                  "CPU per AV-step: the bridge's and every controller process's CPU from \"fleet ready\" to the end,",
                  "over the AV-steps the fleet was asked to control. Memory: each controller process's RSS and PSS",
                  "(its share of pages shared with the fork server and the other controllers) per controller node.", "",
                  "| mode | episode s | vs eval | p50 ms | p99 ms | ready s | CPU per AV-step ms | RSS / PSS MiB per "
                  "controller | same metrics as eval |", "|---|---|---|---|---|---|---|---|---|"]
        for name, r in fl["modes"].items():
            mem = r["memory_kib_per_controller"]
            mem_s = "n/a" if not mem else f"{mem['rss'] / 1024:.0f} / {mem['pss'] / 1024:.0f}"
            lines.append(f"| {name} | {f(r['wall_s'])} | {f(r['ratio_to_eval'])}x | {f(r['latency_p50_ms'], 1)} | "
                         f"{f(r['latency_p99_ms'], 1)} | {f(r['fleet_ready_s'], 1)} | {f(r['cpu_per_av_step_ms'])} | "
                         f"{mem_s} | {'yes' if r['parity'] else '**no**'} |")
        lines += [*load_note(res, "fleet"), ""]
    if "scaling" in res:
        lines += ["## Scaling (hybrid fleet, lockstep, seed 0)", "",
                  "Merge2 and its dense presets (docs/scenario.md, \"Highways with several merges\"); a slot for the",
                  f"most AVs seen at once under IDM, in {SCALING_PROCESSES} controller processes, each AV driven by",
                  f"`{' '.join(SCALING_DRIVER)}` through its controller node (the merge2 policy holds the dense",
                  "presets' AVs at their entrances, so they would not be on the road). Real-time factor: simulated",
                  "seconds per wall-clock second (one control step is one simulated second).", "",
                  "| scenario | steps | AVs on the road (mean) | pool / per process | step wall ms | bridge CPU "
                  "ms/step | CPU per AV-step ms | p50 ms | p99 ms | real-time factor |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for name, r in res["scaling"].items():
            lines.append(f"| {name} | {r['steps']} | {r['mean_avs']:.1f} | {r['pool']} / {r['nodes_per_process']} | "
                         f"{f(r['step_wall_ms'], 1)} | {f(r['bridge_cpu_per_step_ms'])} | "
                         f"{f(r['cpu_per_av_step_ms'])} | "
                         f"{f(r['latency_ms']['p50'], 1)} | {f(r['latency_ms']['p99'], 1)} | "
                         f"{f(r['real_time_factor'], 1)}x |")
        lines += [*load_note(res, "scaling"), ""]
    if "ray" in res:
        lines += [*bench_ray.markdown(res["ray"]), *load_note(res, "ray"), ""]
    lines += ["## Targets", "", "| target | measured | met |", "|---|---|---|"]
    lines += [f"| {t} | {v} | {'yes' if ok else '**no**'} |" for t, v, ok in res["targets"]]
    lines += ["", *compared] if compared else []
    text = "\n".join(lines) + "\n"
    return text + ("\n" + notes if notes else "")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from avfleet.commandline import CommandError
    from merge_scenario import ScenarioError, get_scenario

    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = set(sections) - {"sim", "eval", "train", "fleet", "scaling", "ray"}
    if unknown:
        raise CommandError(f"--sections: unknown {', '.join(sorted(unknown))}; known: sim, eval, train, fleet, "
                           "scaling, ray")
    if "ray" in sections and not args.ray_address:
        raise CommandError("--sections ray: give the cluster with --ray-address HOST:PORT")
    out = Path(args.out)
    if not out.parent.is_dir():
        raise CommandError(f"--out: directory {out.parent} does not exist")
    if args.json:
        fleet_options.json_path(args.json)
    earlier = None
    if args.compare:
        try:
            earlier = json.loads(Path(args.compare).read_text())
            headline(earlier)
            earlier["machine"]["loadavg_start"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise CommandError(f"--compare {args.compare}: not the JSON of an avfleet bench run ({e})") from None
    from avfleet.agent_cmd import load_policy

    load_policy(args.policy)  # a bad checkpoint is refused before anything runs
    plan = Plan.of(args.quick)
    try:
        cfg = get_scenario(args.scenario, seed=0)
    except ScenarioError as e:
        raise CommandError(str(e)) from None
    run_dir = Path(args.training_run)
    if {"train", "ray"} & set(sections) and not (run_dir / "trainer_state.pt").is_file():
        raise CommandError(f"--training-run: {run_dir} is not a training run folder (no trainer_state.pt)")
    res: dict = {"machine": machine(), "plan": ("quick: " if args.quick else "full: ") + repr(plan),
                 "scenario": cfg.name, "policy": _shown(Path(args.policy))}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="avfleet-bench-") as d, \
            tqdm(total=len(sections), unit="section", desc="bench") as bar:
        work = Path(d)
        sections_run = {
            "sim": lambda: section_sim(plan, cfg),
            "eval": lambda: section_eval(plan, cfg, args.policy, args.pool),
            "train": lambda: section_train(plan, run_dir),
            "fleet": lambda: section_fleet(plan, cfg, args.policy, args.pool, work, args.domain_id,
                                           res.get("eval", {}).get("per_vehicle")),
            "scaling": lambda: section_scaling(plan, work, args.domain_id),
            "ray": lambda: bench_ray.section_ray(args.ray_address, bench_training.read_run(run_dir),
                                                 2 * plan.repeats, res.get("train", {}).get("train", {}).get(
                                                     "update_s_per_iter")),
        }
        for name in sections:
            bar.set_postfix_str(name)
            with LoadWatch() as load:
                res[name] = sections_run[name]()
            res.setdefault("load", {})[name] = load.to_dict()
            bar.update()
    res["wall_s"] = time.perf_counter() - t0
    res["targets"] = targets(res)
    res["loadavg_end"] = os.getloadavg()
    command = " ".join(["avfleet bench", *sys.argv[2:]]) if sys.argv[1:2] == ["bench"] else "avfleet bench"
    compared = comparison(res, earlier, _shown(Path(args.compare))) if earlier else []
    out.write_text(markdown(res, command, kept_notes(out), compared))
    print(markdown(res, command, compared=compared))
    print(f"wrote {out} in {res['wall_s']:.0f} s")
    if args.json:
        report.write_json(args.json, res)
    return 0
