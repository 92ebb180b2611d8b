#!/usr/bin/env python
"""Training throughput against raw SUMO stepping of the same scenario, measured in one run.

    .venv/bin/python scripts/bench_training.py --scenario merge0 --arch attention --json bench.json

Measures, one after the other on this machine:
  raw_1proc    one process stepping the scenario with every AV on IDM (no policy, no observations),
               timed first and again last; the faster of the two is the baseline
  raw_2proc    two such processes at once (the ceiling for two rollout workers on this machine)
  rollout      the trainer's 2 rollout workers running episodes with the policy (collection only)
  train        full PPO iterations with 2 workers: collection + update, steady state (the first
               iteration, which includes torch.compile, is reported separately and not averaged)
All figures are environment (control) steps per second. The ratios are against raw_1proc.

An untrained policy keeps many more AVs on the road than a trained one (merge2: about 11 against
5), and the update's cost grows with the AV count. ``--from-run runs/train/NAME`` times the
rollouts and iterations of a copy of that training run instead (its weights, optimiser state and
settings, resumed in a temporary folder; the run itself is not touched): the throughput of that
stage of training. It also prints the run's own whole-run throughput from its progress.csv
(every iteration it logged, the untrained first ones included) against the raw SUMO measured
now: that figure was timed when the run trained, with the code of that day.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, NamedTuple


def _raw(scenario: str, episodes: int, seed0: int, overrides: dict, q=None) -> dict:
    from merge_scenario import MergeSimulation, get_scenario

    sim = MergeSimulation(get_scenario(scenario, **overrides))
    steps = 0
    t = time.perf_counter()
    for i in range(episodes):
        steps += sim.run_episode(None, seed0 + i).steps
    dt = time.perf_counter() - t
    sim.close()
    res = {"steps": steps, "wall_s": dt, "steps_per_s": steps / dt}
    if q is not None:
        q.put(res)
    return res


def raw_parallel(scenario: str, episodes: int, overrides: dict, procs: int = 2) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    ps = [ctx.Process(target=_raw, args=(scenario, episodes, 1000 + 100 * k, overrides, q)) for k in range(procs)]
    t = time.perf_counter()
    for p in ps:
        p.start()
    res = [q.get() for _ in ps]
    for p in ps:
        p.join()
    dt = time.perf_counter() - t  # includes process start-up (~2 s of imports): report both
    steps = sum(r["steps"] for r in res)
    return {"steps": steps, "wall_s": dt, "steps_per_s": sum(r["steps_per_s"] for r in res),
            "steps_per_s_incl_startup": steps / dt}


class Run(NamedTuple):
    """A training run folder, read once: its settings, policy architecture and trainer state."""
    path: Path
    config: Any    # training.ppo.PPOConfig
    policy: Any    # fleet_policy.PolicyConfig
    state: dict


def read_run(path: Path) -> Run:
    import dataclasses
    import json

    import torch

    from fleet_policy import PolicyConfig
    from training.ppo import STATE_FILE, PPOConfig

    saved = json.loads((path / "config.json").read_text())
    names = {f.name for f in dataclasses.fields(PPOConfig)}
    return Run(path, PPOConfig(**{k: v for k, v in saved.items() if k in names}), PolicyConfig.from_dict(saved["policy"]),
               torch.load(path / STATE_FILE, weights_only=True))


def whole_run(path: Path) -> dict:
    """The run's own throughput from start to its last iteration, from its progress.csv: every
    iteration's collection and update time, the first iterations (untrained, compiling) included."""
    import csv

    with open(path / "progress.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    wall = sum(float(r["collect_s"]) + float(r["update_s"]) for r in rows)
    steps = int(rows[-1]["timesteps"]) if rows else 0
    return {"iterations": len(rows), "timesteps": steps, "collect_update_s": wall,
            "steps_per_s": steps / wall if wall else float("nan")}


def rollout(scenario: str, arch: str, episodes: int, overrides: dict, workers: int, run: Run | None) -> dict:
    from fleet_policy import ObservationSpec, Policy, PolicyConfig
    from training.envs import EnvSpec
    from training.rollout import Job, RolloutPool

    spec = EnvSpec(scenario, overrides)
    obs = ObservationSpec(spec.feature_names())
    if run is None:
        pol = Policy.create(PolicyConfig(arch=arch, num_rl=spec.num_rl()), obs, seed=0)
    else:
        pol = Policy.create(run.policy, obs, seed=0)
        pol.net.load_state_dict(run.state["net"])
    with RolloutPool(spec, pol.config.to_dict(), obs.to_dict(), spec.accel_bounds(), workers=workers) as pool:
        pool.set_weights(pol.net.state_dict())
        pool.run([Job(-1 - k, 5000 + k, k) for k in range(workers)])  # warm-up: workers import and start SUMO
        t = time.perf_counter()
        trajs = pool.run([Job(e, 2000 + e, e) for e in range(episodes)])
        dt = time.perf_counter() - t
    steps = sum(tr.steps for tr in trajs)
    return {"steps": steps, "wall_s": dt, "steps_per_s": steps / dt,
            "env_s_per_step_ms": 1e3 * sum(tr.env_s for tr in trajs) / steps,
            "policy_s_per_step_ms": 1e3 * sum(tr.policy_s for tr in trajs) / steps,
            "mean_avs": sum(int(tr.counts.sum()) for tr in trajs) / steps}


def train_run(scenario: str, arch: str, iterations: int, episodes: int, overrides: dict, compile_: bool,
              workers: int, threads: int, run: Run | None) -> dict:
    import csv
    import dataclasses
    import shutil

    from training.envs import EnvSpec
    from training.ppo import EPISODES_CSV, PROGRESS_CSV, STATE_FILE, PPOConfig, train

    horizon = EnvSpec(scenario, overrides).horizon()
    with tempfile.TemporaryDirectory(prefix="avfleet-bench-") as d:
        reached = 0
        if run is None:
            cfg = PPOConfig(scenario=scenario, arch=arch, timesteps=iterations * episodes * horizon, seed=0, out=d,
                            workers=workers, episodes_per_iter=episodes, env_overrides=overrides, progress=False,
                            compile=compile_, checkpoint_every=10**6, threads=threads)
        else:
            for name in ("config.json", STATE_FILE, PROGRESS_CSV, EPISODES_CSV):
                shutil.copy2(run.path / name, Path(d) / name)
            reached = run.state["global_step"]
            cfg = dataclasses.replace(run.config, out=d, resume=True, progress=False, compile=compile_, workers=workers,
                                      threads=threads, checkpoint_every=10**6,
                                      timesteps=reached + iterations * run.config.episodes_per_iter * horizon)
        t = time.perf_counter()
        train(cfg)
        total = time.perf_counter() - t
        with open(Path(d) / "progress.csv", newline="") as f:
            rows = [r for r in csv.DictReader(f) if int(r["timesteps"]) > reached]
    it = [{k: float(r[k]) for k in ("collect_s", "update_s", "steps_per_s", "collect_steps_per_s")}
          | {"steps": int(r["timesteps"]) - (int(rows[i - 1]["timesteps"]) if i else reached)}
          for i, r in enumerate(rows)]
    steady = it[1:] or it
    steps = sum(r["steps"] for r in steady)
    wall = sum(r["collect_s"] + r["update_s"] for r in steady)
    return {"iterations": len(it), "first_iteration": it[0], "steady_iterations": len(steady),
            "steps_per_s": steps / wall, "collect_s_per_iter": sum(r["collect_s"] for r in steady) / len(steady),
            "update_s_per_iter": sum(r["update_s"] for r in steady) / len(steady),
            "collect_steps_per_s": steps / sum(r["collect_s"] for r in steady), "total_wall_s": total}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="merge0")
    ap.add_argument("--arch", default="attention", choices=["attention", "mlp"])
    ap.add_argument("--iterations", type=int, default=8,
                    help="PPO iterations to time (the first is warm-up; each new padded width compiles once, "
                         "in the first iteration that meets it)")
    ap.add_argument("--episodes-per-iter", type=int, default=20)
    ap.add_argument("--raw-episodes", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--horizon", type=int, default=None)
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--threads", type=int, default=1, help="torch threads for the update (default 1, as avfleet train)")
    ap.add_argument("--from-run", type=Path, metavar="DIR",
                    help="time a copy of this training run (its weights and settings; scenario and arch from it)")
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(argv)
    overrides = {} if args.horizon is None else {"horizon": args.horizon}
    run = None
    if args.from_run is not None:
        from training.ppo import STATE_FILE

        if not (args.from_run / STATE_FILE).is_file() or not (args.from_run / "config.json").is_file():
            ap.error(f"--from-run: {args.from_run} is not a training run folder (no {STATE_FILE} / config.json)")
        run = read_run(args.from_run)
        if args.horizon is not None or run.config.env_overrides:
            ap.error("--from-run takes the run's scenario settings; --horizon does not apply")
        args.scenario, args.arch, args.episodes_per_iter = run.config.scenario, run.config.arch, run.config.episodes_per_iter

    import platform

    import torch

    res: dict = {"scenario": args.scenario, "arch": args.arch, "workers": args.workers,
                 "from_run": None if args.from_run is None else str(args.from_run),
                 "compile": not args.no_compile, "threads": args.threads, "episodes_per_iter": args.episodes_per_iter,
                 "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                             "torch": torch.__version__, "loadavg_start": os.getloadavg()}}
    what = "untrained policy" if args.from_run is None else f"a copy of {args.from_run}"
    print(f"bench {args.scenario} {args.arch} ({what}): raw SUMO, 1 process ...", flush=True)
    raw_runs = [_raw(args.scenario, args.raw_episodes, 1000, overrides)]
    print("  raw SUMO, 2 processes ...", flush=True)
    res["raw_2proc"] = raw_parallel(args.scenario, args.raw_episodes, overrides, 2)
    print(f"  rollouts, {args.workers} workers ...", flush=True)
    res["rollout"] = rollout(args.scenario, args.arch, args.episodes_per_iter, overrides, args.workers, run)
    print(f"  training, {args.iterations} iterations ...", flush=True)
    res["train"] = train_run(args.scenario, args.arch, args.iterations, args.episodes_per_iter, overrides,
                             not args.no_compile, args.workers, args.threads, run)
    print("  raw SUMO, 1 process, again ...", flush=True)
    raw_runs.append(_raw(args.scenario, args.raw_episodes, 1000, overrides))
    # This VM's speed drifts by 10-20% within minutes: the baseline is the faster of the two
    # raw runs (before and after the rest), so a slow moment cannot flatter the ratios.
    res["raw_1proc_runs"] = raw_runs
    res["raw_1proc"] = max(raw_runs, key=lambda r: r["steps_per_s"])
    res["machine"]["loadavg_end"] = os.getloadavg()
    raw = res["raw_1proc"]["steps_per_s"]
    res["ratios_vs_raw_1proc"] = {"rollout": res["rollout"]["steps_per_s"] / raw,
                                  "train": res["train"]["steps_per_s"] / raw,
                                  "raw_2proc": res["raw_2proc"]["steps_per_s"] / raw}
    res["train_vs_raw_2proc"] = res["train"]["steps_per_s"] / res["raw_2proc"]["steps_per_s"]
    if args.from_run is not None:
        res["run_log"] = whole_run(args.from_run)
        res["ratios_vs_raw_1proc"]["run_log"] = res["run_log"]["steps_per_s"] / raw

    from fleet_contract import report

    t = res["train"]
    runs = ", ".join(f"{r['steps_per_s']:.0f}" for r in raw_runs)
    rows = [(f"raw SUMO, 1 process (IDM; faster of {runs})", res["raw_1proc"]["steps_per_s"], 1.0),
            ("raw SUMO, 2 processes (IDM)", res["raw_2proc"]["steps_per_s"], res["ratios_vs_raw_1proc"]["raw_2proc"]),
            (f"rollouts only, {args.workers} workers", res["rollout"]["steps_per_s"], res["ratios_vs_raw_1proc"]["rollout"]),
            (f"training (rollouts + PPO update), {args.workers} workers", t["steps_per_s"],
             res["ratios_vs_raw_1proc"]["train"])]
    if args.from_run is not None:
        w = res["run_log"]
        rows.append((f"the run itself, whole run ({w['timesteps']} steps; its own log, its own code and day)",
                     w["steps_per_s"], res["ratios_vs_raw_1proc"]["run_log"]))
    print(report.format_table(["what", "env steps/s", "vs raw 1 proc"], rows))
    print(f"per iteration ({args.episodes_per_iter} episodes): collect {t['collect_s_per_iter']:.2f} s, "
          f"update {t['update_s_per_iter']:.2f} s; first iteration {t['first_iteration']['collect_s']:.1f} + "
          f"{t['first_iteration']['update_s']:.1f} s (compile)")
    print(f"rollout step: env {res['rollout']['env_s_per_step_ms']:.3f} ms, policy "
          f"{res['rollout']['policy_s_per_step_ms']:.3f} ms, {res['rollout']['mean_avs']:.1f} AVs on average")
    print(f"load average {res['machine']['loadavg_start']} -> {res['machine']['loadavg_end']}")
    if args.json:
        report.write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
