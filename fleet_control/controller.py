"""One vehicle's decision, shared by the ROS controller node and the in-process evaluator.

Given the vehicle's own observation and the neighbour observations that reached it, apply the
receiver-side communication model, order the context deterministically and ask the policy for this
vehicle's action alone. Both the node and the evaluator call exactly this, so a fleet run in
lockstep with no loss reproduces the evaluator's trajectory bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from fleet_control.classical import RuleController
from fleet_control.comms import CommConfig, Receiver

if TYPE_CHECKING:
    from fleet_policy.policy import Policy


@dataclass(frozen=True)
class Heard:
    """A neighbour's (or the vehicle's own) observation as a controller receives it."""

    vehicle_id: str
    features: np.ndarray  # float32, the policy's feature order
    position: float       # m to the network exit


# A roadside view's ramp vehicles as the policy takes them: features (M, 5) and positions (M,).
RampRows = tuple[np.ndarray, np.ndarray]


class BadObservation(ValueError):
    """An observation a controller cannot use; ``reason`` names the rule it breaks."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def heard_from(vehicle_id: str, features: Sequence[float], feature_names: Sequence[str], position: float,
               expected_names: Sequence[str]) -> Heard:
    """An observation's fields as a ``Heard``, or BadObservation: features named and ordered as the
    policy expects, one value each, every value and the position finite."""
    names = list(feature_names)
    if names != list(expected_names):
        raise BadObservation("wrong_features", f"features {names}, the policy takes {list(expected_names)}")
    values = np.asarray(features, np.float32)
    if values.shape != (len(names),):
        raise BadObservation("wrong_features", f"{values.size} values for {len(names)} features")
    if not (np.isfinite(values).all() and math.isfinite(position)):
        raise BadObservation("nonfinite", "a feature or the position is not finite")
    return Heard(vehicle_id, values, float(position))


class Decision(NamedTuple):
    accel: float | None      # None: the policy does not drive this vehicle (left to IDM)
    neighbours_used: int


class VehicleController:
    """The controller state of one vehicle for one episode: its links and its policy (or a
    rule-based controller, ``fleet_control.classical``)."""

    def __init__(self, policy: Policy | RuleController, comm: CommConfig, vehicle_id: str, episode: int):
        self.vehicle_id = vehicle_id
        self.receiver = Receiver(comm, vehicle_id, episode)
        self.policy = policy

    @property
    def policy(self) -> Policy | RuleController:
        return self._policy

    @policy.setter
    def policy(self, policy: Policy | RuleController) -> None:
        # A rule-based controller keeps state per vehicle (the PI controller's speed history): a new
        # vehicle, or a swap, starts from a fresh one.
        self._policy = policy
        self._rule = policy.vehicle() if isinstance(policy, RuleController) else None

    def decide(self, step: int, own: Heard, others: Iterable[Heard], ramp: RampRows | None = None) -> Decision:
        """``others``: this step's observations of the other vehicles that reached the radio; ``ramp``:
        the ramp vehicles of this step's roadside view (``merge_scenario.roadside.ramp_features``), which
        a policy that hears the roadside attends to after them (fleet_policy.tokens), and nothing else does."""
        for o in others:
            if o.vehicle_id != self.vehicle_id:
                self.receiver.offer(o.vehicle_id, step, o, o.position - own.position)
        if self._rule is not None:
            # It drives on its own observation alone; the receiver still counts what reached it.
            self.receiver.heard(step)
            return Decision(self._rule.act(own.features), 0)
        # Sorted by (position, id) so float sums inside the attention run in one fixed order.
        heard = sorted(self.receiver.heard(step).values(), key=lambda o: (o.position, o.vehicle_id))
        if heard:
            feats = np.stack([o.features for o in heard])
            pos = np.array([o.position for o in heard], np.float64)
        else:
            feats, pos = None, None
        accel = self.policy.act_one(own.features, own.position, feats, pos, *(ramp or ()))
        return Decision(accel, len(heard))
