"""The fleet's ROS contract: topic names and QoS, shared by the bridge and the controllers.

Documented for users in msgs_schema/README.md ("Topics and QoS"). The fleet's names are relative:
they resolve under the namespace of the nodes that use them (``avfleet run --namespace``), so
fleets on one domain never share a topic or service. ``/clock`` is absolute, as ROS time expects.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rclpy.qos import QoSProfile

ROSTER = "fleet/roster"
CLOCK = "/clock"
LOAD_POLICY = "fleet/load_policy"
# Depth covers a few steps of backlog: a controller that stalls briefly still sees the step
# it is working on, and a bridge in lockstep never has more than one step in flight.
DEPTH = 20


def observation(slot: int) -> str:
    return f"av/slot_{slot}/observation"


def accel_cmd(slot: int) -> str:
    return f"av/slot_{slot}/accel_cmd"


def controller_load_policy(slot: int) -> str:
    return f"av/slot_{slot}/load_policy"


def qualified(namespace: str, name: str) -> str:
    """The absolute name ``name`` resolves to under ``namespace`` ('' or '/' is the root)."""
    return f"{namespace.rstrip('/')}/{name}" if not name.startswith("/") else name


def reliable() -> QoSProfile:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


def sim_time() -> list:
    """Parameter overrides for a fleet node: ``use_sim_time`` on, so its ROS clock (``get_clock()``,
    and what a user's code or tool reads from it) is the simulation's, ticked by the bridge's /clock.
    The fleet's own deadlines (lockstep, gather timeout) are on the wall clock, by design."""
    from rclpy.parameter import Parameter

    return [Parameter("use_sim_time", value=True)]


def clock() -> QoSProfile:
    """What rclpy's TimeSource subscribes with (use_sim_time): best effort, depth 1."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
