"""The SUMO bridge node: owns the simulation and exchanges observations and commands over ROS.

Each control step it binds new AVs to free controller slots, publishes the fleet's clock
(``<ns>/clock``: the sim time, running on across episodes), the roster and every bound AV's
observation, collects the controllers' acceleration commands (see ``inbox`` for which ones count)
and applies them through the same ``MergeSimulation.step`` the trainer and the
evaluator use. In lockstep it waits for every bound slot's command up to a deadline; in free-run it
steps on a wall-clock timer and whatever came late is stale. AVs without a command are driven by
SUMO's IDM and counted.

In free-run the controllers always get at least half a tick after a step's observations are out.
When the bridge itself runs late, its clock slips (counted as ``clock_slips``) rather than count
their commands missing. On this machine a step's observations once went out 0.27 s late, as a new
participant (an ``avfleet swap``) joined the domain; the controllers answered 5 ms after they got
them, but after the tick, so every bound slot counted a missing command.
"""

from __future__ import annotations

import secrets
import statistics
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from fleet_contract import auth, rosenv, topics
from fleet_contract.bounds import Bounds, bounded
from fleet_control.slots import SlotPool
from sumo_bridge_node.inbox import REJECT_REASONS, CommandGate, CommandInbox
from sumo_bridge_node.supervision import Supervision


@dataclass(frozen=True)
class BridgeOptions:
    pool: int = 20
    sync: str = "lockstep"          # or "free-run"
    deadline_s: float = 0.5         # lockstep: longest wait for the commands of one step
    # Simulated seconds per wall-clock second: free-run's clock (None: 1); in lockstep an upper bound
    # (None: as fast as the controllers answer), so that an episode lasts a known wall time at least.
    real_time_factor: float | None = None
    ready_timeout_s: float = 60.0   # how long to wait for the controllers to be discovered
    wait_for_agents: bool = True
    allow_partial: bool = False     # start after the ready timeout without every controller

    def __post_init__(self):
        if self.sync not in ("lockstep", "free-run"):
            raise ValueError(f"sync must be 'lockstep' or 'free-run', got {self.sync!r}")
        if self.pool < 0:
            raise ValueError(f"pool must be >= 0, got {self.pool}")
        if not self.deadline_s > 0:
            raise ValueError(f"deadline must be > 0 s, got {self.deadline_s}")
        if self.real_time_factor is not None and not self.real_time_factor > 0:
            raise ValueError(f"real-time factor must be > 0, got {self.real_time_factor}")


# How long the bridge waits for a controller's authentic answer before sending the same request again.
RESEND_S = 1.0
KEY_HINT = " (a swap needs the fleet's key: avfleet swap --key-file)"


class FleetNotReady(RuntimeError):
    """The ready timeout passed without every slot's controller (and partial fleets were not allowed)."""


@dataclass
class PolicySpan:
    """A run of steps during which the same set of policies drove (one policy, except mid-swap)."""

    policy_hash: str
    first_step: int
    last_step: int
    commands: int = 0
    slots: list[int] = field(default_factory=list)  # slots that sent commands with this hash


@dataclass
class EpisodeLog:
    """What the bridge saw of the fleet during one episode, beside the scenario's metrics."""

    commands_applied: int = 0
    commands_missing: int = 0
    neighbours_used: list[int] = field(default_factory=list)
    policies: list[PolicySpan] = field(default_factory=list)
    avs_uncontrolled: int = 0
    clock_slips: int = 0  # free-run steps whose observations went out too late to keep the clock
    _open: list[PolicySpan] = field(default_factory=list)

    def record_policies(self, step: int, hashes: dict[int, str]) -> None:
        """Extend the open spans while the step's set of policy hashes stays the same."""
        used = sorted(set(hashes.values()))
        if not used:
            return  # no command this step (no AV bound): the open spans go on
        if used != [p.policy_hash for p in self._open]:
            self._open = [PolicySpan(h, step, step) for h in used]
            self.policies.extend(self._open)
        for span in self._open:
            span.last_step = step
            for slot, h in hashes.items():
                if h == span.policy_hash:
                    span.commands += 1
                    if slot not in span.slots:
                        span.slots.append(slot)


