"""SwitchedNode: an idle controller's subscriptions stay off the executor without losing messages.

Real rclpy and Fast DDS in this process, on the test's own domain. What must happen is waited for
(a delivery, a reader's acknowledgement), never given a fixed time; only what must not happen is
watched for a fixed time.
"""

from __future__ import annotations

import time
from types import SimpleNamespace

import pytest

from fleet_contract import rosenv, topics


@pytest.fixture
def ros(ros_env):
    import rclpy
    from rclpy.experimental.events_executor import EventsExecutor
    from std_msgs.msg import Int64

    from av_agent_node.node import SwitchedNode

    context = rosenv.init()
    executor = EventsExecutor(context=context)
    talker = rclpy.create_node("talker", context=context)
    data = talker.create_publisher(Int64, "/switched/data", topics.reliable())
    trigger = talker.create_publisher(Int64, "/switched/trigger", topics.reliable())
    main = rclpy.create_node("main", context=context)
    switched = SwitchedNode(rclpy.create_node("listener", context=context), executor)
    got: list[int] = []
    switched.node.create_subscription(Int64, "/switched/data", lambda m: got.append(m.data), topics.reliable())
    executor.add_node(talker)
    executor.add_node(main)
    switched.switch(True)

    def spin(seconds=0.2):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.01)

    def until(pred, what: str, timeout_s: float = 30.0):
        end = time.monotonic() + timeout_s
        while not pred():
            assert time.monotonic() < end, f"timed out waiting for {what}"
            executor.spin_once(timeout_sec=0.01)

    def held(publisher):
        """Every subscriber's DDS reader has what ``publisher`` sent (reliable: acknowledged)."""
        from rclpy.duration import Duration

        assert publisher.wait_for_all_acked(Duration(seconds=30)), "the reader never acknowledged"

    until(lambda: data.get_subscription_count() >= 1, "discovery")
    yield SimpleNamespace(Int64=Int64, data=data, trigger=trigger, main=main, switched=switched, got=got,
                          spin=spin, until=until, held=held)
    executor.shutdown()
    for n in (talker, main, switched.node):
        n.destroy_node()
    context.try_shutdown()


def test_messages_wait_while_off_and_arrive_once_switched_on(ros):
    ros.data.publish(ros.Int64(data=1))
    ros.until(lambda: ros.got == [1], "the first message")
    ros.switched.switch(False)
    ros.data.publish(ros.Int64(data=2))
    ros.data.publish(ros.Int64(data=3))
    ros.held(ros.data)
    ros.spin()
    assert ros.got == [1], "a switched-off node must not run its callbacks"
    assert ros.switched.switch(True) == 2
    assert ros.switched.switch(True) is None, "already on"
    ros.until(lambda: ros.got == [1, 2, 3], "the held messages")


def test_a_message_whose_event_was_dropped_by_switching_off_is_not_lost(ros):
    # Switch off from inside a callback, as a controller does on the roster, then let a message
    # arrive before the executor applies the removal: its event is dropped with the node.
    triggered = []

    def on_trigger(_msg):
        ros.switched.switch(False)
        ros.data.publish(ros.Int64(data=7))
        time.sleep(0.05)
        triggered.append(True)

    ros.main.create_subscription(ros.Int64, "/switched/trigger", on_trigger, topics.reliable())
    ros.until(lambda: ros.trigger.get_subscription_count() >= 1, "discovery of the trigger topic")
    ros.trigger.publish(ros.Int64(data=0))
    ros.until(lambda: triggered, "the trigger")
    ros.held(ros.data)
    ros.spin()
    assert ros.got == []
    ros.switched.switch(True)
    ros.until(lambda: ros.got, "the held message")
    ros.spin()
    assert ros.got == [7], "switching on must deliver what DDS held, exactly once"
