"""Figures from SUMO's own outputs: the time-space diagram (fcd) and the entrance queue (summary).

Each takes one or several runs (label, file) so that IDM and a policy on the same traffic seed
can be compared side by side.

The time-space diagram:
Position along the road is the distance from the start of the highway (`inflow_highway`) to
the vehicle's front bumper, measured along the highway route, so the merge point and the exit
are fixed heights. Ramp vehicles get their own lower panel until they reach their merge node,
after which they are on the highway axis like everyone else (with several ramps, every ramp is
drawn in the lower panel, on one axis: the ramps are copies of each other). Points are coloured by speed;
AV trajectories are drawn over them as thin black lines, so one sees how the AVs ride the
stop-and-go waves that the merge sends upstream.
"""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING

from . import network, outputs
from .config import ScenarioConfig

if TYPE_CHECKING:
    from matplotlib.figure import Figure

# One vehicle's (times, positions, speeds) on one axis of the time-space diagram.
Trajectory = tuple[list[float], list[float], list[float]]


def trajectories(fcd: str | os.PathLike,
                 info: network.NetworkInfo) -> tuple[dict[str, Trajectory], dict[str, Trajectory], dict[str, str]]:
    """Per-vehicle (times, positions, speeds) on the highway axis and on the ramp axis."""
    highway_len = info.highway_route_length
    # Each ramp-only lane -> the length of its ramp's route, from which its ramp position follows.
    ramp_len = {lane: info.exit_distance[lanes[0]]
                for k, lanes in enumerate(info.ramp_chains, 1)
                for lane in set(lanes) - set(info.highway_lanes) - {info.internal_lane("ramp", k)}}
    main = defaultdict(lambda: ([], [], []))
    ramp = defaultdict(lambda: ([], [], []))
    types: dict[str, str] = {}
    for rec in outputs.iter_fcd(fcd):
        if rec.lane not in info.exit_distance:
            continue
        to_exit = info.exit_distance[rec.lane] - rec.pos
        types[rec.veh_id] = rec.veh_type
        if rec.lane in ramp_len:
            t, x, v = ramp[rec.veh_id]
            x.append(ramp_len[rec.lane] - to_exit)
        else:
            t, x, v = main[rec.veh_id]
            x.append(highway_len - to_exit)
        t.append(rec.time)
        v.append(rec.speed)
    return main, ramp, types


def plot_timespace(fcds: list[tuple[str, str | os.PathLike]], out: str | os.PathLike, cfg: ScenarioConfig,
                   title: str | None = None, dpi: int = 120) -> Path:
    """One column per (label, fcd file), on shared axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    files = network.scenario_files(cfg)
    info = network.network_info(str(files.net))
    runs = []
    for label, fcd in fcds:
        main, ramp, types = trajectories(fcd, info)
        if not main and not ramp:
            raise ValueError(f"{fcd}: no vehicle records on the merge network")
        runs.append((label, main, ramp, types))

    fig, axes = plt.subplots(2, len(runs), figsize=(max(11, 7 * len(runs)), 7.5), sharex=True, sharey="row",
                             squeeze=False, gridspec_kw={"height_ratios": [3, 1]})
    vmax = cfg.speed_limit
    merges_at = [info.merge_position(k) for k in range(1, info.ramps + 1)]
    sc = None
    for col, (label, main, ramp, types) in enumerate(runs):
        ax, axr = axes[0, col], axes[1, col]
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
        for merge_at in merges_at:
            ax.axhline(merge_at, color="0.3", linestyle="--", linewidth=0.8)
            ax.text(0.0, merge_at, " merge", va="bottom", ha="left", fontsize=8, color="0.3")
        ax.set_ylim(0, info.highway_route_length)
        axr.set_ylim(0, info.ramp_route_length - info.exit_distance[info.internal_lane("ramp")])
        axr.set_xlabel("time (s)")
        ax.set_title(label, fontsize=10)
    axes[0, 0].set_ylabel("position along the highway (m)")
    axes[1, 0].set_ylabel("ramp (m)")
    axes[0, -1].plot([], [], color="black", linewidth=0.6, label="AV trajectory")
    axes[0, -1].legend(loc="upper right", fontsize=8)
    fig.colorbar(sc, ax=axes.ravel().tolist(), label="speed (m/s)", pad=0.01)
    fig.suptitle(title or f"{cfg.name}: time-space diagram")
    return _save(fig, out, dpi)


def plot_queue(summaries: list[tuple[str, str | os.PathLike]], out: str | os.PathLike, cfg: ScenarioConfig,
               title: str | None = None, dpi: int = 120) -> Path:
    """Vehicles in the network and vehicles waiting to enter over time, one line per (label,
    summary file): a policy that meters the entrance shows a longer queue beside fewer, faster
    vehicles inside."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, axw) = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
    for label, path in summaries:
        rows = outputs.read_summary(path)
        if not rows:
            raise ValueError(f"{path}: no summary rows")
        t = [r.time + cfg.sim_step for r in rows]  # a row describes the network at the end of its step
        ax.plot(t, [r.running for r in rows], label=label, linewidth=1.2)
        axw.plot(t, [r.waiting for r in rows], label=label, linewidth=1.2)
    ax.set_ylabel("vehicles in the network")
    axw.set_ylabel("vehicles waiting to enter")
    axw.set_xlabel("time (s)")
    for a in (ax, axw):
        a.grid(alpha=0.3)
    ax.legend(fontsize=9)
    ax.set_title(title or f"{cfg.name}: the network and its entrance queue")
    return _save(fig, out, dpi)


def _save(fig: Figure, out: str | os.PathLike, dpi: int) -> Path:
    import matplotlib.pyplot as plt

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out
