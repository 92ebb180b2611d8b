"""A slot's controller without ROS: when a step is answered, what its process shares, how swaps
stage and follow the fleet's state, and when the bridge counts as gone.

Plain messages (SimpleNamespace with the fields of av_msgs), signed with a test key; a stub policy
whose action says how many neighbours it heard. The ROS nodes over these are tested in
test_agent_gather, test_controller_delivery and test_swap.
"""

from __future__ import annotations

import time
from types import SimpleNamespace

import pytest

from fleet_contract import auth
from fleet_contract.bounds import Bounds
from fleet_control.bridge_presence import GONE, WAITING, BridgePresence
from fleet_control.comms import CommConfig
from fleet_control.shared_hearing import SharedHearing
from fleet_control.slot_controller import SlotController

NAMES = ("a", "b")
KEYS = auth.FleetKeys(bytes(range(32)))
GATHER_S = 0.5


def _header():
    return SimpleNamespace(stamp=SimpleNamespace(sec=0, nanosec=0), frame_id="map")


def observation(slot, step, episode=0, **kw):
    msg = SimpleNamespace(**(dict(header=_header(), episode=episode, step=step, vehicle_id=f"rl_{slot}", slot=slot,
                                  position=300.0 - 20 * slot, speed=10.0, edge_id="e", lane_index=0,
                                  features=[0.5, 0.5], feature_names=list(NAMES)) | kw))
    msg.mac = auth.mac(KEYS.bridge, auth.observation_bytes(msg))
    return msg


def roster(step, slots, episode=0):
    msg = SimpleNamespace(header=_header(), episode=episode, step=step, unbound_vehicle_ids=[],
                          entries=[SimpleNamespace(slot=s, vehicle_id=f"rl_{s}") for s in slots])
    msg.mac = auth.mac(KEYS.bridge, auth.roster_bytes(msg))
    return msg


def fleet_state(policy_path="", policy_hash="", from_step=-1, swaps=0, sec=0):
    msg = SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=0), frame_id=""),
                          run_id="run", started_ns=1, swaps=swaps, last_nonce=0, policy_path=policy_path,
                          policy_hash=policy_hash, policy_from_step=from_step)
    msg.mac = auth.mac(KEYS.bridge, auth.state_bytes(msg))
    return msg


class StubPolicy:
    """Accelerates by its number plus the number of neighbours it heard."""

    def __init__(self, n: int):
        self.n, self.policy_hash = n, f"{n:016x}"
        self.obs_spec = SimpleNamespace(feature_names=NAMES)

    def act_one(self, own, position, feats, positions):
        return float(self.n + (0 if feats is None else len(feats)))


class Log:
    def __init__(self):
        self.lines: list[tuple[str, str]] = []

    def info(self, line):
        self.lines.append(("info", line))

    def warning(self, line):
        self.lines.append(("warning", line))

    def error(self, line):
        self.lines.append(("error", line))


class Listen:
    """What a SwitchedNode does for the hearing, with nothing waiting in DDS."""

    def __init__(self):
        self.on = False

    def switch(self, on):
        changed, self.on = on != self.on, on
        return 0 if changed else None

    def drain(self):
        return 0


class Controller(SlotController):
    def __init__(self, slot, hub, policy=None, loader=None, rejoin=False):
        super().__init__(slot, 4, policy or StubPolicy(1), CommConfig(), KEYS, hub, Log(), GATHER_S, loader, rejoin)
        self.sent = []  # (key, accel, neighbours used, policy hash)

    def send(self, key, own, decision):
        self.sent.append((key, decision.accel, decision.neighbours_used, self.swap.policy_hash))


def hearing(slots=(0,)):
    return SharedHearing(slots, KEYS, Bounds(features=len(NAMES), pool=4, vehicles=20), Listen(), Log())


def loader_of(policies):
    from fleet_policy import CheckpointError

    def load(path):
        if path not in policies:
            raise CheckpointError(f"{path}: no such checkpoint")
        return policies[path]
    return load


# -- gathering a step --------------------------------------------------------------------------
def test_a_step_is_answered_once_its_own_observation_the_roster_and_every_listed_neighbour_are_in():
    hub = hearing()
    ctrl = Controller(0, hub)
    hub._on_observation(1, observation(1, 0))  # before the slot is bound: kept for its step
    hub._on_roster(roster(0, (0, 1, 2)))
    ctrl.own_observation(observation(0, 0))
    assert ctrl.sent == [] and hub.attached == [ctrl] and hub.listen.on
    hub._on_observation(2, observation(2, 0))
    assert ctrl.sent == [((0, 0), 3.0, 2, StubPolicy(1).policy_hash)]
    assert ctrl.gather_timeouts == 0


