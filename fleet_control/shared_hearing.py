"""What a controller process hears, shared by all of its slots' controllers.

The roster and the observations of every slot but the process's own are heard once per process:
a reader per slot of every topic would make a pool of P slots hold P² readers, and deliver, and
authenticate, each observation once per slot. Each message is authenticated here once and handed to
every bound controller of the process; the newest steps' messages are kept for a controller bound
later in the step. Hearing is on only while a controller is bound (``listen``, which
``av_agent_node.listening.SwitchedNode`` is): switched off, the messages wait and cost nothing, and
switching on hands over what waited.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

from fleet_contract import auth
from fleet_contract.bounds import Bounds
from fleet_control.controller import BadObservation, Heard, heard_from
from fleet_control.refusals import Drops, refusal
from fleet_control.roadside_view import RoadsideHearing
from fleet_control.step_gather import REPOLL_S


class Hearer(Protocol):
    """A bound controller as its process's hearing hands it messages (``SlotController`` is one)."""

    slot: int

    def roster(self, msg: Any) -> None: ...

    def neighbour(self, slot: int, msg: Any) -> None: ...

    def roadside_view(self, key: tuple[int, int]) -> None: ...


@dataclass
class _Heard:
    roster: object | None = None                                   # the step's FleetRoster
    observations: dict[int, object] = field(default_factory=dict)  # slot -> the step's Observation


class SharedHearing:
    """The roster and the other slots' observations for the controllers of ``slots``. ``listen``
    has ``switch(on)`` (returns how many waiting messages switching on delivered, None: no change)
    and ``drain()`` (delivers what waits unannounced; returns how many)."""

    KEEP_STEPS = 2

    def __init__(self, slots: Iterable[int], keys: auth.FleetKeys, bounds: Bounds, listen: Any, logger: Any):
        self.slots = sorted(set(slots))
        self.keys, self.bounds, self.listen = keys, bounds, listen
        self._drop = Drops(logger, f"slots {self.slots}")
        self.heard_bridge: float | None = None  # monotonic time of the newest authentic bridge message
        self.attached: list[Hearer] = []  # the process's bound controllers
        self._steps: dict[tuple[int, int], _Heard] = {}
        self._parsed: dict[tuple, tuple] = {}  # (slot, feature names) -> (its newest message, parsed)
        self._polled = -float("inf")  # perf_counter time of the last poll
        self.due = float("inf")  # perf_counter time of the earliest deadline of its controllers (``spin``)
        # The roadside unit's newest accepted view, when the fleet runs with one (its refusals counted
        # with the others'): what a policy that hears the roadside reads of its step.
        self.roadside: RoadsideHearing | None = None

    def dropped(self) -> dict[str, int]:
        """Roster and neighbour messages dropped as not the bridge's, by kind and reason."""
        return self._drop.counts()

    def _on_roster(self, msg: Any) -> None:
        if not self.bounds.roster(msg):  # before the MAC, whose cost grows with the message
            self._drop("roster", "oversized")
            return
        if not auth.verify(self.keys.bridge, auth.roster_bytes(msg), msg.mac):
            self._drop("roster", "forged")
            return
        self.heard_bridge = time.monotonic()
        self._step(msg.episode, msg.step).roster = msg
        for c in list(self.attached):
            c.roster(msg)

    def _on_observation(self, slot: int, msg: Any) -> None:
        refused = refusal(self.keys, self.bounds, slot, msg)
        if refused:
            self._drop("observation", refused)
            return
        self.heard_bridge = time.monotonic()
        self.share(slot, msg)

    def on_roadside(self, msg: Any) -> None:
        """A roadside view heard: kept when accepted (``RoadsideHearing.offer``), then announced to every
        bound controller, whose step may wait for it."""
        if self.roadside.offer(msg):
            view = self.roadside.view
            for c in list(self.attached):
                c.roadside_view((view.episode, view.step))

    def share(self, slot: int, msg: Any) -> None:
        """An authentic observation of ``slot``: kept for its step and handed to every bound controller
        of the process but slot's own."""
        self._step(msg.episode, msg.step).observations[slot] = msg
        for c in list(self.attached):
            if c.slot != slot:
                c.neighbour(slot, msg)

    def _step(self, episode: int, step: int) -> _Heard:
        key = (episode, step)
        heard = self._steps.get(key)
        if heard is None:
            heard = self._steps[key] = _Heard()
            for old in sorted(self._steps)[:-self.KEEP_STEPS]:
                del self._steps[old]
        return heard

    def parse(self, slot: int, msg: Any, names: tuple[str, ...]) -> Heard:
        """``heard_from`` of an observation, once per process for the controllers that share a policy's
        feature names (raises BadObservation)."""
        key = (slot, names)
        last = self._parsed.get(key)
        if last is not None and last[0] is msg:  # another controller of this process parsed it
            parsed = last[1]
        else:
            try:
                parsed = heard_from(msg.vehicle_id, msg.features, msg.feature_names, msg.position, names)
            except BadObservation as e:
                parsed = e
            self._parsed[key] = (msg, parsed)
        if isinstance(parsed, BadObservation):
            raise parsed
        return parsed

    def attach(self, controller: Hearer, key: tuple[int, int]) -> int | None:
        """``controller`` is bound at step ``key``: it hears from now on, starting with what the
        process already heard of that step. Returns how many waiting messages switching listening on
        took (None: the controller was attached already)."""
        if controller in self.attached:
            return None
        # What was heard before, then what waits: handed over once each.
        heard = self._steps.get(key)
        if heard is not None:
            for slot, msg in list(heard.observations.items()):
                if slot != controller.slot:
                    controller.neighbour(slot, msg)
            if heard.roster is not None:
                controller.roster(heard.roster)
        self.attached.append(controller)
        return self.listen.switch(True) or 0

    def detach(self, controller: Hearer) -> None:
        if controller in self.attached:
            self.attached.remove(controller)
        if not self.attached:
            self.listen.switch(False)

    def poll(self, now: float) -> int:
        """Take what the subscriptions hold (a message DDS has not announced), at most once per
        ``REPOLL_S`` for all the process's controllers; returns how many were taken."""
        if now - self._polled < REPOLL_S:
            return 0
        self._polled = now
        return self.listen.drain()
