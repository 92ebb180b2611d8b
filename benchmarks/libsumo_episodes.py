"""True libsumo stepping of a scenario, every AV on IDM: the denominator of the bench's speed figures.

Nothing of the project's own simulation wrapper runs here (no observations, no metrics, no action
application): the scenario's .sumocfg is stepped in libsumo, and the only Python per vehicle is the
speed and lane-change mode set at departure. Without them the traffic is a different, much slower
flow and the comparison would be meaningless. One process, and one per core side by side, give the
ceiling of one rollout worker and of the whole machine.
"""

from __future__ import annotations

import multiprocessing as mp
import time


def libsumo_episode(cfg) -> dict:
    """One episode of ``cfg`` in libsumo: its wall and CPU time, control steps and arrivals."""
    import libsumo

    from merge_scenario import network, scenario_files

    files = scenario_files(cfg)
    w0, c0 = time.perf_counter(), time.process_time()
    libsumo.start(["sumo", "-c", str(files.sumocfg), "--seed", str(cfg.seed), "--end", repr(cfg.episode_seconds),
                   "--no-step-log", "true", "--no-warnings", "true"])
    arrivals = 0
    for _ in range(cfg.horizon * cfg.sims_per_step):
        libsumo.simulationStep()
        for vid in libsumo.simulation.getDepartedIDList():
            libsumo.vehicle.setSpeedMode(vid, cfg.speed_mode)
            libsumo.vehicle.setLaneChangeMode(vid, network.LANE_CHANGE_MODE)
        arrivals += libsumo.simulation.getArrivedNumber()
    libsumo.close()
    return {"wall_s": time.perf_counter() - w0, "cpu_s": time.process_time() - c0, "steps": cfg.horizon,
            "arrivals": arrivals}


def _episodes(scenario: str, episodes: int, seed0: int, q) -> None:
    """A worker: ``episodes`` libsumo episodes on consecutive seeds, timed as a whole."""
    from merge_scenario import get_scenario

    runs = [libsumo_episode(get_scenario(scenario, seed=seed0 + i)) for i in range(episodes)]
    steps, wall = sum(r["steps"] for r in runs), sum(r["wall_s"] for r in runs)
    q.put({"steps": steps, "wall_s": wall, "steps_per_s": steps / wall,
           "arrivals": [r["arrivals"] for r in runs]})


def libsumo_parallel(scenario: str, episodes: int, procs: int) -> dict:
    """``procs`` processes stepping ``scenario`` in libsumo at once, ``episodes`` each; their summed
    rate. Each times its own episodes, so process start-up is not counted."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    ps = [ctx.Process(target=_episodes, args=(scenario, episodes, 1000 + 100 * k, q)) for k in range(procs)]
    for p in ps:
        p.start()
    res = [q.get() for _ in ps]
    for p in ps:
        p.join()
    return {"processes": res, "steps": sum(r["steps"] for r in res),
            "steps_per_s": sum(r["steps_per_s"] for r in res)}
