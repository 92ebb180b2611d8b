"""Bad input is refused with a reason, never a crash: properties over generated messages and settings."""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet_control.controller import BadObservation, Heard, heard_from
from merge_scenario import FEATURE_NAMES, ScenarioError, get_scenario
from merge_scenario.config import ScenarioConfig
from sumo_bridge_node.inbox import CommandInbox

NAMES = list(FEATURE_NAMES)
any_float = st.floats(allow_nan=True, allow_infinity=True, width=32)


@settings(max_examples=400, deadline=None)
@given(features=st.lists(any_float, max_size=8),
       names=st.one_of(st.just(NAMES), st.lists(st.sampled_from(NAMES + ["x"]), max_size=6)),
       position=st.floats(allow_nan=True, allow_infinity=True))
def test_an_observation_becomes_exactly_its_features_or_is_refused_with_a_reason(features, names, position):
    try:
        heard = heard_from("rl_0", features, names, position, NAMES)
    except BadObservation as e:
        # refused for what is really wrong with it
        well_named = names == NAMES and len(features) == len(NAMES)
        assert e.reason == ("nonfinite" if well_named else "wrong_features")
        if well_named:
            assert not (all(math.isfinite(f) for f in features) and math.isfinite(position))
        return
    assert isinstance(heard, Heard) and names == NAMES
    assert heard.features.dtype == np.float32 and heard.features.tolist() == [np.float32(f) for f in features]
    assert np.isfinite(heard.features).all() and math.isfinite(heard.position)


BOUNDS = (-1.5, 1.5)
command = st.fixed_dictionaries({
    "slot": st.integers(0, 3), "episode": st.integers(0, 2), "step": st.integers(0, 4),
    "vehicle_id": st.sampled_from(["av.0", "av.1", "av.2", "ghost"]),
    "accel": st.one_of(st.floats(-3, 3), st.sampled_from([math.nan, math.inf, -math.inf])),
})


@settings(max_examples=300, deadline=None)
@given(st.lists(command, max_size=30))
def test_the_inbox_applies_only_valid_commands_first_come_and_counts_every_other(commands):
    bindings = {0: "av.0", 1: "av.1", 2: "av.2"}
    box = CommandInbox(BOUNDS)
    box.open(episode=1, step=2, bindings=bindings, now=0.0)
    first_valid: dict[int, float] = {}
    for c in commands:
        valid = ((c["episode"], c["step"]) == (1, 2) and bindings.get(c["slot"]) == c["vehicle_id"]
                 and math.isfinite(c["accel"]) and BOUNDS[0] <= c["accel"] <= BOUNDS[1])
        reason = box.offer(c["slot"], c["episode"], c["step"], c["vehicle_id"], c["accel"], "h", 0, now=0.001)
        if valid and c["slot"] not in first_valid:
            assert reason is None
            first_valid[c["slot"]] = c["accel"]
        else:
            assert reason is not None
    assert box.accepted == first_valid
    assert box.actions() == {bindings[s]: a for s, a in first_valid.items()}
    assert sum(box.rejected.values()) == len(commands) - len(first_valid)
    assert box.missing == 3 - len(first_valid)


FIELDS = {f.name: f for f in dataclasses.fields(ScenarioConfig)}
value = st.one_of(st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=5),
                  st.booleans(), st.none())


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(sorted(FIELDS) + ["no_such_field"]), value, max_size=3))
def test_scenario_settings_are_valid_or_refused_with_the_field_named(overrides):
    overrides.pop("name", None)  # renaming a variant is allowed with any text
    try:
        cfg = get_scenario("merge2", **overrides)
    except ScenarioError as e:
        assert e.field in overrides or e.field == "scenario" or e.field in FIELDS
        return
    for k, v in overrides.items():
        assert getattr(cfg, k) == v or (isinstance(v, int) and getattr(cfg, k) == float(v))
    assert cfg.horizon >= 1 and cfg.sim_step > 0 and 0 <= cfg.av_share <= 1


@pytest.mark.parametrize("overrides, field", [({"horizon": 0}, "horizon"), ({"av_share": 1.5}, "av_share"),
                                              ({"sim_step": -0.5}, "sim_step"), ({"horizon": True}, "horizon"),
                                              ({"reward": "speed"}, "reward")])
def test_known_bad_scenario_settings_name_their_field(overrides, field):
    with pytest.raises(ScenarioError) as e:
        get_scenario("merge2", **overrides)
    assert e.value.field == field


# Through the command line: one line naming the option and its limit, exit 2, before anything starts.
TOO_LONG = "--horizon: must be in [1, 100000], got 10000000"


@pytest.mark.parametrize("argv, says", [
    (["run", "--horizon", "10000000"], TOO_LONG),
    (["bridge", "--horizon", "10000000"], TOO_LONG),
    (["eval", "--horizon", "10000000"], TOO_LONG),
    (["train", "--horizon", "10000000"], TOO_LONG),
    (["compare", "--horizon", "10000000"], TOO_LONG),
    (["tune", "--horizon", "10000000"], TOO_LONG),
    (["eval", "--policy", "checkpoints/merge2_attention", "--set", "horizon=10000000"],
     "horizon: must be in [1, 100000] control steps, got 10000000"),
    (["run", "--out", "/proc/x"], "--out /proc/x: cannot create the folder /proc/x (No such file or directory)"),
])
def test_a_bad_horizon_or_output_folder_is_refused_with_its_limit(ros_env, argv, says):
    from fleet_util import avfleet

    r = avfleet(ros_env, *argv)
    assert r.returncode == 2 and says in r.stderr, r.stderr
    errors = [line for line in r.stderr.splitlines() if "error" in line]
    assert len(errors) == 1 and "Traceback" not in r.stderr
    assert "fleet namespace" not in r.stderr  # refused before the fleet started


def test_run_help_names_the_namespace_a_run_gets():
    from fleet_util import avfleet

    text = " ".join(avfleet(dict(os.environ), "run", "--help").stdout.split())
    assert "(default a new /fleet_<8 hex digits> for each run)" in text and "root namespace" not in text
