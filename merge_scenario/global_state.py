"""The global state of a control step: what a centralised critic sees, and no AV does.

A step's ``GlobalState`` holds one row per vehicle in the network, AVs and humans alike, and a
few scalars about the whole demand, every number scaled to about unit range:

``vehicles`` float32 (n, len(VEHICLE_COLUMNS)), in the network's departure order:

    position   distance to the network's exit / the longest route's length (0 at the exit, 1 at
               the farthest entrance)
    speed      m/s / 30 (the vehicle types' maxSpeed, as in the features)
    av         1 for an AV, 0 for a human driver
    main       1 on the highway upstream of a merge (its entrance edge, the edge into the merge
               and the junctions between them)
    ramp       1 on an on-ramp (its entrance edge, the ramp edge and the junction between them)
    merge      1 in a merge node or on the highway edge out of it

``scalars`` float32 (len(SCALARS),):

    vehicles          vehicles in the network / 100
    avs               AVs in the network / 100
    queue_highway     vehicles waiting to enter at the highway's entrance / 100
    queue_ramp<k>     vehicles waiting to enter at ramp k's entrance / 100 (k = 1 .. MAX_RAMPS; 0 for
                      the ramps a network does not have, so every scenario gives the same size)

Vehicles waiting to enter are libsumo's pending vehicles, each counted at the entrance of its
route. ``MergeSimulation.global_state`` reads a step's figures from libsumo; ``encode`` here is
the pure part, which the trainer's toy road uses too. The trainer pads the rows of a batch's
steps to one width with a mask (training/batch.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from .config import MAX_RAMPS
from .network import NetworkInfo, routes
from .observation import SPEED_SCALE

LANE_CLASSES = ("main", "ramp", "merge")
VEHICLE_COLUMNS = ("position", "speed", "av", *LANE_CLASSES)
SCALARS = ("vehicles", "avs", "queue_highway", *(f"queue_ramp{k}" for k in range(1, MAX_RAMPS + 1)))
ENTRANCES = 1 + MAX_RAMPS  # the highway's, then one per ramp
COUNT_SCALE = 100.0  # vehicles: a merge's queue reaches 50-150 in an episode


class GlobalState(NamedTuple):
    vehicles: np.ndarray  # float32 (n, len(VEHICLE_COLUMNS))
    scalars: np.ndarray   # float32 (len(SCALARS),)


def encode(distance_to_exit: Sequence[float], lane_class: Sequence[int], speed: Sequence[float],
           av: Sequence[bool], queues: Sequence[int], road_length: float) -> GlobalState:
    """The global state of one step from each vehicle's distance to the exit (m), lane class (an
    index into LANE_CLASSES), speed (m/s) and whether it is an AV, the queue at each entrance (the
    highway's first, then the ramps', at most ENTRANCES) and the longest route's length (m)."""
    n = len(distance_to_exit)
    if not len(lane_class) == len(speed) == len(av) == n:
        raise ValueError(f"one value per vehicle: {n} distances, {len(lane_class)} lane classes, "
                         f"{len(speed)} speeds, {len(av)} AV flags")
    if len(queues) > ENTRANCES:
        raise ValueError(f"at most {ENTRANCES} entrances, got {len(queues)} queues")
    rows = np.zeros((n, len(VEHICLE_COLUMNS)), np.float32)
    if n:
        rows[:, 0] = np.asarray(distance_to_exit, np.float64) / road_length
        rows[:, 1] = np.asarray(speed, np.float64) / SPEED_SCALE
        rows[:, 2] = np.asarray(av, bool)
        rows[np.arange(n), 3 + np.asarray(lane_class, np.int64)] = 1.0
    scalars = np.zeros(len(SCALARS), np.float32)
    scalars[0] = n / COUNT_SCALE
    scalars[1] = int(np.count_nonzero(rows[:, 2])) / COUNT_SCALE
    scalars[2:2 + len(queues)] = np.asarray(queues, np.float64) / COUNT_SCALE
    return GlobalState(rows, scalars)


def lane_classes(net: NetworkInfo) -> dict[str, int]:
    """Every lane of the network -> its index in LANE_CLASSES."""
    merge_prefixes = tuple(f":{m.node}_" for m in net.merges)
    merge_edges = {m.post for m in net.merges}
    ramp_lanes = set()
    for chain in net.ramp_chains:
        for lane in chain:
            if lane.startswith(merge_prefixes):
                break
            ramp_lanes.add(lane)
    out = {}
    for lane in net.lane_length:
        if lane.startswith(merge_prefixes) or lane.rpartition("_")[0] in merge_edges:
            out[lane] = LANE_CLASSES.index("merge")
        elif lane in ramp_lanes:
            out[lane] = LANE_CLASSES.index("ramp")
        else:
            out[lane] = LANE_CLASSES.index("main")
    return out


def entrances(net: NetworkInfo) -> dict[str, int]:
    """Route id -> the index of its entrance (0: the highway's, k: ramp k's), the initial
    vehicles' routes ('from_<edge>', network.routes_xml) included."""
    entrance_routes = routes(net.merges)
    out = {rid: k for k, (rid, _) in enumerate(entrance_routes)}
    for k, (_, edges) in enumerate(entrance_routes):
        for edge in edges:
            out.setdefault(f"from_{edge}", k)
    return out
