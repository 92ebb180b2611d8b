"""A roadside unit's view as a controller process accepts it, and the view it keeps.

A view is accepted only when it is within the fleet's size bounds (checked first: the MAC's cost
grows with the message), carries a valid MAC under the fleet's roadside key, is of a later step
than the last view accepted (episode, then step: a replayed view is older or the same), and is well
formed. Refusals are counted by reason (``Drops``, kind ``roadside``); a refused view is never
kept. A policy that hears the roadside (``hears`` 'avs+roadside') attends to the ramp vehicles of
``RoadsideHearing.view`` when it is of the step it decides (``step_rows``), and to the AVs alone when
it is not: a stale view is never used.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from fleet_contract import auth, topics
from fleet_contract.bounds import Bounds
from merge_scenario.config import MAX_RAMPS
from merge_scenario.roadside import DEFAULT_RANGE_M, RampVehicle, ramp_features

OVERSIZED, UNAUTHENTICATED, FORGED, REPLAYED, MALFORMED = (
    "oversized", "unauthenticated", "forged", "replayed", "malformed")
REFUSALS = (OVERSIZED, UNAUTHENTICATED, FORGED, REPLAYED, MALFORMED)


class RoadsideView(NamedTuple):
    """An accepted view: the step it belongs to and the ramp vehicles the unit saw then."""

    episode: int
    step: int
    stamp_s: float                     # the fleet's clock at the start of that step (s)
    range_m: float
    vehicles: tuple[RampVehicle, ...]  # merge by merge, closest to the merge point first


def parse(msg: Any) -> RoadsideView | None:
    """The view an authentic RoadsideView holds, or None when it is not well formed: a range that is
    not a positive number, a vehicle without an id or with a repeated one, on no merge the fleet
    can have, with a non-finite number, a negative speed, or a distance to its merge point outside
    [0, range]."""
    range_m = float(msg.range_m)
    if msg.header.frame_id != topics.FRAME_ID or not (math.isfinite(range_m) and range_m > 0):
        return None
    vehicles = tuple(RampVehicle(v.vehicle_id, int(v.merge), float(v.position), float(v.speed),
                                 float(v.merge_distance)) for v in msg.vehicles)
    ids = {v.vehicle_id for v in vehicles}
    if "" in ids or len(ids) != len(vehicles):
        return None
    for v in vehicles:
        if not (1 <= v.merge <= MAX_RAMPS and math.isfinite(v.position) and math.isfinite(v.speed)
                and v.speed >= 0 and 0 <= v.merge_distance <= range_m):
            return None
    stamp = msg.header.stamp
    return RoadsideView(int(msg.episode), int(msg.step), stamp.sec + stamp.nanosec * 1e-9, range_m, vehicles)


class RoadsideHearing:
    """What one controller process hears from the roadside unit: the newest accepted view (``view``,
    None until one is), how many views it accepted and the ramp vehicles in them, and each refusal
    handed to ``drop(kind, reason)``."""

    def __init__(self, keys: auth.FleetKeys, bounds: Bounds, drop: Callable[[str, str], None]):
        self.keys, self.bounds, self._drop = keys, bounds, drop
        self.view: RoadsideView | None = None
        self.accepted = 0
        self.vehicles = 0

    def refusal(self, msg: Any) -> str | None:
        """Why ``msg`` is not an authentic, fresh view of this fleet's roadside unit, or None."""
        if not self.bounds.roadside(msg):  # before the MAC, whose cost grows with the message
            return OVERSIZED
        if not len(msg.mac):
            return UNAUTHENTICATED
        if not auth.verify(self.keys.roadside, auth.roadside_bytes(msg), msg.mac):
            return FORGED
        if self.view is not None and (msg.episode, msg.step) <= (self.view.episode, self.view.step):
            return REPLAYED
        return None

    def offer(self, msg: Any) -> bool:
        """Keep ``msg``'s view if it is accepted; otherwise count why not. Returns whether it was."""
        refused = self.refusal(msg)
        view = parse(msg) if refused is None else None
        if view is None:
            self._drop("roadside", refused or MALFORMED)
            return False
        self.view = view
        self.accepted += 1
        self.vehicles += len(view.vehicles)
        return True

    def oversized(self) -> None:
        """A view refused undeserialized, over the bounds' serialized size (``bounds.bounded``)."""
        self._drop("roadside", OVERSIZED)

    def step_rows(self, key: tuple[int, int]) -> tuple[np.ndarray, np.ndarray] | None:
        """The ramp vehicles of step ``key``'s view as a policy takes them (``ramp_features``), or None
        when the newest accepted view is of another step, or there is none."""
        view = self.view
        if view is None or (view.episode, view.step) != key:
            return None
        return ramp_features(view.vehicles)

    def behind(self, key: tuple[int, int]) -> bool:
        """Whether step ``key``'s view may still come: the newest accepted one is older (a later one
        accepted means that step's would be refused as replayed)."""
        return self.view is None or (self.view.episode, self.view.step) < key


# Why a controller process refuses a policy that hears the roadside unit when it does not hear it.
NOT_HEARD = ("the policy hears the roadside unit (hears 'avs+roadside'), which this fleet runs without: "
             "give --roadside")


def hears_roadside(driver: Any) -> bool:
    """Whether a controller's driver (a Policy, or a rule-based controller, which reads its own
    observation alone) attends to the roadside unit's view."""
    config = getattr(getattr(driver, "net", None), "config", None)
    return config is not None and config.hears != "avs"


def trained_range(driver: Any) -> float | None:
    """The range of the roadside unit a policy that hears it trained with (its checkpoint's
    hyperparameters; the unit's default where they do not say), None for a driver that does not."""
    if not hears_roadside(driver):
        return None
    return float(driver.training.get("hyperparameters", {}).get("roadside_range", DEFAULT_RANGE_M))
