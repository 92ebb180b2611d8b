"""A slot's controller driving a policy that hears the roadside unit, without ROS: the step waits for
its own roadside view (up to the gather timeout) and reads its ramp vehicles; a stale view is never
used (the step is decided on the AVs alone and counted); a policy that does not hear the unit never
waits for it; a process that does not hear the unit refuses to swap to such a policy."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
from test_roadside_messages import ROWS, view
from test_slot_controller import GATHER_S, KEYS, Controller, StubPolicy, hearing, loader_of, observation, roster

from fleet_control.roadside_view import NOT_HEARD, RoadsideHearing
from merge_scenario.roadside import ramp_features


class RoadsidePolicy(StubPolicy):
    """Accelerates by its number, plus one per neighbour and ten per ramp vehicle it heard; it records
    the ramp rows it was given."""

    def __init__(self, n: int):
        super().__init__(n)
        self.net = SimpleNamespace(config=SimpleNamespace(hears="avs+roadside"))
        self.training: dict = {}
        self.ramp_seen = []

    def act_one(self, own, position, feats, positions, ramp_features=None, ramp_positions=None):
        self.ramp_seen.append(None if ramp_features is None else (ramp_features, ramp_positions))
        ramp = 0 if ramp_features is None else len(ramp_features)
        return super().act_one(own, position, feats, positions) + 10.0 * ramp


def roadside_hearing():
    hub = hearing()
    hub.roadside = RoadsideHearing(KEYS, hub.bounds, hub._drop)
    return hub


def test_a_step_waits_for_its_view_and_reads_its_ramp_vehicles():
    hub, policy = roadside_hearing(), RoadsidePolicy(1)
    ctrl = Controller(0, hub, policy=policy)
    hub._on_roster(roster(0, (0,)))
    ctrl.own_observation(observation(0, 0))
    assert ctrl.sent == []  # everything but the step's view is in
    hub.on_roadside(view(step=0, rows=ROWS))
    assert [(key, accel) for key, accel, _, _ in ctrl.sent] == [((0, 0), 21.0)]
    feats, pos = policy.ramp_seen[-1]
    want = ramp_features(ROWS)
    assert np.array_equal(feats, want[0]) and np.array_equal(pos, want[1])
    assert ctrl.roadside_missed == 0 and ctrl.gather_timeouts == 0
    # A view that is in before the step's other messages: the step is answered as they complete it.
    hub.on_roadside(view(step=1, rows=ROWS[:1]))
    hub._on_roster(roster(1, (0,)))
    ctrl.own_observation(observation(0, 1))
    assert [(key, accel) for key, accel, _, _ in ctrl.sent][-1] == ((0, 1), 11.0)


def test_a_stale_view_is_not_used():
    hub, policy = roadside_hearing(), RoadsidePolicy(1)
    ctrl = Controller(0, hub, policy=policy)
    hub.on_roadside(view(step=0, rows=ROWS))
    hub._on_roster(roster(1, (0,)))
    before = time.perf_counter()
    ctrl.own_observation(observation(0, 1))
    assert ctrl.check_deadlines(before + GATHER_S * 0.99) is not None and ctrl.sent == []
    ctrl.check_deadlines(time.perf_counter() + GATHER_S)
    # Step 1 decided on the AVs alone: step 0's view is not step 1's.
    assert [(key, accel) for key, accel, _, _ in ctrl.sent] == [((0, 1), 1.0)] and policy.ramp_seen == [None]
    assert ctrl.roadside_missed == 1 and ctrl.gather_timeouts == 1
    assert ctrl._logger.lines[-1] == ("warning", "episode 0 step 1: acting after the 0.5 s gather timeout "
                                                 "without the roadside view")
    # A newer view than the step's (the step's own can no longer be accepted): no waiting, AVs alone.
    hub.on_roadside(view(step=3, rows=ROWS))
    hub._on_roster(roster(2, (0,)))
    ctrl.own_observation(observation(0, 2))
    assert [(key, accel) for key, accel, _, _ in ctrl.sent][-1] == ((0, 2), 1.0) and ctrl.roadside_missed == 2


def test_a_policy_that_does_not_hear_the_unit_never_waits_for_it():
    hub = roadside_hearing()
    ctrl = Controller(0, hub, policy=StubPolicy(1))
    hub._on_roster(roster(0, (0,)))
    ctrl.own_observation(observation(0, 0))
    assert [(key, accel) for key, accel, _, _ in ctrl.sent] == [((0, 0), 1.0)] and ctrl.roadside_missed == 0


def test_a_process_without_the_unit_refuses_to_swap_to_a_policy_that_hears_it():
    ctrl = Controller(0, hearing(), loader=loader_of({"p2": RoadsidePolicy(2), "p3": StubPolicy(3)}))
    ok, message = ctrl.swap.stage("p2")
    assert not ok and message == f"slot 0: refused p2: p2: {NOT_HEARD}"
    assert ctrl.swap.stage("p3")[0]
    hub = roadside_hearing()
    assert Controller(0, hub, loader=loader_of({"p2": RoadsidePolicy(2)})).swap.stage("p2")[0]
