"""The controller node of one vehicle slot.

It learns which AV it drives from its own observation topic (the bridge binds AVs to slots and
publishes the roster), listens to the other slots' observations, and for every step gathers the
neighbours the roster says are on the road, up to a gather timeout, then computes its own AV's
acceleration through ``VehicleController`` and publishes it, stamped with the episode, the step,
the policy hash and how many neighbours it used. Rebinding to another vehicle (or a new episode)
starts a fresh ``VehicleController``: no state leaks from one vehicle to the next. What drives is a
policy or a rule-based controller (``fleet_control.classical``), and a swap may replace either
with either.

The roster and the other slots' observations are heard once per process (``Neighbourhood``), for
all of its controller nodes: a node per slot holding its own readers of every topic would make a
pool of P slots hold P² readers, and deliver, and authenticate, each observation once per node.
The process's listening node is a ``SwitchedNode``, on the executor only while one of its slots
is bound. Switched off, the messages wait in DDS and never reach Python. Most of a pool is idle
at any time, and idle controllers taking every message cost the fleet more CPU than the bound
ones did. A slot's own observation (on a subscription of its own node) says it is bound;
switching on then hands over what waited, of which only the current step's messages are kept
(older steps are answered), and a slot bound while the process already listens gets what the
process heard of that step.

Two ways a message can reach DDS and still not reach Python in time, both seen on this machine
under load, are handled here. Switching a node off and on changes its DDS listener, and a message
arriving meanwhile can sit in its subscription unannounced: a bound slot still missing messages
``REPOLL_S`` after its own observation takes what its subscriptions hold (``SwitchedNode.drain``).
And a command published before DDS has matched the bridge's subscription is never delivered (the
topic is volatile): the controller waits for that match before it publishes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from fleet_contract import auth, rosenv, topics
from fleet_contract.bounds import Bounds, bounded
from fleet_control.comms import CommConfig, LinkStats
from fleet_control.controller import BadObservation, Heard, VehicleController, heard_from
from fleet_control.message_bounds import largest_bounds

# How long a bound step may wait for its roster or neighbours before the subscriptions are polled.
REPOLL_S = 0.02
# How long a controller waits for the bridge to match its command topic before publishing anyway.
MATCH_TIMEOUT_S = 2.0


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


@dataclass
class _StepBuffer:
    own: object | None = None              # this slot's Observation
    others: dict[int, object] = field(default_factory=dict)  # slot -> Observation
    heard: dict[int, object] = field(default_factory=dict)   # slot -> its Observation as a Heard
    expected: set[int] | None = None       # bound slots from the roster, without this one
    deadline: float | None = None          # perf_counter time to act regardless
    next_poll: float | None = None         # perf_counter time to poll the subscriptions


def refusal(keys: auth.FleetKeys, bounds: Bounds, slot: int, msg) -> str | None:
    """Why an observation heard on ``slot``'s topic is not the bridge's for that slot, or None."""
    if not bounds.observation(msg):  # before the MAC, whose cost grows with the message
        return "oversized"
    if msg.slot != slot:  # the bridge's own observation of another slot, copied onto this topic
        return "misslotted"
    if not auth.verify(keys.bridge, auth.observation_bytes(msg), msg.mac):
        return "forged"
    return None


class Drops:
    """Messages dropped as not the bridge's for their topic (or not this fleet's), counted by kind and
    reason, each kind logged under ``who`` as often as RejectionLog allows (a flood costs a few lines)."""

    def __init__(self, logger, who: str):
        self._log = auth.RejectionLog()
        self._logger, self._who = logger, who

    def __call__(self, kind: str, reason: str) -> None:
        line = self._log.note(kind, reason, time.monotonic())
        if line:
            self._logger.warning(f"{self._who}: {line}")

    def counts(self) -> dict[str, int]:
        return {f"{kind}_{reason}": n for (kind, reason), n in sorted(self._log.totals.items())}


@dataclass
class _Heard:
    roster: object | None = None                                   # the step's FleetRoster
    observations: dict[int, object] = field(default_factory=dict)  # slot -> the step's Observation


class Neighbourhood:
    """What a controller process hears for its nodes: the roster and the observation topic of every
    slot but its own ones (whose observations its nodes share here), on one listening node named
    for the process's slots (``topics.listener``). Each message is authenticated once and handed to
    every bound controller of the process; the newest steps' messages are kept for a slot bound
    later in the step."""

    KEEP_STEPS = 2

    def __init__(self, namespace: str, context, executor, slots, pool: int, keys: auth.FleetKeys,
                 bounds: Bounds | None = None):
        import av_msgs.msg

        self.slots = sorted(set(slots))
        self.keys = keys
        self.bounds = bounds or largest_bounds(pool)
        self.listen = SwitchedNode(listening_node(topics.listener(self.slots), namespace, context), executor)
        self._drop = Drops(self.listen.node.get_logger(), f"slots {self.slots}")
        self.heard_bridge: float | None = None  # monotonic time of the newest authentic bridge message
        self.attached: list[ControllerNode] = []  # the process's bound controllers
        self._steps: dict[tuple[int, int], _Heard] = {}
        self._parsed: dict[tuple, tuple] = {}  # (slot, feature names) -> (its newest message, parsed)
        self._polled = -float("inf")  # perf_counter time of the last poll
        self.due = float("inf")  # perf_counter time of the earliest deadline of its controllers (``spin``)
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

    def bounded_observation(self, callback):
        """A raw observation subscription's callback: ``callback`` for those within the bounds."""
        import av_msgs.msg

        return bounded(av_msgs.msg.Observation, self.bounds.observation_bytes(), callback,
                       lambda: self._drop("observation", "oversized"))

    def dropped(self) -> dict[str, int]:
        """Roster and neighbour messages dropped as not the bridge's, by kind and reason."""
        return self._drop.counts()

    def _on_roster(self, msg) -> None:
        if not self.bounds.roster(msg):  # before the MAC, whose cost grows with the message
            self._drop("roster", "oversized")
            return
        if not auth.verify(self.keys.bridge, auth.roster_bytes(msg), msg.mac):
            self._drop("roster", "forged")
            return
        self.heard_bridge = time.monotonic()
        self._step(msg.episode, msg.step).roster = msg
        for c in list(self.attached):
            c.roster(msg)

    def _on_observation(self, slot: int, msg) -> None:
        refused = refusal(self.keys, self.bounds, slot, msg)
        if refused:
            self._drop("observation", refused)
            return
        self.heard_bridge = time.monotonic()
        self.share(slot, msg)

    def share(self, slot: int, msg) -> None:
        """An authentic observation of ``slot``: kept for its step and handed to every bound controller
        of the process but slot's own."""
        self._step(msg.episode, msg.step).observations[slot] = msg
        for c in list(self.attached):
            if c.slot != slot:
                c.neighbour(slot, msg)

    def _step(self, episode: int, step: int) -> _Heard:
        key = (episode, step)
        heard = self._steps.get(key)
        if heard is None:
            heard = self._steps[key] = _Heard()
            for old in sorted(self._steps)[:-self.KEEP_STEPS]:
                del self._steps[old]
        return heard

    def parse(self, slot: int, msg, names: tuple[str, ...]) -> Heard:
        """``heard_from`` of an observation, once per process for the controllers that share a policy's
        feature names (raises BadObservation)."""
        key = (slot, names)
        last = self._parsed.get(key)
        if last is not None and last[0] is msg:  # another controller of this process parsed it
            parsed = last[1]
        else:
            try:
                parsed = heard_from(msg.vehicle_id, msg.features, msg.feature_names, msg.position, names)
            except BadObservation as e:
                parsed = e
            self._parsed[key] = (msg, parsed)
        if isinstance(parsed, BadObservation):
            raise parsed
        return parsed

    def attach(self, controller: ControllerNode, key: tuple[int, int]) -> int | None:
        """``controller`` is bound at step ``key``: it hears from now on, starting with what the
        process already heard of that step. Returns how many waiting messages switching listening on
        took (None: the controller was attached already)."""
        if controller in self.attached:
            return None
        # What was heard before, then what waits: handed over once each.
        heard = self._steps.get(key)
        if heard is not None:
            for slot, msg in list(heard.observations.items()):
                if slot != controller.slot:
                    controller.neighbour(slot, msg)
            if heard.roster is not None:
                controller.roster(heard.roster)
        self.attached.append(controller)
        return self.listen.switch(True) or 0

    def detach(self, controller: ControllerNode) -> None:
        if controller in self.attached:
            self.attached.remove(controller)
        if not self.attached:
            self.listen.switch(False)

    def poll(self, now: float) -> int:
        """Take what the subscriptions hold (a message DDS has not announced), at most once per
        ``REPOLL_S`` for all the process's controllers; returns how many were taken."""
        if now - self._polled < REPOLL_S:
            return 0
        self._polled = now
        return self.listen.drain()


