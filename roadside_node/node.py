"""The roadside unit at the merges (``merge_scenario.roadside``) on an rclpy node of its own,
``roadside_unit``, publishing each step's view on ``roadside/view``, signed with the fleet's roadside key.

It runs in the bridge's process, because the bridge owns the simulation: libsumo holds one
simulation per process, so a roadside node in a process of its own could see the ramps only
through rows the bridge sent it, one more hop and one more message to authenticate before each
step's view went out. Here it reads the bridge's simulation when the bridge publishes the step
(``Bridge.step_publishers``: after the clock, before the roster), and keeps its own node, topic and
key, so that a view never verifies as a bridge message, nor a bridge message as a view.
"""

from __future__ import annotations

import time

from fleet_contract import auth, rosenv, topics
from merge_scenario.roadside import RoadsideUnit

# What a controller node is named (av_agent_node): a process's view reader is on its first one.
CONTROLLER_PREFIX = "av_controller_"


class RoadsideNode:
    """The unit over ``sim`` with ``range_m`` (``RoadsideUnit``); ``publish`` is a step publisher."""

    def __init__(self, context, namespace: str, sim, keys: auth.FleetKeys, range_m: float):
        import av_msgs.msg
        import rclpy

        self.sim, self.keys = sim, keys
        self.unit = RoadsideUnit(sim.net, range_m)
        self._view, self._vehicle = av_msgs.msg.RoadsideView, av_msgs.msg.RampVehicle
        self.node = rclpy.create_node("roadside_unit", namespace=namespace, context=context)
        self.pub = self.node.create_publisher(av_msgs.msg.RoadsideView, topics.ROADSIDE, topics.reliable())
        self.views = 0     # views published
        self.vehicles = 0  # ramp vehicles in them, summed

    def publish(self, episode: int, step: int, header) -> None:
        """Publish the signed view of the simulation now, as step ``step`` of ``episode``."""
        rows = self.unit.rows(self.sim)
        msg = self._view(header=header, episode=episode, step=step, range_m=self.unit.range_m,
                         vehicles=[self._vehicle(vehicle_id=r.vehicle_id, merge=r.merge, position=r.position,
                                                 speed=r.speed, merge_distance=r.merge_distance) for r in rows])
        msg.mac = auth.mac(self.keys.roadside, auth.roadside_bytes(msg))
        self.pub.publish(msg)
        self.views += 1
        self.vehicles += len(rows)

    def ready(self) -> bool:
        """Whether every controller process of the fleet (a listening node on the roster,
        ``topics.listener``) has matched a reader of the view on one of its controller nodes."""
        node, ns = self.node, self.node.get_namespace()

        def names(topic: str, ours) -> set[str]:
            infos = node.get_subscriptions_info_by_topic(node.resolve_topic_name(topic))
            return {i.node_name for i in infos if i.node_namespace == ns and ours(i.node_name)}

        processes = names(topics.ROSTER, lambda n: topics.listener_slots(n) is not None)
        readers = names(topics.ROADSIDE, lambda n: n.startswith(CONTROLLER_PREFIX))
        return len(readers) >= len(processes) and self.pub.get_subscription_count() >= len(processes)

    def wait_for_readers(self, executor, timeout_s: float) -> bool:
        """Spin until ``ready`` (the topic is volatile: a view published before a reader matched is
        lost to it), at most ``timeout_s``; returns whether it is."""
        deadline = time.monotonic() + timeout_s
        while not self.ready():
            if time.monotonic() > deadline:
                return False
            rosenv.spin_once(executor, 0.05)
        return True

    def counters(self) -> dict:
        return {"range_m": self.unit.range_m, "views_published": self.views, "vehicles_published": self.vehicles}

    def close(self) -> None:
        self.node.destroy_node()
