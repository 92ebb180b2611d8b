"""What a controller process listens with: its listening node, on the executor only while one of its
slots is bound, and the subscriptions of its ``SharedHearing``.

Most of a pool is idle at any time, and idle controllers taking every message cost the fleet more
CPU than the bound ones did; switched off (``SwitchedNode``), the messages wait in DDS and never
reach Python. A slot's own observation (on a subscription of its own node) says it is bound;
switching on then hands over what waited, of which only the current step's messages are kept (older
steps are answered).

Switching a node off and on changes its DDS listener, and a message arriving meanwhile can sit in
its subscription unannounced (seen on this machine under load): a bound slot still missing
messages ``REPOLL_S`` after its own observation takes what its subscriptions hold (``drain``).
"""

from __future__ import annotations

from fleet_contract import auth, topics
from fleet_contract.bounds import Bounds, bounded
from fleet_control.message_bounds import largest_bounds
from fleet_control.roadside_view import RoadsideHearing
from fleet_control.shared_hearing import SharedHearing


def listening_node(name: str, namespace: str, context):
    """A node for subscriptions only: without the parameter, rosout and type-description endpoints
    that every node has, it adds nothing else for the fleet's discovery to exchange. Name it with a
    leading underscore: ROS tools hide such nodes."""
    import rclpy
    from rclpy.parameter import Parameter

    return rclpy.create_node(name, namespace=namespace, context=context, enable_rosout=False,
                             start_parameter_services=False,
                             parameter_overrides=[Parameter("start_type_description_service", value=False)])


class SwitchedNode:
    """A node whose subscriptions reach Python only while it is switched on (on the executor).

    Switched off, messages wait in DDS, up to each subscription's depth, at no Python cost.
    """

    def __init__(self, node, executor):
        self.node, self.executor = node, executor
        self.on = False

    def switch(self, on: bool) -> int | None:
        """Switch on or off; returns how many waiting messages switching on delivered (None: no change)."""
        if on == self.on:
            return None
        self.on = on
        if not on:
            self.executor.remove_node(self.node)
            return 0
        self.executor.add_node(self.node)
        # A message that arrived just before the last switch-off had its event dropped with it,
        # and DDS counts it as notified, so switching on announces only newer ones: take what
        # each subscription holds now (the executor's own events then find nothing left).
        return self.drain()

    def drain(self) -> int:
        """Run the callbacks of every message the subscriptions hold now; returns how many."""
        delivered = 0
        for sub in self.node.subscriptions:
            while True:
                with sub.handle:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
                if taken is None:
                    break
                sub.callback(taken[0])
                delivered += 1
        return delivered


class Neighbourhood(SharedHearing):
    """A process's ``SharedHearing`` on ROS: the roster and the observation topic of every slot but
    its own ones (whose observations its nodes share), on one listening node named for the process's
    slots (``topics.listener``)."""

    def __init__(self, namespace: str, context, executor, slots, pool: int, keys: auth.FleetKeys,
                 bounds: Bounds | None = None):
        import av_msgs.msg

        slots = sorted(set(slots))
        listen = SwitchedNode(listening_node(topics.listener(slots), namespace, context), executor)
        super().__init__(slots, keys, bounds or largest_bounds(pool), listen, listen.node.get_logger())
        qos = topics.reader()
        node = self.listen.node
        roster, obs = av_msgs.msg.FleetRoster, av_msgs.msg.Observation
        # Raw: an oversized message is refused before it is deserialized (fleet_contract.bounds).
        on_roster = bounded(roster, self.bounds.roster_bytes(), self._on_roster,
                            lambda: self._drop("roster", "oversized"))
        node.create_subscription(roster, topics.ROSTER, on_roster, qos, raw=True)
        for s in range(pool):
            if s not in self.slots:
                node.create_subscription(obs, topics.observation(s), self.bounded_observation(
                    lambda m, s=s: self._on_observation(s, m)), qos, raw=True)

    def hear_roadside(self, node) -> RoadsideHearing:
        """Subscribe ``node`` to the roadside unit's view, kept as ``self.roadside``: a controller node
        of this process, which stays on the executor, so that the newest view is kept while no slot is
        bound too (the listening node is switched off then)."""
        import av_msgs.msg

        self.roadside = hearing = RoadsideHearing(self.keys, self.bounds, self._drop)
        view = av_msgs.msg.RoadsideView
        node.create_subscription(view, topics.ROADSIDE, bounded(view, self.bounds.roadside_bytes(), self.on_roadside,
                                                                hearing.oversized), topics.reader(), raw=True)
        return hearing

    def bounded_observation(self, callback):
        """A raw observation subscription's callback: ``callback`` for those within the bounds."""
        import av_msgs.msg

        return bounded(av_msgs.msg.Observation, self.bounds.observation_bytes(), callback,
                       lambda: self._drop("observation", "oversized"))
