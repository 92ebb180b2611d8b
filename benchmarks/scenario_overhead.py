"""`avfleet bench --sections overhead`: what MergeSimulation costs over raw SUMO, per context.

For merge0, merge1 and merge2: one IDM-baseline episode through MergeSimulation (reset, step to the
horizon reading every AV's observation as a policy would, metrics: ``sections.idm_episode``)
against raw SUMO (the same cached .sumocfg in libsumo, same seed: ``libsumo_episodes``), alternated
in this one process, both checked to give the same arrivals (the same traffic); then merge2 with
every AV commanded each step (different traffic: the cost under a policy), and the per-call cost of
the hot loop's libsumo accesses 400 steps into a merge2 episode. Wall and CPU time, medians and
minima; the ratio is MergeSimulation / raw. Target: at most 1.5x.
"""

from __future__ import annotations

import statistics
import timeit

from benchmarks.libsumo_episodes import libsumo_episode
from benchmarks.sections import idm_episode

CONTEXTS = ("merge0", "merge1", "merge2")
TARGET_RATIO = 1.5


def overhead(cfg, repeats: int, command_all: bool = False) -> dict:
    libsumo_episode(cfg), idm_episode(cfg, command_all)  # warm the file cache, imports and page cache
    raw, sim = [], []
    for _ in range(repeats):
        raw.append(libsumo_episode(cfg))
        sim.append(idm_episode(cfg, command_all))
        if not command_all and sim[-1]["arrivals"] != raw[-1]["arrivals"]:
            raise RuntimeError(f"{cfg.name}: traffic differs: raw {raw[-1]['arrivals']} arrivals, MergeSimulation "
                               f"{sim[-1]['arrivals']}")
    med = statistics.median

    def times(runs, key):
        return {"median": med(r[key] for r in runs), "min": min(r[key] for r in runs)}

    out = {"raw": {k: times(raw, k) for k in ("wall_s", "cpu_s")},
           "sim": {k: times(sim, k) for k in ("wall_s", "cpu_s")},
           "mean_avs": sim[-1]["mean_avs"], "mean_vehicles": sim[-1]["mean_vehicles"], "command_all": command_all}
    out["ratio"] = {f"{k.removesuffix('_s')}_{stat}": out["sim"][k][stat] / out["raw"][k][stat]
                    for k in ("wall_s", "cpu_s") for stat in ("median", "min")}
    return out


def call_costs(cfg) -> dict[str, float]:
    """Microseconds per libsumo access, 400 control steps into an IDM episode."""
    import libsumo
    from libsumo import _libsumo as core

    from merge_scenario import MergeSimulation

    sim = MergeSimulation(cfg)
    sim.reset()
    for _ in range(min(400, cfg.horizon - 1)):
        sim.step()
    ids, a, length = libsumo.vehicle.getIDList(), sim.av_ids[0], sim.network_length
    n = 2000

    def us(fn):
        return timeit.timeit(fn, number=n) / n * 1e6

    out = {f"all {len(ids)} speeds: getIDList + public getSpeed": us(
               lambda: [libsumo.vehicle.getSpeed(v) for v in libsumo.vehicle.getIDList()]),
           f"all {len(ids)} speeds: SWIG core getSpeed over a kept id list": us(
               lambda: list(map(core.vehicle_getSpeed, ids)))}
    for v in ids:
        libsumo.vehicle.subscribe(v, [libsumo.constants.VAR_SPEED])
    libsumo.simulationStep()
    out[f"all {len(ids)} speeds: vehicle subscriptions, getAllSubscriptionResults"] = us(
        libsumo.vehicle.getAllSubscriptionResults)
    out["one getLeader(av, L), core"] = us(lambda: core.vehicle_getLeader(a, length))
    out["one getFollower(av, L), core"] = us(lambda: core.vehicle_getFollower(a, length))
    out["one getLaneID, public wrapper"] = us(lambda: libsumo.vehicle.getLaneID(a))
    out["one getLaneID, core"] = us(lambda: core.vehicle_getLaneID(a))
    sim.close()
    return out


def section_overhead(repeats: int, seed: int = 0) -> dict:
    from merge_scenario import get_scenario

    rows = {name: overhead(get_scenario(name, seed=seed), repeats) for name in CONTEXTS}
    merge2 = get_scenario("merge2", seed=seed)
    rows["merge2, every AV commanded"] = overhead(merge2, repeats, command_all=True)
    return {"seed": seed, "repeats": repeats, "contexts": rows, "calls_us": call_costs(merge2)}


def markdown(res: dict) -> list[str]:
    lines = [f"## MergeSimulation against raw SUMO (IDM baseline, seed {res['seed']}, {res['repeats']} alternated "
             "runs each)", "",
             "| scenario | AVs on the road (mean) | raw wall s (median / min) | "
             "MergeSimulation wall s (median / min) | ratio wall (median / min) | "
             "ratio CPU (median / min) |", "|---|---|---|---|---|---|"]
    for name, r in res["contexts"].items():
        q = r["ratio"]
        lines.append(f"| {name} | {r['mean_avs']:.1f} | {r['raw']['wall_s']['median']:.3f} / "
                     f"{r['raw']['wall_s']['min']:.3f} | {r['sim']['wall_s']['median']:.3f} / "
                     f"{r['sim']['wall_s']['min']:.3f} | {q['wall_median']:.2f}x / {q['wall_min']:.2f}x | "
                     f"{q['cpu_median']:.2f}x / {q['cpu_min']:.2f}x |")
    lines += ["", "Per libsumo access, 400 steps into a merge2 episode:", "", "| access | µs |", "|---|---|"]
    return lines + [f"| {what} | {us:.2f} |" for what, us in res["calls_us"].items()]
