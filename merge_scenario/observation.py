"""The 5 policy features of an AV (docs/scenario.md), computed once here for trainer, evaluator and node.

    speed              v / 30
    lead_speed_diff    (v_lead - v) / 30      no leader:   v_lead = 30
    lead_gap           lead gap / L           no leader:   gap = L
    follow_speed_diff  (v - v_follow) / 30    no follower: v_follow = 0
    follow_gap         follow gap / L         no follower: gap = L

Gaps are bumper to bumper (SUMO reports them from the front bumper + minGap, so minGap is added
back). L is the network length SUMO built, internal lanes included (about 948 m for merge0/1/2).
The 30 is the vehicles' maxSpeed, a constant so that features do not change with speed_limit.

``feature_row`` is the single definition; ``AVObservation`` is what callers see for one vehicle.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

FEATURE_NAMES = ("speed", "lead_speed_diff", "lead_gap", "follow_speed_diff", "follow_gap")
NUM_FEATURES = len(FEATURE_NAMES)
SPEED_SCALE = 30.0  # m/s, the vehicle types' maxSpeed (Flow normalised by its max speed too)
NO_LEADER_SPEED = 30.0
NO_FOLLOWER_SPEED = 0.0


def feature_row(speed: float, lead_speed: float | None, lead_gap: float | None,
                follow_speed: float | None, follow_gap: float | None,
                network_length: float) -> tuple[float, float, float, float, float]:
    """THE definition of the features of one AV. ``lead_*`` / ``follow_*`` are None when there
    is no leader / follower. Plain floats: for the handful of AVs of a step this is several
    times cheaper than numpy on tiny arrays (the benchmark's 1.5x budget)."""
    if lead_speed is None:
        lead_speed, lead_gap = NO_LEADER_SPEED, network_length
    if follow_speed is None:
        follow_speed, follow_gap = NO_FOLLOWER_SPEED, network_length
    return (speed / SPEED_SCALE, (lead_speed - speed) / SPEED_SCALE, lead_gap / network_length,
            (speed - follow_speed) / SPEED_SCALE, follow_gap / network_length)


def compute_features(rows: list[tuple]) -> np.ndarray:
    """Stack feature rows into the (N, 5) float32 array the policy takes (N may be 0)."""
    if not rows:
        return np.zeros((0, NUM_FEATURES), dtype=np.float32)
    return np.array(rows, dtype=np.float32)


class AVObservation(NamedTuple):
    """One AV at the end of a control step. (A NamedTuple, not a dataclass: it is built for
    every AV at every step, and a frozen dataclass costs several times more to construct.)"""

    veh_id: str
    features: np.ndarray      # float32 (5,), FEATURE_NAMES order
    position: float           # m along the road to the network exit (smaller = further ahead)
    speed: float              # m/s
    edge: str                 # SUMO edge id (internal edges start with ':')
    lane: int                 # lane index on that edge
    lane_id: str
    leader: str | None        # id of the vehicle ahead, None if there is none
    leader_gap: float | None  # bumper-to-bumper gap to it (m)
    follower: str | None
    follower_gap: float | None

    def as_dict(self) -> dict:
        d = self._asdict()
        d["features"] = [float(x) for x in self.features]
        return d
