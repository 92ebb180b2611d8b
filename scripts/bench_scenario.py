#!/usr/bin/env python
"""Benchmark: one IDM-baseline episode through MergeSimulation vs raw SUMO stepping the same config.

"Raw" loads the very same cached .sumocfg into libsumo with the same seed and calls
simulationStep() sims_per_step * horizon times. Its only Python per vehicle is the speed mode
(and lane-change mode) set once at each departure: without that the traffic is a different,
much slower flow (docs/scenario.md) and the comparison would be meaningless. Both runs are checked to
produce the same number of arrivals, i.e. the same traffic.

"MergeSimulation" runs what `avfleet baseline` runs -- reset, step() to the horizon with no
actions, metrics() -- and in addition reads sim.observations() at every step, as a policy
would, so the figure covers the whole per-step cost a trainer or the bridge pays.

The two alternate, `--repeats` times each, in this one process (libsumo allows one simulation
at a time; each run starts and closes its own). The machine may be shared, so both wall-clock
and CPU time are reported, as medians and minima; the ratio is MergeSimulation / raw.

    .venv/bin/python scripts/bench_scenario.py --scenario merge0 --repeats 7
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time


def raw_episode(cfg, files) -> tuple[float, float, int]:
    import libsumo

    from merge_scenario import network

    w0, c0 = time.perf_counter(), time.process_time()
    libsumo.start(["sumo", "-c", str(files.sumocfg), "--seed", str(cfg.seed),
                   "--end", repr(cfg.episode_seconds), "--no-step-log", "true",
                   "--no-warnings", "true"])
    arrivals = 0
    step = libsumo.simulationStep
    departed = libsumo.simulation.getDepartedIDList
    arrived = libsumo.simulation.getArrivedNumber
    set_speed_mode = libsumo.vehicle.setSpeedMode
    set_lc_mode = libsumo.vehicle.setLaneChangeMode
    for _ in range(cfg.horizon * cfg.sims_per_step):
        step()
        for vid in departed():
            set_speed_mode(vid, cfg.speed_mode)
            set_lc_mode(vid, network.LANE_CHANGE_MODE)
        arrivals += arrived()
    libsumo.close()
    return time.perf_counter() - w0, time.process_time() - c0, arrivals


def sim_episode(cfg, command_all: bool = False) -> tuple[float, float, int, dict]:
    from merge_scenario import MergeSimulation

    w0, c0 = time.perf_counter(), time.process_time()
    sim = MergeSimulation(cfg)
    sim.reset()
    while not sim.done:
        obs = sim.observations()
        # --command-all: every AV gets an action, as under a trained policy (here: a proportional
        # pull towards 15 m/s; the simulation clips it). The traffic then differs from raw
        # SUMO's, so arrivals are not compared in that mode.
        sim.step({vid: 0.5 * (15.0 - o.speed) for vid, o in obs.items()} if command_all else None)
    m = sim.metrics()
    sim.close()
    return time.perf_counter() - w0, time.process_time() - c0, m.arrivals, m.to_dict()


def time_calls(cfg) -> dict[str, float]:
    """Microseconds per libsumo access, 400 control steps into an IDM episode."""
    import timeit

    import libsumo
    from libsumo import _libsumo as core

    from merge_scenario import MergeSimulation

    sim = MergeSimulation(cfg)
    sim.reset()
    for _ in range(min(400, cfg.horizon - 1)):
        sim.step()
    ids = libsumo.vehicle.getIDList()
    avs = sim.av_ids
    L = sim.network_length
    n = 2000

    def us(fn):
        return timeit.timeit(fn, number=n) / n * 1e6

    out = {
        f"all {len(ids)} speeds: getIDList + public getSpeed": us(
            lambda: [libsumo.vehicle.getSpeed(v) for v in libsumo.vehicle.getIDList()]),
        f"all {len(ids)} speeds: SWIG core getSpeed over a kept id list": us(
            lambda: list(map(core.vehicle_getSpeed, ids))),
    }
    for v in ids:
        libsumo.vehicle.subscribe(v, [libsumo.constants.VAR_SPEED] if hasattr(libsumo, "constants")
                                  else [libsumo.VAR_SPEED])
    libsumo.simulationStep()
    out[f"all {len(ids)} speeds: vehicle subscriptions, getAllSubscriptionResults"] = us(
        libsumo.vehicle.getAllSubscriptionResults)
    a = avs[0]
    out["one getLeader(av, L), core"] = us(lambda: core.vehicle_getLeader(a, L))
    out["one getFollower(av, L), core"] = us(lambda: core.vehicle_getFollower(a, L))
    out["one getLaneID, public wrapper"] = us(lambda: libsumo.vehicle.getLaneID(a))
    out["one getLaneID, core"] = us(lambda: core.vehicle_getLaneID(a))
    sim.close()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenario", default="merge0")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--horizon", type=int, default=None, help="control steps (default: the scenario's)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--command-all", action="store_true",
                   help="give every AV an action each step (the cost under a policy; traffic differs)")
    p.add_argument("--calls", action="store_true",
                   help="also time the hot-loop libsumo calls: public wrappers, SWIG core, subscriptions")
    p.add_argument("--json", metavar="PATH")
    args = p.parse_args(argv)

    from fleet_contract import report
    from merge_scenario import get_scenario, scenario_files

    overrides = {"seed": args.seed}
    if args.horizon:
        overrides["horizon"] = args.horizon
    cfg = get_scenario(args.scenario, **overrides)
    files = scenario_files(cfg)
    # One untimed run of each warms the file cache, imports and the page cache.
    raw_episode(cfg, files)
    sim_episode(cfg, args.command_all)

    raw_w, raw_c, sim_w, sim_c = [], [], [], []
    metrics = None
    for _ in range(args.repeats):
        w, c, raw_arrivals = raw_episode(cfg, files)
        raw_w.append(w)
        raw_c.append(c)
        w, c, sim_arrivals, metrics = sim_episode(cfg, args.command_all)
        sim_w.append(w)
        sim_c.append(c)
        if sim_arrivals != raw_arrivals and not args.command_all:
            print(f"traffic differs: raw {raw_arrivals} arrivals, MergeSimulation {sim_arrivals}",
                  file=sys.stderr)
            return 1

    med = statistics.median
    rows = [
        ("raw SUMO (libsumo)", med(raw_w), min(raw_w), med(raw_c), min(raw_c)),
        ("MergeSimulation" + (" (all AVs commanded)" if args.command_all else ""),
         med(sim_w), min(sim_w), med(sim_c), min(sim_c)),
    ]
    ratio = {"wall_median": med(sim_w) / med(raw_w), "wall_min": min(sim_w) / min(raw_w),
             "cpu_median": med(sim_c) / med(raw_c), "cpu_min": min(sim_c) / min(raw_c)}
    print(f"{cfg.name}: one episode = {cfg.horizon} control steps x {cfg.sims_per_step} SUMO steps, "
          f"seed {cfg.seed}, {args.repeats} repeats each, "
          f"{metrics['arrivals']} arrivals, mean {metrics['mean_vehicles']:.1f} vehicles / "
          f"{metrics['mean_avs']:.1f} AVs on the road")
    print(report.format_table(["run", "wall median s", "wall min s", "cpu median s", "cpu min s"], rows))
    print(f"ratio MergeSimulation / raw: wall {ratio['wall_median']:.3f}x (median), "
          f"{ratio['wall_min']:.3f}x (min); cpu {ratio['cpu_median']:.3f}x (median), "
          f"{ratio['cpu_min']:.3f}x (min)  [target <= 1.5x]")
    calls = time_calls(cfg) if args.calls else None
    if calls:
        print("per-step cost of reading every vehicle's speed, and per-call costs, mid-episode (us):")
        print(report.format_table(["what", "us"], list(calls.items())))
    if args.json:
        report.write_json(args.json, {
            "command_all": args.command_all, "calls_us": calls,
            "scenario": cfg.name, "seed": cfg.seed, "horizon": cfg.horizon, "repeats": args.repeats,
            "raw_wall_s": raw_w, "raw_cpu_s": raw_c, "sim_wall_s": sim_w, "sim_cpu_s": sim_c,
            "ratio": ratio, "metrics": metrics,
        })
    return 0


if __name__ == "__main__":
    sys.exit(main())
