"""Size bounds on the fleet's messages, checked before their MAC.

A MAC check costs in proportion to the message: without a bound, a stranger's 240 KB observation
cost each receiver 3 ms and a 20,000-entry roster 34 ms, enough for a flood of them to push steps
past the lockstep deadline. The bounds are what the fleet itself can send: the bridge's feature
count, the pool's slots, the vehicles the run's network can hold, and the lengths of the ids SUMO
and the checkpoints give. Receivers subscribe raw: a message whose serialized size is over
what such a message can take is refused before it is even deserialized (rclpy took 167 ms to
deserialize a 20,000-entry roster on this machine, more than its MAC); one within it, but with a
field over its bound, is refused after a few ``len`` calls. Either is counted as ``oversized``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

# SUMO ids of this project: a flow id and an index ("rl_highway.12", "human_ramp3.7") or an
# internal lane (":center2_0_0"); 32 characters leave room for six-digit indices.
ID_CHARS = 32
# A feature's name (merge_scenario.FEATURE_NAMES: "follow_speed_diff" is the longest).
NAME_CHARS = 32
# A policy hash: 16 hex digits (fleet_policy.HASH_CHARS).
HASH_CHARS = 16
# A header's frame id: topics.FRAME_ID, "map".
FRAME_CHARS = 16
MAC_BYTES = 32
# CDR: a string takes its length (4), its bytes, a NUL and up to 3 bytes of padding; a header its
# stamp (8) and frame id; the encapsulation header 4. ``_SLACK`` covers the remaining alignment.
_STR = 8
_HEADER = 8 + FRAME_CHARS + _STR
_MAC = 4 + MAC_BYTES
_SLACK = 4 + 32


@dataclass(frozen=True)
class Bounds:
    """The largest messages the fleet sends: ``features`` per observation, ``pool`` slots, and
    ``vehicles`` on the road at once (a roster's unbound AVs, a roadside view's ramp vehicles). A
    scenario's are ``fleet_control.message_bounds``'s."""

    features: int
    pool: int
    vehicles: int

    def observation_bytes(self) -> int:
        """The most bytes a serialized Observation within these bounds takes."""
        return (_HEADER + 4 + 8 + 2 * (ID_CHARS + _STR) + 4 + 8 + 8 + 4 + 4 + 4 * self.features
                + 4 + self.features * (NAME_CHARS + _STR) + _MAC + _SLACK)

    def roster_bytes(self) -> int:
        """The most bytes a serialized FleetRoster within these bounds takes."""
        return (_HEADER + 4 + 8 + 4 + self.pool * (4 + ID_CHARS + _STR) + 4 + self.vehicles * (ID_CHARS + _STR)
                + _MAC + _SLACK)

    def roadside_bytes(self) -> int:
        """The most bytes a serialized RoadsideView within these bounds takes (a vehicle: its id, the
        merge, up to 4 bytes of alignment and three float64)."""
        return _HEADER + 4 + 8 + 8 + 4 + self.vehicles * (ID_CHARS + _STR + 4 + 4 + 24) + _MAC + _SLACK

    @staticmethod
    def command_bytes() -> int:
        """The most bytes a serialized AccelCmd within these bounds takes."""
        return _HEADER + 4 + 8 + ID_CHARS + _STR + 4 + 8 + HASH_CHARS + _STR + 4 + 8 + _MAC + _SLACK

    def observation(self, m: Any) -> bool:
        """Whether an Observation is within what the bridge sends."""
        return (_header(m.header) and len(m.features) <= self.features
                and len(m.feature_names) <= self.features and all(len(n) <= NAME_CHARS for n in m.feature_names)
                and len(m.vehicle_id) <= ID_CHARS and len(m.edge_id) <= ID_CHARS and len(m.mac) <= MAC_BYTES)

    def roster(self, m: Any) -> bool:
        """Whether a FleetRoster is within what the bridge sends."""
        return (_header(m.header) and len(m.entries) <= self.pool and len(m.unbound_vehicle_ids) <= self.vehicles
                and all(len(e.vehicle_id) <= ID_CHARS for e in m.entries)
                and all(len(v) <= ID_CHARS for v in m.unbound_vehicle_ids) and len(m.mac) <= MAC_BYTES)

    def roadside(self, m: Any) -> bool:
        """Whether a RoadsideView is within what the roadside unit sends."""
        return (_header(m.header) and len(m.vehicles) <= self.vehicles
                and all(len(v.vehicle_id) <= ID_CHARS for v in m.vehicles) and len(m.mac) <= MAC_BYTES)

    @staticmethod
    def command(m: Any) -> bool:
        """Whether an AccelCmd is within what a controller sends."""
        return (_header(m.header) and len(m.vehicle_id) <= ID_CHARS and len(m.policy_hash) <= HASH_CHARS
                and len(m.mac) <= MAC_BYTES)


def _header(h: Any) -> bool:
    return len(h.frame_id) <= FRAME_CHARS


def bounded(msg_type: Any, limit: int, callback: Callable[[Any], None],
            oversized: Callable[[], None]) -> Callable[[bytes], None]:
    """The callback of a raw subscription: a message of over ``limit`` serialized bytes is refused
    (``oversized()``) undeserialized; any other is deserialized and handed to ``callback``."""
    from rclpy.serialization import deserialize_message

    def take(raw: bytes) -> None:
        if len(raw) > limit:
            oversized()
            return
        callback(deserialize_message(raw, msg_type))

    return take
