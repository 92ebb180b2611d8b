"""The controller node of one vehicle slot: ``fleet_control.slot_controller.SlotController`` on an
rclpy node, and the loop a controller process spins.

The node subscribes to its slot's observation topic and the fleet's state, serves its slot's
load-policy service and publishes its commands, stamped with the episode, the step, the policy hash
and how many neighbours it used, signed under its slot's key. What it does with what it hears is
``SlotController``'s; what its process hears of the other slots is ``listening.Neighbourhood``'s.

A command published before DDS has matched the bridge's subscription is never delivered (the topic
is volatile; seen on this machine under load): the node waits for that match before it publishes.
"""

from __future__ import annotations

import time

from av_agent_node.listening import Neighbourhood, SwitchedNode, listening_node
from fleet_contract import auth, rosenv, topics
from fleet_control.bridge_presence import GONE, WAITING, BridgePresence
from fleet_control.comms import CommConfig
from fleet_control.controller import Decision
from fleet_control.refusals import refusal
from fleet_control.slot_controller import SlotController
from fleet_control.step_gather import REPOLL_S, Key

# What tests and tools take from here besides this module's own.
__all__ = ["REPOLL_S", "BridgeWatch", "ControllerNode", "Neighbourhood", "SwitchedNode", "listening_node", "refusal",
           "spin"]

# How long a controller waits for the bridge to match its command topic before publishing anyway.
MATCH_TIMEOUT_S = 2.0


class ControllerNode(SlotController):
    """One slot's controller on an rclpy node (several may share a process, its executor and its
    ``Neighbourhood``; without one given, the node gets one of its own)."""

    def __init__(self, node, executor, slot: int, pool: int, policy, comm: CommConfig, keys: auth.FleetKeys,
                 gather_timeout_s: float = 0.2, policy_path: str = "", loader=None,
                 hub: Neighbourhood | None = None, rejoin: bool = False):
        import av_msgs.msg
        import av_msgs.srv
        from rcl_interfaces.msg import ParameterDescriptor

        self.node = node
        self._cmd_type = av_msgs.msg.AccelCmd
        self._cmd_key = keys.slot(slot)
        self.seq = auth.sequence_start()
        self.cmd_pub = node.create_publisher(av_msgs.msg.AccelCmd, topics.accel_cmd(slot), topics.reliable())
        hub = hub or Neighbourhood(node.get_namespace(), node.context, executor, [slot], pool, keys)
        super().__init__(slot, pool, policy, comm, keys, hub, node.get_logger(), gather_timeout_s, loader, rejoin)
        node.create_subscription(av_msgs.msg.Observation, topics.observation(slot),
                                 self.hub.bounded_observation(self.own_observation), topics.reader(), raw=True)
        # Read-only: a parameter set carries no MAC, so swaps go through the authenticated service.
        node.declare_parameter("policy_path", policy_path, ParameterDescriptor(
            read_only=True,
            description="the checkpoint or controller spec this node started with (swap with avfleet swap)"))
        self.service = node.create_service(av_msgs.srv.LoadPolicy, topics.controller_load_policy(slot),
                                           self._on_load_policy)
        # The run (swap requests must name it) and the policy the fleet drives, which a restarted
        # controller loads before it drives: on its own node, which stays on the executor.
        node.create_subscription(av_msgs.msg.FleetState, topics.STATE, self.fleet_state, topics.state())

    def _on_load_policy(self, request, response):
        return self.swap.request(self.service.service_name, request, response, time.time_ns())

    def send(self, key: Key, own, decision: Decision) -> None:
        if self.cmd_pub.get_subscription_count() == 0:
            self._await_bridge(key)
        self.seq += 1
        cmd = self._cmd_type(header=own.header, episode=key[0], step=key[1], vehicle_id=own.vehicle_id, slot=self.slot,
                             accel=float(decision.accel), policy_hash=self.swap.policy_hash,
                             neighbours_used=decision.neighbours_used, seq=self.seq)
        cmd.mac = auth.mac(self._cmd_key, auth.command_bytes(cmd))
        self.cmd_pub.publish(cmd)

    def _await_bridge(self, key: Key) -> None:
        """Wait (DDS matches in its own threads) until the bridge's command subscription is matched."""
        t0 = time.perf_counter()
        while self.cmd_pub.get_subscription_count() == 0:
            if time.perf_counter() - t0 > MATCH_TIMEOUT_S:
                self.node.get_logger().warning(
                    f"episode {key[0]} step {key[1]}: no bridge matched {self.cmd_pub.topic_name} within "
                    f"{MATCH_TIMEOUT_S:g} s; publishing anyway")
                return
            time.sleep(0.001)
        self.node.get_logger().info(f"episode {key[0]} step {key[1]}: waited {(time.perf_counter() - t0) * 1e3:.0f} ms "
                                    f"for the bridge to match {self.cmd_pub.topic_name}")


class BridgeWatch:
    """``BridgePresence`` of this fleet's bridge (``sumo_bridge`` in the node's namespace) on the ROS
    graph; ``heard()``: the monotonic time of the newest authentic message from the bridge, or None."""

    CHECK_EVERY_S = BridgePresence.CHECK_EVERY_S

    def __init__(self, node, gone_after_s: float, heard=lambda: None):
        self.node, self.gone_after_s, self.heard = node, gone_after_s, heard
        self.presence = BridgePresence(gone_after_s, time.monotonic())

    def bridge_gone(self) -> bool:
        """Check now and then; True once the bridge has been gone too long."""
        now = time.monotonic()
        if not self.presence.due(now):
            return False
        ns = self.node.get_namespace()
        said = self.presence.check(now, self.heard(),
                                   lambda: ("sumo_bridge", ns) in self.node.get_node_names_and_namespaces())
        if said == WAITING:
            self.node.get_logger().info(f"waiting for the bridge: no sumo_bridge node in namespace {ns} yet")
        return said == GONE


def spin(executor, controllers: list[ControllerNode], context, watch: BridgeWatch | None = None) -> bool:
    """Run controllers until shutdown, waking for messages and for gather timeouts; returns False
    when it stopped because the bridge was gone."""
    # Every controller's deadlines are checked when the earliest of them is due: a step's first one
    # (REPOLL_S after its own observation) lowers its Neighbourhood's ``due`` as it is buffered.
    # Checking every controller after every message would cost a process of K nodes K calls per message.
    hubs = list({id(c.hub): c.hub for c in controllers}.values())
    while context.ok():
        if watch is not None and watch.bridge_gone():
            watch.node.get_logger().error(f"the bridge has been gone for over {watch.gone_after_s:g} s; exiting")
            return False
        now = time.perf_counter()
        if now >= min(h.due for h in hubs):
            deadlines = [d for c in controllers if (d := c.check_deadlines(now)) is not None]
            for h in hubs:
                h.due = min(deadlines, default=float("inf"))
        due = min(h.due for h in hubs)
        timeout = 0.1 if due == float("inf") else max(0.0, due - time.perf_counter())
        rosenv.spin_once(executor, min(timeout, BridgeWatch.CHECK_EVERY_S))
    return True