def test_a_step_without_the_roster_or_a_neighbour_waits_for_the_gather_timeout():
    hub = hearing()
    ctrl = Controller(0, hub)
    hub._on_roster(roster(0, (0, 1)))
    before = time.perf_counter()
    ctrl.own_observation(observation(0, 0))
    after = time.perf_counter()
    assert ctrl.check_deadlines(before + GATHER_S * 0.99) is not None and ctrl.sent == []
    assert ctrl.check_deadlines(after + GATHER_S) is None
    assert [(key, n) for key, _, n, _ in ctrl.sent] == [((0, 0), 0)] and ctrl.gather_timeouts == 1
    assert ctrl._logger.lines[-1] == ("warning", "episode 0 step 0: acting after the 0.5 s gather timeout "
                                                 "without slots [1]")
    ctrl.own_observation(observation(0, 1))  # no roster yet
    ctrl.check_deadlines(time.perf_counter() + GATHER_S)
    assert ctrl._logger.lines[-1][1].endswith("without the roster")


def test_an_answered_step_drops_its_late_traffic_and_an_unbound_slot_stops_listening():
    hub = hearing()
    ctrl = Controller(0, hub)
    hub._on_roster(roster(0, (0,)))
    ctrl.own_observation(observation(0, 0))
    assert len(ctrl.sent) == 1 and ctrl.gather.buffers == {}
    hub._on_observation(1, observation(1, 0))  # late for step 0
    hub._on_roster(roster(0, (0, 1)))
    ctrl.own_observation(observation(0, 0))
    assert len(ctrl.sent) == 1 and ctrl.gather.buffers == {}
    hub._on_roster(roster(1, (1,)))  # no vehicle for slot 0 at step 1
    assert hub.attached == [] and not hub.listen.on and ctrl.gather.last_acted == (0, 1)


def test_a_listed_slot_beyond_the_pool_is_counted_and_not_waited_for():
    hub = hearing()
    ctrl = Controller(0, hub)
    hub._on_roster(roster(0, (0, 7)))  # within the bounds (two entries), but no controller hears slot 7
    ctrl.own_observation(observation(0, 0))
    assert [(key, n) for key, _, n, _ in ctrl.sent] == [((0, 0), 0)] and ctrl.gather_timeouts == 0
    assert ctrl.dropped() == {"roster_unknown_slot": 1}


def test_a_rejoining_controller_waits_for_the_fleet_state():
    hub = hearing()
    ctrl = Controller(0, hub, rejoin=True)
    hub._on_roster(roster(0, (0,)))
    ctrl.own_observation(observation(0, 0))
    assert ctrl.sent == []
    ctrl.fleet_state(fleet_state())
    assert [key for key, *_ in ctrl.sent] == [(0, 0)] and ctrl.gather_timeouts == 0
    # a step that times out without it is left to the bridge (said once), not driven by the policy the
    # controller started with, which the fleet may have swapped away from
    late = Controller(1, hearing((1,)), rejoin=True)
    late.hub._on_roster(roster(0, (1,)))
    for step in (0, 1):
        late.own_observation(observation(1, step))
        late.check_deadlines(time.perf_counter() + GATHER_S)
    assert late.sent == [] and late.steps_without_state == 2 and late.gather_timeouts == 0
    assert [line for _, line in late._logger.lines if "no fleet state" in line] == [
        "episode 0 step 0: no fleet state within the 0.5 s gather timeout; not driving until it is heard"]
    late.own_observation(observation(1, 2))
    late.fleet_state(fleet_state())  # the state comes: the step waits for its roster as any step does
    assert late.sent == []
    late.check_deadlines(time.perf_counter() + GATHER_S)
    assert [key for key, *_ in late.sent] == [(0, 2)] and late.gather_timeouts == 1


# -- what a process shares ---------------------------------------------------------------------
def test_a_process_authenticates_and_parses_each_message_once_for_all_its_controllers():
    hub = hearing((0, 1))
    a, b = Controller(0, hub), Controller(1, hub)
    forged = observation(2, 0)
    forged.mac = bytes(32)
    hub._on_observation(2, forged)
    hub._on_observation(2, observation(3, 0))  # slot 3's observation copied onto slot 2's topic
    hub._on_roster(roster(0, (0, 1, 2)))
    hub._on_observation(2, observation(2, 0))
    a.own_observation(observation(0, 0))  # shared with b as its neighbour
    b.own_observation(observation(1, 0))
    assert [(c.slot, n) for c in (a, b) for _, _, n, _ in c.sent] == [(0, 2), (1, 2)]
    assert hub.dropped() == {"observation_forged": 1, "observation_misslotted": 1}
    msg = hub._steps[(0, 0)].observations[2]
    assert hub.parse(2, msg, NAMES) is hub.parse(2, msg, NAMES)


def test_a_process_keeps_only_its_newest_steps():
    hub = hearing()
    for step in range(4):
        hub._on_roster(roster(step, (0,)))
    assert sorted(hub._steps) == [(0, 2), (0, 3)]


def test_a_malformed_observation_is_dropped_with_its_reason():
    hub = hearing()
    ctrl = Controller(0, hub)
    hub._on_roster(roster(0, (0, 1)))
    ctrl.own_observation(observation(0, 0))
    hub._on_observation(1, observation(1, 0, feature_names=list(NAMES[::-1])))
    ctrl.own_observation(observation(0, 1, position=float("inf")))
    assert ctrl.dropped() == {"observation_nonfinite": 1, "observation_wrong_features": 1}


