"""Time-space diagram of the merge from an fcd file (SUMO's floating-car data output).

Position along the road is the distance from the start of the highway (`inflow_highway`) to
the vehicle's front bumper, measured along the highway route, so the merge point and the exit
are fixed heights. Ramp vehicles get their own lower panel until they reach the merge node,
after which they are on the highway axis like everyone else. Points are coloured by speed;
AV trajectories are drawn over them as thin black lines, so one sees how the AVs ride the
stop-and-go waves that the merge sends upstream.
"""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

from . import network, outputs
from .config import ScenarioConfig


def trajectories(fcd: str | os.PathLike, info: network.NetworkInfo):
    """Per-vehicle (times, positions, speeds) on the highway axis and on the ramp axis."""
    highway_len = info.highway_route_length
    ramp_len = info.ramp_route_length
    ramp_only = set(info.ramp_lanes) - set(info.highway_lanes) - {info.internal_lane("ramp")}
    main = defaultdict(lambda: ([], [], []))
    ramp = defaultdict(lambda: ([], [], []))
    types: dict[str, str] = {}
    for rec in outputs.iter_fcd(fcd):
        if rec.lane not in info.exit_distance:
            continue
        to_exit = info.exit_distance[rec.lane] - rec.pos
        types[rec.veh_id] = rec.veh_type
        if rec.lane in ramp_only:
            t, x, v = ramp[rec.veh_id]
            x.append(ramp_len - to_exit)
        else:
            t, x, v = main[rec.veh_id]
            x.append(highway_len - to_exit)
        t.append(rec.time)
        v.append(rec.speed)
    return main, ramp, types


def plot_timespace(fcd: str | os.PathLike, out: str | os.PathLike, cfg: ScenarioConfig,
                   title: str | None = None, dpi: int = 120) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    files = network.scenario_files(cfg)
    info = network.network_info(str(files.net))
    main, ramp, types = trajectories(fcd, info)
    if not main and not ramp:
        raise ValueError(f"{fcd}: no vehicle records on the merge network")

    fig, (ax, axr) = plt.subplots(2, 1, figsize=(11, 7.5), sharex=True,
                                  gridspec_kw={"height_ratios": [3, 1]})
    vmax = cfg.speed_limit
    for axis, data in ((ax, main), (axr, ramp)):
        if not data:
            continue
        t = np.concatenate([np.asarray(d[0]) for d in data.values()])
        x = np.concatenate([np.asarray(d[1]) for d in data.values()])
        v = np.concatenate([np.asarray(d[2]) for d in data.values()])
        sc = axis.scatter(t, x, c=v, s=1.5, cmap="RdYlGn", vmin=0, vmax=vmax, linewidths=0,
                          rasterized=True)
        for vid, (tt, xx, _) in data.items():
            if types.get(vid) == network.AV_TYPE:
                axis.plot(tt, xx, color="black", linewidth=0.6)
    merge_at = info.highway_route_length - info.exit_distance[f"{network.EXIT_EDGE}_0"] \
        - info.lane_length[info.internal_lane("highway")]
    ax.axhline(merge_at, color="0.3", linestyle="--", linewidth=0.8)
    ax.text(0.0, merge_at, " merge", va="bottom", ha="left", fontsize=8, color="0.3")
    ax.set_ylim(0, info.highway_route_length)
    ax.set_ylabel("position along the highway (m)")
    axr.set_ylim(0, info.ramp_route_length - info.exit_distance[info.internal_lane("ramp")])
    axr.set_ylabel("ramp (m)")
    axr.set_xlabel("time (s)")
    ax.plot([], [], color="black", linewidth=0.6, label="AV trajectory")
    ax.legend(loc="upper right", fontsize=8)
    fig.colorbar(sc, ax=[ax, axr], label="speed (m/s)", pad=0.01)
    ax.set_title(title or f"{cfg.name}: time-space diagram ({Path(fcd).name})")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out
