"""A controller still acts on time when DDS holds a message it did not announce, and does not
publish a command into a topic the bridge has not matched yet.

Both were seen in 30-episode fleet runs on this machine: a neighbour's observation sitting in a
subscription whose listener had just been switched (the controller waited out its gather
timeout, then acted without it), and a slot's first command published before its writer had
matched the bridge's reader (it never arrived: the bridge drove that car with IDM for the step).
Real rclpy and Fast DDS in this process; the controller is the real ``ControllerNode``.
"""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import pytest
from fleet_util import make_policy
from rosutil import signed

from fleet_contract import rosenv, topics

pytestmark = pytest.mark.ros

GATHER_S = 1.0


@pytest.fixture
def fleet(ros_env, tmp_path, fleet_key):
    import av_msgs.msg as m
    import rclpy
    from rclpy.experimental.events_executor import EventsExecutor

    from av_agent_node.node import ControllerNode
    from fleet_control.comms import CommConfig
    from fleet_control.policy_loading import load_for_controller
    from merge_scenario import ACCEL_BOUNDS, FEATURE_NAMES

    policy = load_for_controller(str(make_policy(tmp_path / "policy")), FEATURE_NAMES, ACCEL_BOUNDS)
    context = rosenv.init()
    executor = EventsExecutor(context=context)
    ctrl_node = rclpy.create_node("av_controller_0", context=context)
    ctrl = ControllerNode(ctrl_node, executor, 0, 2, policy, CommConfig(), fleet_key.keys, GATHER_S)
    executor.add_node(ctrl_node)
    bridge = rclpy.create_node("fake_bridge", context=context)
    executor.add_node(bridge)
    qos = topics.reliable()
    roster = bridge.create_publisher(m.FleetRoster, topics.ROSTER, qos)
    obs = [bridge.create_publisher(m.Observation, topics.observation(s), qos) for s in range(2)]
    cmds: list[tuple[float, object]] = []

    def subscribe_commands():
        bridge.create_subscription(m.AccelCmd, topics.accel_cmd(0), lambda c: cmds.append((time.perf_counter(), c)), qos)

    def spin_until(pred, timeout_s, what):
        end = time.monotonic() + timeout_s
        while not pred():
            assert time.monotonic() < end, f"timed out waiting for {what}"
            ctrl.check_deadlines(time.perf_counter())
            executor.spin_once(timeout_sec=0.005)

    def publish_step(step):
        roster.publish(signed(fleet_key.keys, m.FleetRoster(episode=0, step=step, entries=[
            m.RosterEntry(slot=s, vehicle_id=f"rl_{s}") for s in (0, 1)])))
        for s in (1, 0):  # the neighbour first: the own observation is what switches listening on
            obs[s].publish(signed(fleet_key.keys, m.Observation(
                episode=0, step=step, vehicle_id=f"rl_{s}", slot=s, position=300.0 - 20 * s, speed=10.0,
                edge_id="inflow_highway", lane_index=0, features=[0.5] * len(FEATURE_NAMES),
                feature_names=list(FEATURE_NAMES))))
        return time.perf_counter()

    spin_until(lambda: all(p.get_subscription_count() >= 1 for p in [roster, *obs]), 10, "discovery")
    yield SimpleNamespace(ctrl=ctrl, executor=executor, cmds=cmds, subscribe_commands=subscribe_commands,
                          spin_until=spin_until, publish_step=publish_step)
    executor.shutdown()
    for n in (ctrl_node, ctrl.hub.listen.node, bridge):
        n.destroy_node()
    context.try_shutdown()


def test_messages_dds_holds_unannounced_are_polled_long_before_the_gather_timeout(fleet):
    from av_agent_node.node import REPOLL_S

    fleet.subscribe_commands()
    fleet.spin_until(lambda: fleet.ctrl.cmd_pub.get_subscription_count() >= 1, 10, "the command topic")
    # Listening is on, but its subscriptions' callbacks are gone: what arrives for them stays in
    # DDS unannounced, as after a switch that lost a notification.
    fleet.ctrl.hub.listen.switch(True)
    for _ in range(3):
        fleet.executor.spin_once(timeout_sec=0.01)
    fleet.executor.remove_node(fleet.ctrl.hub.listen.node)
    for _ in range(3):
        fleet.executor.spin_once(timeout_sec=0.01)  # the executor drops the callbacks here
    sent = fleet.publish_step(0)
    fleet.spin_until(lambda: fleet.cmds, 5, "the command")
    arrived, cmd = fleet.cmds[0]
    assert (cmd.step, cmd.neighbours_used) == (0, 1), "the roster and the neighbour came from the poll"
    # found by the poll (never sooner), not by the gather timeout: a wall-clock upper bound would fail
    # on a busy machine, the controller's count of timed-out steps does not
    assert arrived - sent >= REPOLL_S * 0.9 and fleet.ctrl.gather_timeouts == 0


def test_a_command_waits_for_the_bridge_to_match_its_topic(fleet):
    # The bridge subscribes to the command topic only after the controller has decided.
    later = threading.Timer(0.3, fleet.subscribe_commands)
    later.start()
    try:
        sent = fleet.publish_step(0)
        fleet.spin_until(lambda: fleet.cmds, 10, "the command published before the bridge matched")
    finally:
        later.cancel()
    arrived, cmd = fleet.cmds[0]
    assert (cmd.step, cmd.neighbours_used) == (0, 1)
    assert arrived - sent >= 0.25
