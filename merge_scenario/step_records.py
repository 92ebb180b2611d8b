"""What MergeSimulation keeps and returns per step and per episode: the step's result, what its
sub-steps did to the vehicle set, the snapshot read at its end, and the episode's own state (all of
it replaced on reset, so nothing survives from the last episode)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import global_state as gstate
from .metering import MeterBank
from .metrics import MetricsAccumulator
from .observation import AVObservation


class StepResult(NamedTuple):
    """What one control step produced. Observations are read with MergeSimulation.observations().
    (A NamedTuple because one is built per step and a frozen dataclass is several times slower.)"""

    step_index: int            # control steps completed in this episode (1 after the first step)
    time: float                # simulation time at the end of the step (s)
    episode: int               # episode counter of this MergeSimulation (increments on reset)
    reward: float              # shared by all AVs
    c1: float                  # first term of the scenario's reward (scenario.reward)
    c2: float                  # AV headway penalty term
    collided: bool
    terminated: bool           # ended by a collision
    truncated: bool            # ended by the horizon
    done: bool
    num_vehicles: int
    waiting: int               # vehicles waiting to enter at the end of the step
    num_avs: int               # AVs present at the end of the step
    controlled: tuple[str, ...]       # AVs whose action was applied this step
    idm_avs: tuple[str, ...]          # AVs present at the start of the step with no action
    ignored_actions: tuple[str, ...]  # ids in `actions` that were not AVs on the road
    departed_avs: tuple[str, ...]     # AVs that entered during this step
    arrived_avs: tuple[str, ...]      # AVs that left during this step (no observation for them)
    arrivals: int                     # all vehicles that left during this step
    collisions: int                   # collision events during this step


class Moved(NamedTuple):
    """What the sub-steps of one control step did to the vehicle set."""

    departed_avs: tuple[str, ...]
    arrived_avs: tuple[str, ...]
    arrivals: int
    collisions: int
    served_speed: float  # the speeds, at the end of the step before, of the vehicles that left


class Snapshot:
    """What was read at the end of a step: every vehicle's speed, and one row per AV."""

    __slots__ = ("speeds", "speed_of", "rows", "features", "c2", "global_state")

    def __init__(self, speeds: list[float], speed_of: dict[str, float], rows: list[tuple], c2: float = 0.0):
        self.speeds = speeds
        self.speed_of = speed_of  # vehicle id -> speed: the last speed of a vehicle that leaves next step
        self.c2 = c2  # the reward's headway term, summed while the AV rows were read
        # (position, id, lane_id, speed, lead_id, lead_gap, lead_speed, follow_id, follow_gap,
        #  follow_speed, feature_row), closest to the exit first.
        self.rows = rows
        self.features: np.ndarray | None = None
        self.global_state: gstate.GlobalState | None = None  # read when asked for


class Episode:
    """All per-episode state; replaced wholesale on reset (Flow's stale-list trap)."""

    def __init__(self, index: int, seed: int, meters: MeterBank | None = None):
        self.index = index
        self.meters = meters  # the scenario's ramp meters, driven after every SUMO step
        self.seed = seed
        self.step_index = 0
        self.time = 0.0
        self.avs: set[str] = set()
        # Vehicles in the network, in departure order, maintained from SUMO's departed/arrived
        # lists after every sub-step. Cheaper than getIDList() (no new strings to hash each
        # step); teleporting is off and collisions only warn, so nothing else removes vehicles
        # (tests check this against getIDList()).
        self.present: dict[str, None] = {}
        self.done = False
        self.terminated = False
        self.truncated = False
        self.draw: dict | None = None  # the scenario's sampled fields drawn for this seed (None: none sampled)
        # The fixed count the reward divides by, from this episode's demand (reward.py): M for
        # time-spent, F for distance; None for the rewards that need none.
        self.reward_reference: float | None = None
        self.metrics = MetricsAccumulator()
        # Snapshot of the AVs at the end of the last step (sorted closest-to-exit first).
        self.av_ids: list[str] = []
        self.snapshot: Snapshot | None = None
        self.observations: dict[str, AVObservation] | None = None
