"""The bridge's recorder: a hidden node in the bridge's process that subscribes to every topic of
the fleet and writes what DDS delivers, serialized as it arrived, into a rosbag2 bag.

Its callbacks run on the bridge's executor, which stops spinning as soon as a step's last command
reached the bridge: the recorder's copy of that command may still wait in its queue. ``drain``
spins until the bag holds every message the bridge published or took, before the bag is closed.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

from fleet_bags import BagWriter
from fleet_contract import rosenv, topics

# Longest wait for the messages already in this process to reach the bag: a bound, never a pace.
DRAIN_TIMEOUT_S = 30.0


class Recorder:
    """``roadside``: the fleet runs a roadside unit, whose views are recorded too."""

    def __init__(self, context, namespace: str, pool: int, path, roadside: bool = False):
        import av_msgs.msg
        import rclpy
        import rosgraph_msgs.msg
        from rclpy.parameter import Parameter

        self.bag = BagWriter(path)
        self.node = rclpy.create_node("_recorder", namespace=namespace, context=context, enable_rosout=False,
                                      start_parameter_services=False,
                                      parameter_overrides=[Parameter("start_type_description_service", value=False)])
        # Every topic of the fleet is reliable, the clock included (a reliable reader misses no tick).
        qos = topics.reliable()
        wanted = [(topics.ROSTER, av_msgs.msg.FleetRoster), (topics.CLOCK, rosgraph_msgs.msg.Clock)]
        if roadside:
            wanted.append((topics.ROADSIDE, av_msgs.msg.RoadsideView))
        for s in range(pool):
            wanted += [(topics.observation(s), av_msgs.msg.Observation), (topics.accel_cmd(s), av_msgs.msg.AccelCmd)]
        self.resolved: dict[str, str] = {}
        for name, msg_type in wanted:
            resolved = self.resolved[name] = self.node.resolve_topic_name(name)
            self.bag.add_topic(resolved, f"{msg_type.__module__.split('.')[0]}/msg/{msg_type.__name__}", qos)
            self.node.create_subscription(msg_type, name, lambda raw, t=resolved: self._write(t, raw), qos, raw=True)

    def _write(self, topic: str, raw: bytes) -> None:
        self.bag.write(topic, time.time_ns(), raw)

    def missing(self, traffic: Mapping[str, int]) -> dict[str, int]:
        """Per topic (contract names), how many of the ``traffic`` messages the bag lacks."""
        return {name: n - self.bag.counts[self.resolved[name]] for name, n in traffic.items()
                if n > self.bag.counts[self.resolved[name]]}

    def drain(self, executor, traffic: Mapping[str, int], timeout_s: float = DRAIN_TIMEOUT_S) -> dict[str, int]:
        """Spin ``executor`` until the bag holds ``traffic`` (messages per topic the bridge published
        or took); returns what is still missing after ``timeout_s`` (nothing, normally)."""
        deadline = time.monotonic() + timeout_s
        while (left := self.missing(traffic)) and time.monotonic() < deadline:
            rosenv.spin_once(executor, 0.05)
        if left:
            self.node.get_logger().warning(f"the bag lacks messages the bridge saw after {timeout_s:g} s: {left}")
        return left

    def close(self, run: dict) -> dict:
        """Finish the bag with the run's facts; returns the message count per topic."""
        self.bag.close(run)
        self.node.destroy_node()
        return dict(self.bag.counts)
