"""The fleet's ROS contract: topic names and QoS, shared by the bridge and the controllers.

Documented for users in msgs_schema/README.md ("Topics and QoS"). The fleet's names are relative:
they resolve under the namespace of the nodes that use them (``avfleet run --namespace``), so
fleets on one domain never share a topic or service, nor a clock: each fleet's sim clock is its
own ``<ns>/clock``, which the fleet's nodes read as their ROS time (``sim_time_args``).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rclpy.qos import QoSProfile

ROSTER = "fleet/roster"
# The fleet's sim clock: relative, so two fleets on a domain never mix their times.
CLOCK = "clock"
LOAD_POLICY = "fleet/load_policy"
# The roadside unit's view of the ramps (av_msgs/RoadsideView), once per step when the fleet runs with one.
ROADSIDE = "roadside/view"
# The fleet's run id and the policy it drives (av_msgs/FleetState), kept for late joiners.
STATE = "fleet/state"
# The frame of every header the fleet stamps: positions are along the road, in the network's frame.
FRAME_ID = "map"
# A writer's depth covers a few steps of backlog: a controller that stalls briefly still sees the
# step it is working on, and a bridge in lockstep never has more than one step in flight.
DEPTH = 20
# A reader's depth: anyone on the domain can write to the fleet's topics, and a reader's history is
# shared by all its writers, its oldest message evicted when it is full. A real message is therefore
# lost only if READER_DEPTH messages arrive after it before it is taken: the readers refuse a
# stranger's message in microseconds (fleet_contract.bounds, docs/SECURITY.md "Flooding"), so a
# flood must outrun them. Not deeper: a switched-off listening node (SwitchedNode) holds that many
# per topic, all taken when it switches on, and each message held may be as large as its sender likes.
READER_DEPTH = 200


def observation(slot: int) -> str:
    return f"av/slot_{slot}/observation"


def accel_cmd(slot: int) -> str:
    return f"av/slot_{slot}/accel_cmd"


def controller_load_policy(slot: int) -> str:
    return f"av/slot_{slot}/load_policy"


def listener(slots: Iterable[int]) -> str:
    """The node that hears the roster and every slot's observations for the controllers of ``slots``
    (one per controller process): ``_av_controller_<slots>_listen``, the slots as runs, e.g. [3] ->
    '_av_controller_3_listen', [0, 1, 2, 5] -> '_av_controller_0to2_5_listen'. The leading underscore
    hides it from ROS tools; the bridge reads the slots back (``listener_slots``) to know the fleet
    is heard in full."""
    runs: list[list[int]] = []
    for slot in sorted(set(slots)):
        if runs and slot == runs[-1][1] + 1:
            runs[-1][1] = slot
        else:
            runs.append([slot, slot])
    return "_av_controller_" + "_".join(str(a) if a == b else f"{a}to{b}" for a, b in runs) + "_listen"


def listener_slots(node_name: str) -> set[int] | None:
    """The slots a ``listener`` node name stands for; None for any other name."""
    import re

    m = re.fullmatch(r"_av_controller_(\d+(?:to\d+)?(?:_\d+(?:to\d+)?)*)_listen", node_name)
    if m is None:
        return None
    slots: set[int] = set()
    for run in m.group(1).split("_"):
        lo, _, hi = run.partition("to")
        slots.update(range(int(lo), int(hi or lo) + 1))
    return slots


def qualified(namespace: str, name: str) -> str:
    """The absolute name ``name`` resolves to under ``namespace`` ('' or '/' is the root)."""
    return f"{namespace.rstrip('/')}/{name}" if not name.startswith("/") else name


def reliable() -> QoSProfile:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


def reader() -> QoSProfile:
    """The fleet's readers: ``reliable()``, with a history READER_DEPTH deep. KEEP_ALL would not
    help: a full KEEP_ALL reader refuses whatever arrives, a real message as well as a forgery, and
    leaves it to its writer to resend (Fast DDS on its heartbeat, every 3 s by default), so a flood
    that keeps it full keeps the real messages out. The writers stay KEEP_LAST (``reliable()``), so
    that a stranger's reader that never acknowledges cannot stall them."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=READER_DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


def state() -> QoSProfile:
    """fleet/state: reliable and transient local, depth 1, so that a late joiner (a restarted
    controller, ``avfleet swap``) gets the newest state as soon as it matches the bridge."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def sim_time() -> list:
    """Parameter overrides for a fleet node: ``use_sim_time`` on, so its ROS clock (``get_clock()``,
    and what a user's code or tool reads from it) is the simulation's, ticked by the fleet's clock (with
    ``sim_time_args``). The fleet's own deadlines (lockstep, gather timeout) are on the wall clock, by design."""
    from rclpy.parameter import Parameter

    return [Parameter("use_sim_time", value=True)]


def sim_time_args() -> list[str]:
    """Node arguments (``cli_args``) for a fleet node on sim time: rclpy's TimeSource subscribes to the
    absolute ``/clock``; this remaps it to the relative ``clock``, which resolves under the node's
    namespace to its fleet's own clock. A user's node gets the same with ``--ros-args -r
    /clock:=/<fleet namespace>/clock``."""
    return ["--ros-args", "-r", f"/clock:={CLOCK}"]


def clock() -> QoSProfile:
    """What rclpy's TimeSource subscribes with (use_sim_time): best effort, depth 1. The bridge
    publishes the clock ``reliable()``, which such a reader matches, so that a recorder misses no tick."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
