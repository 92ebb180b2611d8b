"""Why a controller refuses a message heard on the fleet's topics, and the count of those it refused.

A controller takes only the bridge's messages: within the fleet's size bounds (checked first: the
MAC's cost grows with the message), on the topic of the slot they are for, with the bridge's MAC.
"""

from __future__ import annotations

import time
from typing import Any

from fleet_contract import auth
from fleet_contract.bounds import Bounds


def refusal(keys: auth.FleetKeys, bounds: Bounds, slot: int, msg: Any) -> str | None:
    """Why an observation heard on ``slot``'s topic is not the bridge's for that slot, or None."""
    if not bounds.observation(msg):  # before the MAC, whose cost grows with the message
        return "oversized"
    if msg.slot != slot:  # the bridge's own observation of another slot, copied onto this topic
        return "misslotted"
    if not auth.verify(keys.bridge, auth.observation_bytes(msg), msg.mac):
        return "forged"
    return None


class Drops:
    """Messages dropped as not the bridge's for their topic (or not this fleet's), counted by kind and
    reason, each kind logged under ``who`` as often as RejectionLog allows (a flood costs a few lines)."""

    def __init__(self, logger: Any, who: str):
        self._log = auth.RejectionLog()
        self._logger, self._who = logger, who

    def __call__(self, kind: str, reason: str) -> None:
        line = self._log.note(kind, reason, time.monotonic())
        if line:
            self._logger.warning(f"{self._who}: {line}")

    def counts(self) -> dict[str, int]:
        return {f"{kind}_{reason}": n for (kind, reason), n in sorted(self._log.totals.items())}