def _ranges(slots: list[int]) -> str:
    """[0, 1, 2, 5] -> '0-2, 5'."""
    out, start = [], None
    for i, s in enumerate(slots):
        if start is None:
            start = s
        if i + 1 == len(slots) or slots[i + 1] != s + 1:
            out.append(f"{start}" if start == s else f"{start}-{s}")
            start = None
    return ", ".join(out)


def latency_summary(latencies_ms: list[float]) -> dict[str, float | None]:
    if not latencies_ms:
        return {"p50": None, "p99": None}
    return {"p50": float(statistics.median(latencies_ms)),
            "p99": float(np.percentile(latencies_ms, 99))}


class Bridge:
    """The bridge's logic on one rclpy node. ``run_episode`` drives one episode to its end."""

    def __init__(self, node, executor, sim, options: BridgeOptions, keys: auth.FleetKeys,
                 supervision: Supervision | None = None):
        import av_msgs.msg
        import rosgraph_msgs.msg
        import std_msgs.msg

        from merge_scenario import ACCEL_BOUNDS, FEATURE_NAMES

        self.node, self.executor, self.sim, self.options = node, executor, sim, options
        self._msg = av_msgs.msg
        self._clock_type = rosgraph_msgs.msg.Clock
        self._header_type = std_msgs.msg.Header
        self.feature_names = list(FEATURE_NAMES)
        self.pool = SlotPool(options.pool)
        self.inbox = CommandInbox(ACCEL_BOUNDS)
        self.keys = keys
        self.gate = CommandGate(keys)
        # The run's identity: swap requests name it, so that one captured in another run is refused.
        self.run_id, self.started_ns = secrets.token_hex(16), time.time_ns()
        self.requests = auth.RequestGate(keys, run_id=self.run_id)
        self.rejections = auth.RejectionLog()
        self.supervision = supervision
        self.restarting: set[int] = set()  # slots whose controller was restarted, until discovered
        self._dead_endpoints: dict[int, dict[str, set[bytes]]] = {}
        self.slot_events: list[dict] = []  # every slot taken out of or put back into the pool
        self.started = False  # the first step has begun
        # Messages per topic (contract names) this bridge published or took: what a recorder must hold.
        self.traffic: Counter = Counter()
        # The fleet's clock runs on across episodes: the sim time of the episodes before this one.
        self.clock_base_s = 0.0
        # Publishers of more of a step's messages, called as publish(episode, step, header) after the
        # clock and before the roster (the roadside node's, when the fleet runs with one).
        self.step_publishers: list[Callable[[int, int, object], None]] = []
        qos = topics.reliable()
        self.clock_pub = node.create_publisher(self._clock_type, topics.CLOCK, qos)
        self.roster_pub = node.create_publisher(av_msgs.msg.FleetRoster, topics.ROSTER, qos)
        self.obs_pubs = [node.create_publisher(av_msgs.msg.Observation, topics.observation(s), qos)
                         for s in range(options.pool)]
        for s in range(options.pool):
            # Raw: an oversized command is refused before it is deserialized (fleet_contract.bounds).
            node.create_subscription(av_msgs.msg.AccelCmd, topics.accel_cmd(s), bounded(
                av_msgs.msg.AccelCmd, Bounds.command_bytes(), lambda m, s=s: self._on_command(s, m),
                lambda s=s: self._refuse(s, "oversized")), topics.reader(), raw=True)
        import av_msgs.srv

        self._load_type = av_msgs.srv.LoadPolicy
        self.service = node.create_service(av_msgs.srv.LoadPolicy, topics.LOAD_POLICY, self._on_load_policy)
        self.state_pub = node.create_publisher(av_msgs.msg.FleetState, topics.STATE, topics.state())
        self.state = av_msgs.msg.FleetState(run_id=self.run_id, started_ns=self.started_ns, policy_from_step=-1)
        self._publish_state()
        self._deadline = 0.0
        self._swap_node = None  # created on the first fleet-wide swap
        # For benchmarks: (episode, step, wall-clock time the step opened, ms spent collecting).
        self.step_timing: list[tuple[int, int, float, float]] = []
        self.swaps: list[dict] = []

    # -- fleet-wide policy swap ----------------------------------------------------------------
    def _publish_state(self, **changes) -> None:
        """Sign and publish the fleet's state (transient local: a late joiner gets the newest)."""
        for name, value in changes.items():
            setattr(self.state, name, value)
        now = self.clock_base_s + (self.sim.time if self.started else 0.0)  # the fleet's clock
        self.state.header = self._header_type(stamp=self._stamp(now), frame_id=topics.FRAME_ID)
        self.state_pub.publish(self._signed(auth.state_bytes, self.state))

    def _swap_clients(self) -> dict:
        """Each slot's load_policy client, on a node of its own made on first use."""
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        if self._swap_node is None:
            # A second node on its own executor: the bridge's executor is busy running this callback.
            # Hidden (a leading underscore): a helper a user need not see in `ros2 node list`.
            self._swap_node = rclpy.create_node("_sumo_bridge_swap", namespace=self.node.get_namespace(),
                                                context=self.node.context)
            self._swap_executor = SingleThreadedExecutor(context=self.node.context)
            self._swap_executor.add_node(self._swap_node)
            self._clients = {s: self._swap_node.create_client(self._load_type, topics.controller_load_policy(s))
                             for s in range(self.options.pool)}
        return self._clients

    def _controllers_call(self, requests: dict[int, object], timeout_s: float) -> dict[int, object]:
        """Send every slot's controller its signed request and wait for their authentic answers
        (None: none within ``timeout_s``).

        A controller is ready when it has answered, not when its server is discovered: a server
        that has not yet matched the client's reply reader loses its answer. So a slot without an
        authentic answer gets the same request again every RESEND_S; a controller that already acted
        on it answers again from its cache, with no new effect."""
        clients = self._swap_clients()
        expires = auth.deadline_ns(timeout_s)
        signed = {s: auth.sign_request(self.keys, clients[s].service_name, r, self.run_id, expires)
                  for s, r in requests.items()}
        self.state.last_nonce = max([self.state.last_nonce, *(r.nonce for r in signed.values())])
        futures: dict[int, list] = {s: [] for s in signed}
        sent: dict[int, float] = {}
        answers: dict[int, object] = {}
        deadline = time.monotonic() + timeout_s
        while len(answers) < len(signed) and time.monotonic() < deadline:
            now = time.monotonic()
            for s in signed.keys() - answers.keys():
                if now - sent.get(s, -RESEND_S) >= RESEND_S:
                    futures[s].append(clients[s].call_async(signed[s]))
                    sent[s] = now
            rosenv.spin_once(self._swap_executor, 0.05)
            for s in signed.keys() - answers.keys():
                if (answer := self._authentic_answer(s, clients[s], signed[s], futures[s])) is not None:
                    answers[s] = answer
        for s, pending in futures.items():
            for future in pending:
                clients[s].remove_pending_request(future)
        return {s: answers.get(s) for s in requests}

    def _authentic_answer(self, slot: int, client, request, futures: list):
        """The first answer among ``futures`` signed by the fleet for ``request``; one without a valid
        MAC comes from a stranger's server on the slot's service: it is counted and ignored. A
        refusal that only says the controller has not heard this run's state yet counts as none."""
        for future in [f for f in futures if f.done()]:
            futures.remove(future)
            answer = future.result()
            if not auth.reply_is_authentic(self.keys, client.service_name, request, answer):
                self._log_rejection(f"slot {slot} load_policy", "reply_not_signed")
            elif not auth.refused_for_now(answer):
                return answer
        return None

    def _on_load_policy(self, request, response):
        """Swap every controller at one step boundary, or none (two phases: stage, then keep or cancel)."""
        service = self.service.service_name
        refused = self.requests.check(service, request, time.time_ns())
        if refused == auth.RESENT:
            return self.requests.resend(response)  # the answer to it was lost: the same answer again
        if refused:
            response.success = False
            response.message = auth.refusal(refused) + (KEY_HINT if refused in auth.NOT_SIGNED else "")
            self._log_rejection("load_policy", refused)
            # A request not signed with the key gets no signed answer: the MAC would vouch for nothing.
            return response if refused in auth.NOT_SIGNED else self.requests.answer(service, request, response)
        self._swap_fleet(request, response)
        return self.requests.answer(service, request, response)

    def _swap_fleet(self, request, response) -> None:
        t0 = time.perf_counter()
        current = self.inbox.step  # the step being collected now; its commands are already on their way
        at = current + 1 if request.at_step < 0 else request.at_step
        if not request.path:
            response.success, response.message = False, "refused: no checkpoint path"
            return
        if at <= current:
            response.success = False
            response.message = f"step {at} has already started (now at step {current})"
            return
        slots = range(self.options.pool)
        requests = {s: self._load_type.Request(path=request.path, at_step=at) for s in slots}
        # While the fleet is still starting, wait for its controllers as long as the fleet itself would.
        wait_s = 30.0 if self.started else max(30.0, self.options.ready_timeout_s)
        answers = self._controllers_call(requests, wait_s)
        lines = [a.message if a is not None else f"slot {s}: no answer" for s, a in answers.items()]
        ok = all(a is not None and a.success for a in answers.values())
        hashes = {a.policy_hash for a in answers.values() if a is not None and a.success}
        if ok and len(hashes) == 1:
            response.success, response.policy_hash = True, hashes.pop()
            response.message = f"every controller swaps to {response.policy_hash} at step {at}\n" + "\n".join(lines)
            self._publish_state(swaps=self.state.swaps + 1, policy_path=request.path,
                                policy_hash=response.policy_hash, policy_from_step=at)
        else:
            staged = [s for s, a in answers.items() if a is not None and a.success]
            self._controllers_call({s: self._load_type.Request(path="", at_step=-1) for s in staged}, 30.0)
            # The refused swap's requests are above the floor now too: none of them can be replayed.
            self._publish_state()
            response.success = False
            response.message = "no controller swapped: " + "; ".join(
                line for line, a in zip(lines, answers.values()) if a is None or not a.success)
        self.node.get_logger().info(response.message.splitlines()[0])
        self.swaps.append({"requested_wall": time.time() - (time.perf_counter() - t0), "during_step": current,
                           "at_step": at, "success": response.success,
                           "load_ms": (time.perf_counter() - t0) * 1e3})
        # The fleet waited for the swap, not for its commands: give the step that time back.
        self._deadline += time.perf_counter() - t0

    # -- ROS callbacks -------------------------------------------------------------------------
    def _refuse(self, slot: int, reason: str) -> None:
        self.inbox.rejected[reason] += 1
        self._log_rejection(f"slot {slot}", reason)

    def _on_command(self, slot: int, msg) -> None:
        self.traffic[topics.accel_cmd(slot)] += 1
        reason = self.gate.check(slot, msg)
        if reason:
            self.inbox.rejected[reason] += 1
        else:
            reason = self.inbox.offer(slot, msg.episode, msg.step, msg.vehicle_id, msg.accel,
                                      msg.policy_hash, msg.neighbours_used, time.perf_counter())
        if reason and reason != "stale":  # late commands are normal in free-run: only counted
            self._log_rejection(f"slot {slot}", reason)

    def _log_rejection(self, sender: str, reason: str) -> None:
        line = self.rejections.note(sender, reason, time.monotonic())
        if line:
            self.node.get_logger().warning(line)

    # -- fleet readiness and supervision --------------------------------------------------------
    def _listeners(self) -> dict[str, set[int]]:
        """This namespace's listening nodes on the roster (one per controller process,
        ``topics.listener``), with the slots each hears for."""
        ns = self.node.get_namespace()
        infos = self.node.get_subscriptions_info_by_topic(self.node.resolve_topic_name(topics.ROSTER))
        return {i.node_name: slots for i in infos
                if i.node_namespace == ns and (slots := topics.listener_slots(i.node_name)) is not None}

    def _controller_endpoints(self, slot: int) -> dict[str, set[bytes]]:
        """The DDS endpoints, by GID, through which slot's controller (named ``av_controller_<k>`` in
        this namespace) publishes its commands and listens to its observations and the fleet's state
        (a restarted one loads the fleet's policy from it), and its process's listening node
        (``topics.listener``) to the roster."""
        node, ns = self.node, self.node.get_namespace()
        name = f"av_controller_{slot}"

        def gids(infos, owner) -> set[bytes]:
            return {bytes(i.endpoint_gid) for i in infos if i.node_namespace == ns and owner(i.node_name)}

        def controller(node_name: str) -> bool:
            return node_name == name

        def hears(node_name: str) -> bool:
            return slot in (topics.listener_slots(node_name) or ())

        resolve = node.resolve_topic_name
        return {"cmd": gids(node.get_publishers_info_by_topic(resolve(topics.accel_cmd(slot))), controller),
                "obs": gids(node.get_subscriptions_info_by_topic(resolve(topics.observation(slot))), controller),
                "state": gids(node.get_subscriptions_info_by_topic(resolve(topics.STATE)), controller),
                "roster": gids(node.get_subscriptions_info_by_topic(resolve(topics.ROSTER)), hears)}

    def _controller_discovered(self, slot: int) -> bool:
        """Whether slot's controller is on the graph with every endpoint, other than those of a dead
        predecessor (DDS keeps a killed participant's endpoints until its lease, 20 s, runs out)."""
        dead = self._dead_endpoints.get(slot, {})
        return all(gids - dead.get(kind, set()) for kind, gids in self._controller_endpoints(slot).items())

    def _supervise(self, episode: int, step: int) -> None:
        """Apply the launcher's news: a dead controller's slot leaves the pool at once (its AV is
        rebound or goes to IDM this very step); a restarted one returns once it is discovered."""
        if self.supervision is not None:
            for verb, slots in self.supervision.poll():
                for slot in slots:
                    if verb == "down":
                        self._dead_endpoints[slot] = self._controller_endpoints(slot)
                        vehicle = self.pool.take_out(slot)
                        self.restarting.discard(slot)
                        self.inbox.bindings.pop(slot, None)  # the step in progress stops waiting for it
                        self._slot_event(episode, step, slot, "out", vehicle)
                    else:
                        self.restarting.add(slot)
        for slot in sorted(self.restarting):
            if self._controller_discovered(slot):
                self.restarting.discard(slot)
                self.pool.put_back(slot)
                self._slot_event(episode, step, slot, "back", None)

    def _slot_event(self, episode: int, step: int, slot: int, event: str, vehicle: str | None) -> None:
        self.slot_events.append({"episode": episode, "step": step, "slot": slot, "event": event, "vehicle": vehicle,
                                 "wall": time.time()})
        what = (f"out of the pool (its controller died; {vehicle or 'no AV'} is rebound or driven by IDM)"
                if event == "out" else "back in the pool (its controller was restarted)")
        self.node.get_logger().warning(f"episode {episode} step {step}: slot {slot} {what}")

    def wait_for_fleet(self) -> float:
        """Seconds until every slot's controller is matched on every topic it needs (or timeout)."""
        t0 = time.monotonic()
        n = self.options.pool
        if not self.options.wait_for_agents or n == 0:
            return 0.0

        def ready() -> bool:
            # Matched readers, so that nothing published now is lost: the roster by every process's
            # listening node, slot s's observation by its controller and every listening node that
            # does not hear for s; and the controllers by name, so that a stranger's subscriptions on
            # the domain do not count as the fleet's.
            listeners = list(self._listeners().values())
            return (self.roster_pub.get_subscription_count() >= len(listeners)
                    and all(p.get_subscription_count() >= 1 + sum(s not in heard for heard in listeners)
                            for s, p in enumerate(self.obs_pubs))
                    and all(self._controller_discovered(s) for s in range(n)))

        while not ready():
            if time.monotonic() - t0 > self.options.ready_timeout_s:
                missing = [s for s in range(n) if not self._controller_discovered(s)]
                what = (f"no controller for slots {_ranges(missing)}" if missing
                        else "the controllers are discovered but not yet matched on every topic")
                if not self.options.allow_partial:
                    raise FleetNotReady(f"fleet not ready after {self.options.ready_timeout_s:g} s: {what} in "
                                        f"namespace {self.node.get_namespace()} (--allow-partial starts anyway)")
                self.node.get_logger().warning(f"fleet not ready after {self.options.ready_timeout_s:g} s: {what}; "
                                               "starting anyway (--allow-partial)")
                break
            rosenv.spin_once(self.executor, 0.05)
        return time.monotonic() - t0

    # -- one episode ---------------------------------------------------------------------------
    def _publish_step(self, episode: int, step: int) -> None:
        m = self._msg
        stamp = self._stamp(self.clock_base_s + self.sim.time)
        header = self._header_type(stamp=stamp, frame_id=topics.FRAME_ID)
        self.clock_pub.publish(self._clock_type(clock=stamp))
        self.traffic[topics.CLOCK] += 1
        for publish in self.step_publishers:
            publish(episode, step, header)
        self.roster_pub.publish(self._signed(auth.roster_bytes, m.FleetRoster(
            header=header, episode=episode, step=step,
            entries=[m.RosterEntry(slot=s, vehicle_id=v) for s, v in self.pool.bound.items()],
            unbound_vehicle_ids=list(self.pool.unbound))))
        self.traffic[topics.ROSTER] += 1
        obs = self.sim.observations()
        for slot, vid in self.pool.bound.items():
            o = obs[vid]
            self.obs_pubs[slot].publish(self._signed(auth.observation_bytes, m.Observation(
                header=header, episode=episode, step=step, vehicle_id=vid, slot=slot,
                position=float(o.position), speed=float(o.speed), edge_id=o.edge,
                lane_index=int(o.lane), features=np.asarray(o.features, np.float32).tolist(),
                feature_names=self.feature_names)))
            self.traffic[topics.observation(slot)] += 1

    def _signed(self, encode, msg):
        msg.mac = auth.mac(self.keys.bridge, encode(msg))
        return msg

    @staticmethod
    def _stamp(t: float):
        from builtin_interfaces.msg import Time

        ns = int(round(t * 1e9))
        return Time(sec=ns // 10**9, nanosec=ns % 10**9)

    def _collect(self, tick_deadline: float) -> None:
        """Spin until every bound slot answered (lockstep) or the deadline passes."""
        lockstep = self.options.sync == "lockstep"
        self._deadline = tick_deadline
        while not (lockstep and self.inbox.complete):
            left = self._deadline - time.perf_counter()
            if left <= 0:
                break
            rosenv.spin_once(self.executor, min(left, 0.05))
            if self.supervision is not None and not self.inbox.complete:
                self._supervise(self.inbox.episode, self.inbox.step)

    def _hold(self, until: float) -> float:
        """Paced lockstep: serve callbacks until ``until``; the next tick counts from the later of it
        and now, so that a step that ran late is not caught up by a burst of fast ones."""
        while (left := until - time.perf_counter()) > 0:
            rosenv.spin_once(self.executor, min(left, 0.05))
        return max(until, time.perf_counter())

    def _warn_missing(self, episode: int, step: int, slots: set[int]) -> None:
        """Once per outage: a slot that keeps missing (a dead controller) is counted, not logged, every step."""
        wait = (f"the {self.options.deadline_s:g} s lockstep deadline" if self.options.sync == "lockstep"
                else "the free-run tick")
        vehicles = ", ".join(f"slot {s} ({self.inbox.bindings[s]})" for s in sorted(slots))
        self.node.get_logger().warning(f"episode {episode} step {step}: no command within {wait} from {vehicles}; "
                                       "IDM drives them this step (later misses in a row are only counted)")

    def run_episode(self, episode: int, seed: int,
                    on_step: Callable[[int], None] | None = None) -> dict:
        sim, opts = self.sim, self.options
        sim.reset(seed)
        self.started = True
        self.pool.reset()
        log = EpisodeLog()
        missing: set[int] = set()  # slots whose command for the last step did not come in time
        period = sim.cfg.control_dt / (opts.real_time_factor or 1.0)
        next_tick = time.perf_counter()
        done = False
        while not done:
            step = sim.step_index
            self._supervise(episode, step)
            self.pool.update(list(sim.av_ids))
            opened, opened_wall = time.perf_counter(), time.time()
            self.inbox.open(episode, step, self.pool.bound, opened)
            self._publish_step(episode, step)
            if opts.sync == "lockstep":
                self._collect(time.perf_counter() + opts.deadline_s)
                if opts.real_time_factor is not None:
                    next_tick = self._hold(next_tick + period)
            else:
                published = time.perf_counter()
                next_tick += period
                if published + period / 2 > next_tick:
                    log.clock_slips += 1
                    if log.clock_slips == 1:
                        self.node.get_logger().warning(
                            f"episode {episode} step {step}: observations out "
                            f"{(published - next_tick + period) * 1e3:.0f} ms into a {period * 1e3:.0f} ms "
                            "tick; the clock slips to give the controllers half a tick (later slips are only counted)")
                self._collect(max(next_tick, published + period / 2))
                next_tick = max(next_tick, self._deadline)  # a slip or a swap moves the clock
            self.step_timing.append((episode, step, opened_wall, (time.perf_counter() - opened) * 1e3))
            log.commands_applied += len(self.inbox.accepted)
            log.commands_missing += self.inbox.missing
            missing_before, missing = missing, self.inbox.missing_slots
            if missing - missing_before:
                self._warn_missing(episode, step, missing - missing_before)
            log.neighbours_used.extend(self.inbox.neighbours.values())
            log.record_policies(step, self.inbox.hashes)
            result = sim.step(self.inbox.actions())
            done = result.done
            if 0 <= self.state.policy_from_step <= step:
                # The swap has taken effect: a controller restarted from now on, in this episode or a
                # later one (whose steps count from 0 again), drives the fleet's policy at once.
                self._publish_state(policy_from_step=-1)
            if on_step:
                on_step(step)
        log.avs_uncontrolled = len(self.pool.ever_unbound)
        self.clock_base_s += sim.time
        return self._episode_report(episode, seed, log)

    def _episode_report(self, episode: int, seed: int, log: EpisodeLog) -> dict:
        report = {"episode": episode, "seed": seed, **self.sim.metrics().to_dict()}
        report.update(
            commands_applied=log.commands_applied,
            commands_missing=log.commands_missing,
            avs_uncontrolled=log.avs_uncontrolled,
            clock_slips=log.clock_slips,
            neighbours_used_mean=float(np.mean(log.neighbours_used)) if log.neighbours_used else None,
            neighbours_used_max=max(log.neighbours_used, default=None),
            policies=[{**vars(p), "slots": sorted(p.slots)} for p in log.policies],
        )
        return report

    def close(self) -> None:
        if self._swap_node is not None:
            self._swap_executor.shutdown()
            self._swap_node.destroy_node()
            self._swap_node = None

    def fleet_counters(self) -> dict:
        """Whole-run counters: rejections by reason and the control-loop latency."""
        rejected = {r: self.inbox.rejected.get(r, 0) for r in REJECT_REASONS}
        swaps_refused = {r: n for (sender, r), n in self.rejections.totals.items() if sender == "load_policy"}
        return {
            "commands_rejected": {"total": sum(rejected.values()), **rejected},
            "load_policy_refused": {"total": sum(swaps_refused.values()), **swaps_refused},
            "slot_events": self.slot_events,
            "control_latency_ms": latency_summary(self.inbox.latencies_ms),
        }
