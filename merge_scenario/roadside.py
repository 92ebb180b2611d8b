"""What a roadside unit at each merge sees at the end of a control step: the vehicles on its ramp
(the ramp's edges and its internal lanes, through the merge's junction included) within
``range_m`` of the merge point. No ROS here; the fleet's roadside node (``roadside_node``)
publishes these rows.

The merge point of merge k is the start of its ``post`` edge, where the ramp and the highway are
one lane. Both routes measure positions the same way (``AVObservation.position``: metres along the
road to the network exit), so an AV at ``position`` p is ``p - merge_point`` from the same point,
and a ramp vehicle with the same distance and speed reaches it at the same time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from .network import NetworkInfo
from .observation import FEATURE_NAMES, NUM_FEATURES, SPEED_SCALE

if TYPE_CHECKING:
    from .simulation import MergeSimulation

# The ramp's length ahead of the merge point is 223 m with Flow's lengths: 200 m sees all but its
# first vehicles, as a detector a short way up the ramp would.
DEFAULT_RANGE_M = 200.0


class RampVehicle(NamedTuple):
    """One vehicle a roadside unit sees."""

    vehicle_id: str
    merge: int              # which merge (1 = Flow's, upstream first)
    position: float         # m along the road to the network exit (AVObservation.position's frame)
    speed: float            # m/s
    merge_distance: float   # m along its ramp to the merge point (>= 0)


def ramp_features(vehicles: Sequence[RampVehicle]) -> tuple[np.ndarray, np.ndarray]:
    """The ramp vehicles as a policy that hears the roadside takes them (fleet_policy.tokens): features
    (M, 5) in the AVs' order (observation.FEATURE_NAMES) and positions (M,) in the AVs' frame.

    A ramp vehicle's speed reads as an AV's (v / 30); its leader and follower fields are 0, as the unit
    measures neither: a 0 adds nothing to the attention's projections (they have no bias), so the
    token's key and value come from its speed and its type alone, where a "no leader" value would claim
    an empty road the unit did not see. How far it is from the merge is in its position, which ranks it
    among the AVs for the edge classes as a neighbour's does."""
    features = np.zeros((len(vehicles), NUM_FEATURES), np.float32)
    features[:, FEATURE_NAMES.index("speed")] = [v.speed / SPEED_SCALE for v in vehicles]
    return features, np.array([v.position for v in vehicles], np.float64)


class RoadsideUnit:
    """The ramp lanes of every merge that lie within ``range_m`` of its merge point, and the rows of
    the vehicles on them (``rows``), closest to a merge point first, merge by merge."""

    def __init__(self, net: NetworkInfo, range_m: float = DEFAULT_RANGE_M):
        if not (math.isfinite(range_m) and range_m > 0):
            raise ValueError(f"roadside range must be a finite number of metres > 0, got {range_m}")
        self.range_m = float(range_m)
        self.merge_points = tuple(net.exit_distance[f"{m.post}_0"] for m in net.merges)
        # lane -> (merge, exit distance of its start): the lanes upstream of the post edge whose
        # downstream end is within range (a lane's start is exit_distance from the exit).
        self.lanes: dict[str, tuple[int, float]] = {}
        for k, (chain, point) in enumerate(zip(net.ramp_chains, self.merge_points), 1):
            for lane in chain[:chain.index(f"{net.merges[k - 1].post}_0")]:
                start = net.exit_distance[lane]
                if start - net.lane_length[lane] - point < self.range_m:
                    self.lanes[lane] = (k, start)

    def rows(self, sim: MergeSimulation) -> list[RampVehicle]:
        """The vehicles a ``MergeSimulation`` has on the unit's lanes within range, now."""
        out = []
        for vid, lane, lane_pos, speed in sim.lane_vehicles(self.lanes):
            k, start = self.lanes[lane]
            position = start - lane_pos
            distance = position - self.merge_points[k - 1]
            if distance <= self.range_m:
                out.append(RampVehicle(vid, k, position, speed, distance))
        out.sort(key=lambda r: (r.merge, r.merge_distance, r.vehicle_id))
        return out
