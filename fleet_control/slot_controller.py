"""One vehicle slot's controller, without ROS: what ``av_agent_node``'s controller node does with the
messages it hears, up to the command it publishes.

It learns which AV it drives from its own observation (the bridge binds AVs to slots and publishes
the roster), hears the other slots' observations through its process's ``SharedHearing``, and for
every step gathers the neighbours the roster says are on the road, up to a gather timeout
(``StepGather``), then decides its own AV's acceleration through ``VehicleController``. Rebinding to
another vehicle (or a new episode) starts a fresh ``VehicleController``: no state leaks from one
vehicle to the next. What drives is a policy or a rule-based controller (``fleet_control.classical``),
and a swap (``PolicySwap``) may replace either with either.

A policy that hears the roadside unit (``hears`` 'avs+roadside') also waits for the step's roadside
view (up to the same gather timeout) and attends to its ramp vehicles after the neighbours. A step
decided without its own view (the timeout passed, or the newest view is of another step: a stale
view is never used) is decided on the AVs alone and counted (``roadside_missed``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from fleet_contract import auth
from fleet_control.comms import CommConfig, LinkStats
from fleet_control.controller import BadObservation, Decision, VehicleController
from fleet_control.policy_swap import PolicySwap
from fleet_control.refusals import Drops, refusal
from fleet_control.roadside_view import NOT_HEARD, hears_roadside
from fleet_control.shared_hearing import SharedHearing
from fleet_control.step_gather import REPOLL_S, Key, StepBuffer, StepGather

if TYPE_CHECKING:
    from fleet_control.policy_swap import Driver


class SlotController:
    """The controller of ``slot`` in a pool of ``pool``; ``send`` is what publishes its decisions.

    A controller that replaces a dead one (``rejoin``) answers no step before it has heard the fleet's
    state, so that its first command comes from the policy the fleet drives now, a swapped one
    included; the bridge's IDM drives the steps it leaves unanswered."""

    def __init__(self, slot: int, pool: int, policy: Driver, comm: CommConfig, keys: auth.FleetKeys,
                 hub: SharedHearing, logger: Any, gather_timeout_s: float = 0.2,
                 loader: Callable[[str], Driver] | None = None, rejoin: bool = False):
        self.slot, self.pool, self.comm, self.keys, self.hub = slot, pool, comm, keys, hub
        self._logger = logger
        self.gather_timeout_s = gather_timeout_s
        self.gather = StepGather(gather_timeout_s)
        self.gather_timeouts = 0  # steps decided after the timeout without every listed neighbour
        self.rejoin = rejoin
        self._drop = Drops(logger, f"slot {slot}")
        self._loader = loader
        self.swap = PolicySwap(policy, keys, None if loader is None else self._load, logger, f"slot {slot}",
                               self._drop)
        self.roadside_missed = 0  # steps a policy that hears the roadside decided without their view
        self.steps_without_state = 0  # steps a rejoining controller left to the bridge, waiting for the state
        self.heard_bridge: float | None = None  # monotonic time of the newest authentic bridge message
        self.link_totals = LinkStats()  # neighbour messages over all the vehicles this slot drove
        self._vehicle: VehicleController | None = None
        self._binding: tuple[int, str] | None = None  # (episode, vehicle id)
        self._own_step: Key = (-1, -1)  # newest step of an own observation

    def send(self, key: Key, own: Any, decision: Decision) -> None:
        """Publish the command ``decision`` for step ``key`` of the vehicle ``own`` observes."""
        raise NotImplementedError("the node this controller runs on publishes its commands")

    def _load(self, path: str) -> Driver:
        """``loader``'s driver for a swap; one that hears the roadside unit is refused by a process that
        does not hear it."""
        driver = self._loader(path)
        if hears_roadside(driver) and self.hub.roadside is None:
            from fleet_policy import CheckpointError

            raise CheckpointError(f"{path}: {NOT_HEARD}")
        return driver

    def dropped(self) -> dict[str, int]:
        """Messages dropped as not the bridge's (or not this fleet's), by kind and reason."""
        return self._drop.counts()

    # -- what it hears -------------------------------------------------------------------------
    def roster(self, msg: Any) -> None:
        """An authentic roster (from the process's ``SharedHearing``)."""
        key = (msg.episode, msg.step)
        buf = self.gather.buffer(key)
        if buf is None:
            return
        bound = {e.slot for e in msg.entries}
        if any(s >= self.pool for s in bound):  # no controller listens for them: nothing to wait for
            self._drop("roster", "unknown_slot")
            bound = {s for s in bound if s < self.pool}
        if self.slot not in bound:
            # No vehicle for this slot at this step: nothing to answer, nothing to keep.
            self.gather.answered(key)
            if key >= self._own_step:  # not an older roster left in DDS while detached
                self.hub.detach(self)
            return
        buf.expected = bound - {self.slot}
        self._try_act(key, buf)

    def own_observation(self, msg: Any) -> None:
        """An observation heard on this slot's own topic."""
        refused = refusal(self.keys, self.hub.bounds, self.slot, msg)
        if refused:
            self._drop("observation", refused)
            return
        self.heard_bridge = time.monotonic()
        self.hub.share(self.slot, msg)  # the process's other controllers hear it as a neighbour
        self._take(self.slot, msg)

    def neighbour(self, slot: int, msg: Any) -> None:
        """An authentic observation of another slot (from the process's ``SharedHearing``)."""
        self._take(slot, msg)

    def roadside_view(self, key: Key) -> None:
        """The roadside view of step ``key`` is in (from the process's ``SharedHearing``): that step may
        have waited for it."""
        buf = self.gather.buffers.get(key)
        if buf is not None and key > self.gather.last_acted:
            self._try_act(key, buf)

    def fleet_state(self, msg: Any) -> None:
        """The bridge's FleetState: the run and the policy the fleet drives."""
        if self.swap.observe(msg):
            for key, buf in list(self.gather.buffers.items()):  # a rejoining controller's step may wait for it
                if key > self.gather.last_acted:
                    self._try_act(key, buf)

    def _take(self, slot: int, msg: Any) -> None:
        try:
            heard = self.hub.parse(slot, msg, tuple(self.swap.policy.obs_spec.feature_names))
        except BadObservation as e:
            self._drop("observation", e.reason)
            return
        key = (msg.episode, msg.step)
        buf = self.gather.buffer(key)
        if buf is None:
            return
        buf.heard[slot] = heard
        if slot == self.slot:
            self.gather.start(buf, msg, time.perf_counter())
            self.hub.due = min(self.hub.due, buf.next_poll)
            self._own_step = key
            waiting = self.hub.attach(self, key)
            if waiting is not None:  # so a later gather timeout can be matched against the attach
                self._logger.info(f"episode {key[0]} step {key[1]}: bound to {msg.vehicle_id}, "
                                  f"listening again ({waiting} waiting messages taken)")
            if key <= self.gather.last_acted:
                return  # the messages taken on attaching completed the step
        else:
            buf.others[slot] = msg
        self._try_act(key, buf)

    # -- when a step is answered ---------------------------------------------------------------
    def _try_act(self, key: Key, buf: StepBuffer, timed_out: bool = False) -> None:
        if buf.own is None:
            return
        if self.rejoin and not self.swap.has_state:
            if timed_out:
                self._unanswered_without_state(key)
            return
        missing = buf.missing() or self._roadside_missing(key)
        if missing and not timed_out:
            return
        if missing:
            self.gather_timeouts += 1
            self._logger.warning(f"episode {key[0]} step {key[1]}: acting after the {self.gather_timeout_s:g} s "
                                 f"gather timeout without {missing}")
        self._act(key, buf)

    def _unanswered_without_state(self, key: Key) -> None:
        """A rejoining controller's step timed out before the fleet's state came: the policy it started
        with may be one the fleet swapped away from, so it does not drive (the bridge's IDM does)."""
        self.gather.answered(key)
        self.steps_without_state += 1
        if self.steps_without_state == 1:  # once: under load the state may take several steps to match
            self._logger.warning(f"episode {key[0]} step {key[1]}: no fleet state within the "
                                 f"{self.gather_timeout_s:g} s gather timeout; not driving until it is heard")

    def _roadside_missing(self, key: Key) -> str | None:
        """'the roadside view' while a policy that hears it may still get step ``key``'s."""
        hearing = self.hub.roadside
        if hearing is None or not hears_roadside(self.swap.policy) or not hearing.behind(key):
            return None
        return "the roadside view"

    def check_deadlines(self, now: float) -> float | None:
        """Act on every step whose gather timeout passed; returns the next deadline, if any."""
        if not self.gather.buffers:
            return None  # an idle slot: called after every message the process handles
        nxt = None
        for key, buf in self.gather.waiting():
            if buf.deadline <= now:
                self._try_act(key, buf, timed_out=True)
                continue
            if buf.next_poll <= now:
                taken = self.hub.poll(now)
                if taken:
                    waited = now - (buf.deadline - self.gather_timeout_s)
                    self._logger.info(f"episode {key[0]} step {key[1]}: incomplete {waited * 1e3:.0f} ms "
                                      f"after its own observation; polling took {taken} waiting messages")
                if key <= self.gather.last_acted:
                    continue  # what the poll took completed the step
                buf.next_poll = now + REPOLL_S
            nxt = min(buf.deadline, buf.next_poll) if nxt is None else min(nxt, buf.deadline, buf.next_poll)
        return nxt

    # -- acting --------------------------------------------------------------------------------
    def _controller_for(self, episode: int, vehicle_id: str) -> VehicleController:
        if self._binding != (episode, vehicle_id):
            self.release()
            self._binding = (episode, vehicle_id)
            self._vehicle = VehicleController(self.swap.policy, self.comm, vehicle_id, episode)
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
            self._logger.info(f"{self._vehicle.vehicle_id}: delivered {total.delivered}/{total.offered} "
                              f"({total.ratio:.3f}); per link: {links}")
        self._vehicle = None
        self._binding = None

    def _act(self, key: Key, buf: StepBuffer) -> None:
        episode, step = key
        swapped = self.swap.due(step)
        if swapped is not None and self._vehicle is not None:
            self._vehicle.policy = swapped
        own = buf.own
        vehicle = self._controller_for(episode, own.vehicle_id)
        ramp = None
        if hears_roadside(vehicle.policy) and self.hub.roadside is not None:
            ramp = self.hub.roadside.step_rows(key)
            self.roadside_missed += ramp is None
        decision = vehicle.decide(step, buf.heard[self.slot], [buf.heard[s] for s in buf.others], ramp)
        self.gather.answered(key)
        if decision.accel is not None:
            self.send(key, own, decision)