# -- swaps -------------------------------------------------------------------------------------
def test_a_staged_swap_drives_from_its_step():
    hub = hearing()
    ctrl = Controller(0, hub, loader=loader_of({"p2": StubPolicy(2)}))
    assert ctrl.swap.stage("p2", at_step=2)[0]
    assert not ctrl.swap.stage("missing", at_step=2)[0]  # refused: the staged one stays
    for step in range(4):
        hub._on_roster(roster(step, (0,)))
        ctrl.own_observation(observation(0, step))
    assert [(key[1], accel, h) for key, accel, _, h in ctrl.sent] == [
        (0, 1.0, StubPolicy(1).policy_hash), (1, 1.0, StubPolicy(1).policy_hash),
        (2, 2.0, StubPolicy(2).policy_hash), (3, 2.0, StubPolicy(2).policy_hash)]


def test_following_the_fleet_state_loads_its_policy_and_refuses_a_hash_mismatch():
    p2, p3 = StubPolicy(2), StubPolicy(3)
    ctrl = Controller(0, hearing(), loader=loader_of({"p2": p2, "p3": p3}))
    ctrl.fleet_state(fleet_state("p2", p2.policy_hash, from_step=5, swaps=1))
    assert ctrl.swap.pending == (p2, 5)
    ctrl.fleet_state(fleet_state("p2", p2.policy_hash, from_step=-1, swaps=1, sec=1))  # the swap took effect
    assert ctrl.swap.pending == (p2, -1)
    assert ctrl.swap.due(0) is p2 and ctrl.swap.policy_hash == p2.policy_hash
    ctrl.fleet_state(fleet_state("p3", "0123456789abcdef", swaps=2))  # p3 is not what the fleet drives
    assert ctrl.swap.pending is None and ctrl.swap.policy is p2
    assert ctrl._logger.lines[-1][0] == "error" and "not the fleet's 0123456789abcdef" in ctrl._logger.lines[-1][1]


def test_an_unsigned_or_forged_state_is_counted_and_ignored():
    ctrl = Controller(0, hearing(), loader=loader_of({"p2": StubPolicy(2)}))
    forged = fleet_state("p2", StubPolicy(2).policy_hash)
    forged.mac = bytes(32)
    unsigned = fleet_state("p2", StubPolicy(2).policy_hash)
    unsigned.mac = b""
    for msg in (forged, unsigned):
        ctrl.fleet_state(msg)
    assert ctrl.swap.pending is None and not ctrl.swap.has_state
    assert ctrl.dropped() == {"state_forged": 1, "state_unauthenticated": 1}


def test_a_load_policy_request_is_gated_and_answered_signed():
    service = "/av/slot_0/load_policy"
    ctrl = Controller(0, hearing(), loader=loader_of({"p2": StubPolicy(2)}))

    def request(path, at_step=-1):
        r = SimpleNamespace(path=path, at_step=at_step, run_id="", expires_ns=0, nonce=0, mac=b"")
        return auth.sign_request(KEYS, service, r, "run", auth.deadline_ns(60))

    def answer(req):
        return ctrl.swap.request(service, req, SimpleNamespace(success=None, message="", policy_hash="",
                                                               nonce=0, mac=b""), time.time_ns())

    req = request("p2")
    early = answer(req)  # no fleet state yet: refused for now (signed, so the bridge asks again), not counted
    assert auth.refused_for_now(early) and auth.reply_is_authentic(KEYS, service, req, early)
    assert ctrl.dropped() == {} and ctrl.swap.pending is None
    ctrl.fleet_state(fleet_state())
    req = request("p2", at_step=3)
    ok = answer(req)
    assert ok.success and ok.policy_hash == StubPolicy(2).policy_hash and ctrl.swap.pending[1] == 3
    assert auth.reply_is_authentic(KEYS, service, req, ok)
    cancel = answer(request(""))
    assert cancel.success and ctrl.swap.pending is None
    forged = request("p2")
    forged.mac = bytes(32)
    assert not answer(forged).success and ctrl.dropped() == {"load_policy_forged": 1}


# -- the bridge's presence ---------------------------------------------------------------------
def test_the_bridge_is_waited_for_then_gone_after_its_timeout():
    presence = BridgePresence(gone_after_s=5.0, now=0.0)
    assert not presence.due(0.5) and presence.due(1.0)
    assert presence.check(1.0, None, lambda: False) == WAITING
    assert presence.check(2.0, None, lambda: False) is None  # said at most every SAY_EVERY_S
    assert presence.check(3.0, 2.5, lambda: pytest.fail("a recent message needs no graph look-up")) is None
    assert presence.check(8.0, 2.5, lambda: True) is None  # still on the graph (a killed bridge's lease)
    assert presence.check(13.0, 2.5, lambda: False) is None
    assert presence.check(13.5, 2.5, lambda: False) == GONE
    assert BridgePresence(0.0, now=0.0).check(100.0, 1.0, lambda: False) is None  # 0: wait forever
