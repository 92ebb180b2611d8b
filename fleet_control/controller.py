"""One vehicle's decision, shared by the ROS controller node and the in-process evaluator.

Given the vehicle's own observation and the neighbour observations that reached it, apply the
receiver-side communication model, order the context deterministically and ask the policy for this
vehicle's action alone. Both the node and the evaluator call exactly this, so a fleet run in
lockstep with no loss reproduces the evaluator's trajectory bit for bit.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from fleet_control.comms import CommConfig, Receiver

if TYPE_CHECKING:
    from fleet_policy.policy import Policy


@dataclass(frozen=True)
class Heard:
    """A neighbour's (or the vehicle's own) observation as a controller receives it."""

    vehicle_id: str
    features: np.ndarray  # float32, the policy's feature order
    position: float       # m to the network exit


class Decision(NamedTuple):
    accel: float | None      # None: the policy does not drive this vehicle (left to IDM)
    neighbours_used: int


class VehicleController:
    """The controller state of one vehicle for one episode: its links and its policy."""

    def __init__(self, policy: Policy, comm: CommConfig, vehicle_id: str, episode: int):
        self.policy = policy
        self.vehicle_id = vehicle_id
        self.receiver = Receiver(comm, vehicle_id, episode)

    def decide(self, step: int, own: Heard, others: Iterable[Heard]) -> Decision:
        """``others``: this step's observations of the other vehicles that reached the radio."""
        for o in others:
            if o.vehicle_id != self.vehicle_id:
                self.receiver.offer(o.vehicle_id, step, o, o.position - own.position)
        # Sorted by (position, id) so float sums inside the attention run in one fixed order.
        heard = sorted(self.receiver.heard(step).values(), key=lambda o: (o.position, o.vehicle_id))
        if heard:
            feats = np.stack([o.features for o in heard])
            pos = np.array([o.position for o in heard], np.float64)
        else:
            feats, pos = None, None
        accel = self.policy.act_one(own.features, own.position, feats, pos)
        return Decision(accel, len(heard))
