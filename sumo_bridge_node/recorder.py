"""The bridge's recorder: a hidden node in the bridge's process that subscribes to every topic of
the fleet and writes what DDS delivers, serialized as it arrived, into a rosbag2 bag."""

from __future__ import annotations

import time

from fleet_bags import BagWriter
from fleet_contract import topics


class Recorder:
    def __init__(self, context, namespace: str, pool: int, path):
        import av_msgs.msg
        import rclpy
        import rosgraph_msgs.msg
        from rclpy.parameter import Parameter

        self.bag = BagWriter(path)
        self.node = rclpy.create_node("_recorder", namespace=namespace, context=context, enable_rosout=False,
                                      start_parameter_services=False,
                                      parameter_overrides=[Parameter("start_type_description_service", value=False)])
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        # /clock is best effort (what ROS time expects); a deeper queue than a clock user's keeps every tick
        clock_qos = QoSProfile(depth=topics.DEPTH, reliability=ReliabilityPolicy.BEST_EFFORT)
        wanted = [(topics.ROSTER, av_msgs.msg.FleetRoster, topics.reliable()),
                  (topics.CLOCK, rosgraph_msgs.msg.Clock, clock_qos)]
        for s in range(pool):
            wanted += [(topics.observation(s), av_msgs.msg.Observation, topics.reliable()),
                       (topics.accel_cmd(s), av_msgs.msg.AccelCmd, topics.reliable())]
        for name, msg_type, qos in wanted:
            resolved = self.node.resolve_topic_name(name)
            self.bag.add_topic(resolved, f"{msg_type.__module__.split('.')[0]}/msg/{msg_type.__name__}")
            self.node.create_subscription(msg_type, name, lambda raw, t=resolved: self._write(t, raw), qos, raw=True)

    def _write(self, topic: str, raw: bytes) -> None:
        self.bag.write(topic, time.time_ns(), raw)

    def close(self, run: dict) -> dict:
        """Finish the bag with the run's facts; returns the message count per topic."""
        self.bag.close(run)
        self.node.destroy_node()
        return dict(self.bag.counts)
