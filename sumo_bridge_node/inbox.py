"""The bridge's inbox for one control step: which commands count, and why the others don't.

Pure bookkeeping (no ROS), so every rejection rule is testable on its own. A command counts only
if it is authentic (``CommandGate``: a MAC under its slot's key, on its own slot's topic, with a
sequence number above the slot's last), answers the current episode and step, comes from a slot
bound to the vehicle it names, and carries a finite acceleration within the action bounds; the
first valid command per slot wins. Everything else is counted by reason.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from fleet_contract import auth
from fleet_contract.bounds import Bounds

AUTH_REASONS = ("oversized", "unauthenticated", "misslotted", "forged", "replayed")
REJECT_REASONS = (*AUTH_REASONS, "stale", "future", "misaddressed", "nonfinite", "out_of_range", "duplicate")


class CommandGate:
    """Which commands are the real controllers': checked before any other rule."""

    def __init__(self, keys: auth.FleetKeys):
        self.keys = keys
        self.last_seq: dict[int, int] = {}  # slot -> newest authentic sequence number

    def check(self, slot: int, msg: Any) -> str | None:
        """None for an authentic, fresh command on slot ``slot``'s topic, else the reason."""
        if not Bounds.command(msg):  # before the MAC, whose cost grows with the message
            return "oversized"
        if not len(msg.mac):
            return "unauthenticated"
        if msg.slot != slot:
            return "misslotted"
        if not auth.verify(self.keys.slot(slot), auth.command_bytes(msg), msg.mac):
            return "forged"
        if msg.seq <= self.last_seq.get(slot, -1):
            return "replayed"
        self.last_seq[slot] = msg.seq
        return None


@dataclass
class CommandInbox:
    accel_bounds: tuple[float, float]
    episode: int = -1
    step: int = -1
    bindings: dict[int, str] = field(default_factory=dict)  # slot -> vehicle id, this step
    opened_at: float = 0.0
    accepted: dict[int, float] = field(default_factory=dict)  # slot -> accel
    hashes: dict[int, str] = field(default_factory=dict)      # slot -> policy hash
    neighbours: dict[int, int] = field(default_factory=dict)  # slot -> neighbours used
    rejected: Counter = field(default_factory=Counter)         # reason -> count, whole run
    latencies_ms: list[float] = field(default_factory=list)    # whole run

    def open(self, episode: int, step: int, bindings: dict[int, str], now: float) -> None:
        self.episode, self.step, self.bindings, self.opened_at = episode, step, dict(bindings), now
        self.accepted = {}
        self.hashes = {}
        self.neighbours = {}

    def offer(self, slot: int, episode: int, step: int, vehicle_id: str, accel: float,
              policy_hash: str, neighbours_used: int, now: float) -> str | None:
        """Take a command; returns the rejection reason, or None when it was accepted."""
        reason = self._check(slot, episode, step, vehicle_id, accel)
        if reason:
            self.rejected[reason] += 1
            return reason
        self.accepted[slot] = accel
        self.hashes[slot] = policy_hash
        self.neighbours[slot] = neighbours_used
        self.latencies_ms.append((now - self.opened_at) * 1e3)
        return None

    def _check(self, slot, episode, step, vehicle_id, accel) -> str | None:
        if (episode, step) < (self.episode, self.step):
            return "stale"
        if (episode, step) > (self.episode, self.step):
            return "future"
        if self.bindings.get(slot) != vehicle_id:
            return "misaddressed"
        if not math.isfinite(accel):
            return "nonfinite"
        low, high = self.accel_bounds
        if not low <= accel <= high:
            return "out_of_range"
        if slot in self.accepted:
            return "duplicate"
        return None

    @property
    def complete(self) -> bool:
        return len(self.accepted) == len(self.bindings)

    def actions(self) -> dict[str, float]:
        """Vehicle id -> acceleration for the accepted commands of this step."""
        return {self.bindings[s]: a for s, a in self.accepted.items()}

    @property
    def missing(self) -> int:
        return len(self.bindings) - len(self.accepted)

    @property
    def missing_slots(self) -> set[int]:
        return self.bindings.keys() - self.accepted.keys()