class ControllerNode:
    """One slot's controller logic on an rclpy node (several may share a process, its executor and
    its ``Neighbourhood``; without one given, the node gets one of its own)."""

    def __init__(self, node, executor, slot: int, pool: int, policy, comm: CommConfig, keys: auth.FleetKeys,
                 gather_timeout_s: float = 0.2, policy_path: str = "", loader=None,
                 hub: Neighbourhood | None = None, rejoin: bool = False):
        import av_msgs.msg
        import av_msgs.srv
        from rcl_interfaces.msg import ParameterDescriptor

        self.node, self.slot, self.pool = node, slot, pool
        self.policy = policy
        self._policy_hash = policy.policy_hash  # stamped on every command; computing it is not free
        self.comm = comm
        self.gather_timeout_s = gather_timeout_s
        self.gather_timeouts = 0  # steps decided after the timeout without every listed neighbour
        # A controller that replaces a dead one waits for the fleet's state before it acts, so that its
        # first command comes from the policy the fleet drives now, a swapped one included.
        self.rejoin = rejoin
        self._cmd_type = av_msgs.msg.AccelCmd
        self._vehicle: VehicleController | None = None
        self._binding: tuple[int, str] | None = None  # (episode, vehicle id)
        self._buffers: dict[tuple[int, int], _StepBuffer] = {}
        self._last_acted: tuple[int, int] = (-1, -1)
        self.keys = keys
        self._cmd_key = keys.slot(slot)
        self.seq = auth.sequence_start()
        self.requests = auth.RequestGate(keys)
        self._drop = Drops(node.get_logger(), f"slot {slot}")
        self.heard_bridge: float | None = None  # monotonic time of the newest authentic bridge message
        # Live swaps: ``loader(path)`` validates and loads a checkpoint or a rule-based controller spec
        # (raising CheckpointError or ControllerSpecError with the reason);
        # the staged policy drives from step ``at_step`` (-1: the next step this node answers).
        self._loader = loader
        self._pending: tuple[object, int] | None = None
        self.link_totals = LinkStats()  # neighbour messages over all the vehicles this slot drove
        qos = topics.reliable()
        self.cmd_pub = node.create_publisher(av_msgs.msg.AccelCmd, topics.accel_cmd(slot), qos)
        self.hub = hub or Neighbourhood(node.get_namespace(), node.context, executor, [slot], pool, keys)
        node.create_subscription(av_msgs.msg.Observation, topics.observation(slot),
                                 self.hub.bounded_observation(self._on_own_observation), topics.reader(), raw=True)
        self._own_step: tuple[int, int] = (-1, -1)  # newest step of an own observation
        # Read-only: a parameter set carries no MAC, so swaps go through the authenticated service.
        node.declare_parameter("policy_path", policy_path, ParameterDescriptor(
            read_only=True,
            description="the checkpoint or controller spec this node started with (swap with avfleet swap)"))
        self.service = node.create_service(av_msgs.srv.LoadPolicy, topics.controller_load_policy(slot),
                                           self._on_load_policy)
        # The run (swap requests must name it) and the policy the fleet drives, which a restarted
        # controller loads before it drives: on its own node, which stays on the executor.
        node.create_subscription(av_msgs.msg.FleetState, topics.STATE, self._on_state, topics.state())

    # -- live policy swaps ---------------------------------------------------------------------
    def stage(self, path: str, at_step: int = -1) -> tuple[bool, str]:
        """Validate and load ``path`` now; it drives from ``at_step``. Returns (ok, message)."""
        from fleet_control.classical import ControllerSpecError
        from fleet_policy import CheckpointError

        if self._loader is None:
            return False, f"slot {self.slot}: this node cannot load policies"
        try:
            policy = self._loader(path)
        except (CheckpointError, ControllerSpecError, OSError) as e:
            msg = f"slot {self.slot}: refused {path}: {e}"
            self.node.get_logger().warning(msg)
            return False, msg
        self._pending = (policy, at_step)
        when = "the next step" if at_step < 0 else f"step {at_step}"
        msg = f"slot {self.slot}: policy {policy.policy_hash} from {path} drives from {when}"
        self.node.get_logger().info(msg)
        return True, msg

    def _on_load_policy(self, request, response):
        service = self.service.service_name
        refused = self.requests.check(service, request, time.time_ns())
        if refused == auth.RESENT:
            return self.requests.resend(response)  # its answer was lost: the same answer, no new effect
        if refused:
            if refused not in auth.NOT_YET:  # not yet: the fleet's state is on its way, the bridge asks again
                self._drop("load_policy", refused)
            response.success, response.message = False, f"slot {self.slot}: {auth.refusal(refused)}"
            # A request not signed with the key gets no signed answer: the MAC would vouch for nothing.
            return response if refused in auth.NOT_SIGNED else self.requests.answer(service, request, response)
        if request.path == "":
            self._pending = None  # a fleet-wide swap that another node refused: stand down
            response.success, response.message = True, f"slot {self.slot}: pending swap cancelled"
        else:
            response.success, response.message = self.stage(request.path, request.at_step)
            response.policy_hash = self._pending[0].policy_hash if response.success else ""
        return self.requests.answer(service, request, response)

    def _on_state(self, msg) -> None:
        if not auth.state_is_authentic(self.keys, msg):
            self._drop("state", auth.FORGED if len(msg.mac) else auth.UNAUTHENTICATED)
        elif self.requests.observe(msg):
            if msg.policy_hash:
                self._follow(msg)
            for key, buf in list(self._buffers.items()):  # a rejoining controller's step may wait for it
                if key > self._last_acted:
                    self._try_act(key, buf)

    def _follow(self, state) -> None:
        """Drive the fleet's policy from the step it drives from, unless this node already does (or
        has it staged): what a controller restarted after a swap needs to rejoin the fleet."""
        if self._pending is not None and self._pending[0].policy_hash == state.policy_hash:
            self._pending = (self._pending[0], state.policy_from_step)  # -1 once the swap has taken effect
            return
        if self._pending is None and self._policy_hash == state.policy_hash:
            return
        ok, _ = self.stage(state.policy_path, state.policy_from_step)
        if ok and self._pending[0].policy_hash != state.policy_hash:
            self.node.get_logger().error(f"slot {self.slot}: {state.policy_path} now has hash "
                                         f"{self._pending[0].policy_hash}, not the fleet's {state.policy_hash}; "
                                         "keeping the policy it drives")
            self._pending = None

    def _swap_if_due(self, step: int) -> None:
        if self._pending is None:
            return
        policy, at_step = self._pending
        if at_step < 0 or step >= at_step:
            self.policy, self._policy_hash = policy, policy.policy_hash
            if self._vehicle is not None:
                self._vehicle.policy = policy
            self._pending = None
            self.node.get_logger().info(f"slot {self.slot}: policy {policy.policy_hash} drives from step {step}")

    # -- buffering -----------------------------------------------------------------------------
    def _buffer(self, key: tuple[int, int]) -> _StepBuffer | None:
        if key <= self._last_acted:
            return None  # that step is answered; late traffic for it is dropped
        buf = self._buffers.get(key)
        if buf is None:
            buf = self._buffers[key] = _StepBuffer()
        return buf

    def dropped(self) -> dict[str, int]:
        """Messages dropped as not the bridge's (or not this fleet's), by kind and reason."""
        return self._drop.counts()

    def roster(self, msg) -> None:
        """An authentic roster (from the process's ``Neighbourhood``)."""
        key = (msg.episode, msg.step)
        buf = self._buffer(key)
        if buf is None:
            return
        bound = {e.slot for e in msg.entries}
        if any(s >= self.pool for s in bound):  # no controller listens for them: nothing to wait for
            self._drop("roster", "unknown_slot")
            bound = {s for s in bound if s < self.pool}
        if self.slot not in bound:
            # No vehicle for this slot at this step: nothing to answer, nothing to keep.
            self._last_acted = key
            self._buffers = {k: b for k, b in self._buffers.items() if k > key}
            if key >= self._own_step:  # not an older roster left in DDS while detached
                self.hub.detach(self)
            return
        buf.expected = bound - {self.slot}
        self._try_act(key, buf)

    def _on_own_observation(self, msg) -> None:
        refused = refusal(self.keys, self.hub.bounds, self.slot, msg)
        if refused:
            self._drop("observation", refused)
            return
        self.heard_bridge = time.monotonic()
        self.hub.share(self.slot, msg)  # the process's other controllers hear it as a neighbour
        self._take(self.slot, msg)

    def neighbour(self, slot: int, msg) -> None:
        """An authentic observation of another slot (from the process's ``Neighbourhood``)."""
        self._take(slot, msg)

    def _take(self, slot: int, msg) -> None:
        try:
            heard = self.hub.parse(slot, msg, tuple(self.policy.obs_spec.feature_names))
        except BadObservation as e:
            self._drop("observation", e.reason)
            return
        key = (msg.episode, msg.step)
        buf = self._buffer(key)
        if buf is None:
            return
        buf.heard[slot] = heard
        if slot == self.slot:
            buf.own = msg
            now = time.perf_counter()
            buf.deadline, buf.next_poll = now + self.gather_timeout_s, now + REPOLL_S
            self.hub.due = min(self.hub.due, buf.next_poll)
            self._own_step = key
            waiting = self.hub.attach(self, key)
            if waiting is not None:  # so a later gather timeout can be matched against the attach
                self.node.get_logger().info(f"episode {key[0]} step {key[1]}: bound to {msg.vehicle_id}, "
                                            f"listening again ({waiting} waiting messages taken)")
            if key <= self._last_acted:
                return  # the messages taken on attaching completed the step
        else:
            buf.others[slot] = msg
        self._try_act(key, buf)

    def _try_act(self, key, buf: _StepBuffer, timed_out: bool = False) -> None:
        if buf.own is None:
            return
        stateless = self.rejoin and self.requests.state is None
        complete = buf.expected is not None and buf.expected <= buf.others.keys() and not stateless
        if not (complete or timed_out):
            return
        if not complete:
            self.gather_timeouts += 1
            missing = ("the fleet's state" if stateless else "the roster" if buf.expected is None
                       else f"slots {sorted(buf.expected - buf.others.keys())}")
            self.node.get_logger().warning(
                f"episode {key[0]} step {key[1]}: acting after the {self.gather_timeout_s:g} s gather timeout "
                f"without {missing}")
        self._act(key, buf)

    def check_deadlines(self, now: float) -> float | None:
        """Act on every step whose gather timeout passed; returns the next deadline, if any."""
        if not self._buffers:
            return None  # an idle slot: called after every message the process handles
        nxt = None
        for key, buf in list(self._buffers.items()):
            if buf.deadline is None or key <= self._last_acted:
                continue
            if buf.deadline <= now:
                self._try_act(key, buf, timed_out=True)
                continue
            if buf.next_poll <= now:
                taken = self.hub.poll(now)
                if taken:
                    waited = now - (buf.deadline - self.gather_timeout_s)
                    self.node.get_logger().info(f"episode {key[0]} step {key[1]}: incomplete {waited * 1e3:.0f} ms "
                                                f"after its own observation; polling took {taken} waiting messages")
                if key <= self._last_acted:
                    continue  # what the poll took completed the step
                buf.next_poll = now + REPOLL_S
            nxt = min(buf.deadline, buf.next_poll) if nxt is None else min(nxt, buf.deadline, buf.next_poll)
        return nxt

    # -- acting --------------------------------------------------------------------------------
    def _controller_for(self, episode: int, vehicle_id: str) -> VehicleController:
        if self._binding != (episode, vehicle_id):
            self.release()
            self._binding = (episode, vehicle_id)
            self._vehicle = VehicleController(self.policy, self.comm, vehicle_id, episode)
        return self._vehicle

    def release(self) -> None:
        """Log the finished vehicle's delivered ratio per link and add it to the slot's totals."""
        if self._vehicle is None:
            return
        receiver = self._vehicle.receiver
        total = receiver.totals()
        self.link_totals.add(total)
        if total.offered:
            links = ", ".join(f"{k} {v.ratio:.2f}" for k, v in sorted(receiver.stats.items()))
            self.node.get_logger().info(
                f"{self._vehicle.vehicle_id}: delivered {total.delivered}/{total.offered} "
                f"({total.ratio:.3f}); per link: {links}")
        self._vehicle = None
        self._binding = None

    def _act(self, key: tuple[int, int], buf: _StepBuffer) -> None:
        episode, step = key
        self._swap_if_due(step)
        own = buf.own
        vehicle = self._controller_for(episode, own.vehicle_id)
        decision = vehicle.decide(step, buf.heard[self.slot], [buf.heard[s] for s in buf.others])
        self._last_acted = key
        self._buffers = {k: b for k, b in self._buffers.items() if k > key}
        if decision.accel is None:
            return
        if self.cmd_pub.get_subscription_count() == 0:
            self._await_bridge(key)
        self.seq += 1
        cmd = self._cmd_type(header=own.header, episode=episode, step=step, vehicle_id=own.vehicle_id, slot=self.slot,
                             accel=float(decision.accel), policy_hash=self._policy_hash,
                             neighbours_used=decision.neighbours_used, seq=self.seq)
        cmd.mac = auth.mac(self._cmd_key, auth.command_bytes(cmd))
        self.cmd_pub.publish(cmd)

    def _await_bridge(self, key: tuple[int, int]) -> None:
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
    """Whether this fleet's bridge (``sumo_bridge`` in the node's namespace) is on the ROS graph: says
    what a controller waits for until it appears, and when it has been gone for ``gone_after_s``
    (0: wait for a new one forever). A bridge that exits leaves the graph at once; one that was
    killed stays on it until its DDS lease runs out (20 s)."""

    CHECK_EVERY_S = 1.0
    SAY_EVERY_S = 10.0

    def __init__(self, node, gone_after_s: float, heard=lambda: None):
        # heard(): monotonic time of the newest authentic message from the bridge, or None
        self.node, self.gone_after_s, self.heard = node, gone_after_s, heard
        self.seen_at: float | None = None
        self._checked = time.monotonic()
        self._said = -float("inf")  # the first check without a bridge says so

    def bridge_gone(self) -> bool:
        """Check now and then; True once the bridge has been gone too long."""
        now = time.monotonic()
        if now - self._checked < self.CHECK_EVERY_S:
            return False
        self._checked = now
        ns = self.node.get_namespace()
        heard = self.heard()
        if heard is not None and now - heard < self.gone_after_s:
            self.seen_at = max(self.seen_at or heard, heard)
            return False
        if ("sumo_bridge", ns) in self.node.get_node_names_and_namespaces():
            self.seen_at = now
            return False
        if heard is not None:
            self.seen_at = max(self.seen_at or heard, heard)
        if self.seen_at is None:
            if now - self._said >= self.SAY_EVERY_S:
                self._said = now
                self.node.get_logger().info(f"waiting for the bridge: no sumo_bridge node in namespace {ns} yet")
            return False
        return bool(self.gone_after_s) and now - self.seen_at > self.gone_after_s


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
