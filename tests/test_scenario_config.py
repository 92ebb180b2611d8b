"""Scenario parameters: Flow's merge0/1/2 as data, and every bad field named in its error."""

from __future__ import annotations

import dataclasses
import math

import pytest

from merge_scenario import ACCEL_BOUNDS, FEATURE_NAMES, SCENARIOS, ScenarioConfig, ScenarioError, get_scenario


def test_flow_benchmarks_as_data():
    # flow/benchmarks/merge{0,1,2}.py: FLOW_RATE 2000, RL_PENETRATION 0.1/0.25/0.333, NUM_RL 5/13/17.
    expected = {"merge0": (5, 1800, 200), "merge1": (13, 1500, 500), "merge2": (17, 1334, 666)}
    assert set(SCENARIOS) == set(expected)
    for name, (num_rl, humans, avs) in expected.items():
        cfg = SCENARIOS[name]
        assert cfg.name == name
        assert cfg.num_rl == num_rl
        assert cfg.human_highway_inflow == pytest.approx(humans)
        assert cfg.av_inflow == pytest.approx(avs)
        assert cfg.ramp_inflow == 100
        assert (cfg.horizon, cfg.sim_step, cfg.sims_per_step) == (750, 0.5, 2)
        assert cfg.control_dt == 1.0 and cfg.episode_seconds == 750.0
        assert (cfg.pre_merge_length, cfg.post_merge_length, cfg.merge_length) == (500, 100, 100)
        assert cfg.speed_mode == 9
    assert ACCEL_BOUNDS == (-1.5, 1.5)
    assert FEATURE_NAMES == ("speed", "lead_speed_diff", "lead_gap", "follow_speed_diff", "follow_gap")


def test_get_scenario_overrides_and_is_frozen():
    cfg = get_scenario("merge2", horizon=100, seed=3)
    assert (cfg.name, cfg.horizon, cfg.seed, cfg.num_rl) == ("merge2", 100, 3, 17)
    assert SCENARIOS["merge2"].horizon == 750  # the definition itself is untouched
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.horizon = 5  # type: ignore[misc]
    # Whole-number floats become ints (so a JSON round trip hashes the same), ints become floats.
    c2 = get_scenario("merge0", horizon=100.0, pre_merge_length=300)
    assert isinstance(c2.horizon, int) and c2.horizon == 100
    assert isinstance(c2.pre_merge_length, float)
    assert ScenarioConfig.from_dict(cfg.to_dict()) == cfg
    assert hash(ScenarioConfig.from_dict(cfg.to_dict())) == hash(cfg)
    assert get_scenario(cfg, seed=4).seed == 4


@pytest.mark.parametrize("field,value", [
    ("horizon", 0), ("horizon", 1.5), ("horizon", True), ("horizon", "100"),
    ("av_share", 1.5), ("av_share", -0.1), ("highway_inflow", -1), ("highway_inflow", math.nan),
    ("ramp_inflow", math.inf), ("num_rl", -1), ("sim_step", 0), ("sim_step", 0.0005),
    ("sim_step", 0.1234), ("sims_per_step", 0), ("pre_merge_length", 5), ("merge_length", 0),
    ("post_merge_length", -100), ("speed_limit", 0), ("depart_speed_highway", 31),
    ("depart_speed_ramp", -1), ("seed", -1), ("seed", 2**31), ("speed_mode", 500),
    ("target_velocity", 0), ("initial_vehicles", 10_000), ("name", "has space"), ("name", ""),
    ("inflow_process", "uniform"), ("inflow_process", 1),
])
def test_invalid_parameter_names_the_field(field, value):
    with pytest.raises(ScenarioError) as err:
        get_scenario("merge0", **{field: value})
    assert err.value.field == field
    assert str(err.value).startswith(f"{field}:")
    assert isinstance(err.value, ValueError)


def test_unknown_field_and_scenario():
    with pytest.raises(ScenarioError) as err:
        get_scenario("merge1", horizn=10)
    assert err.value.field == "horizn" and "horizon" in str(err.value)  # lists the known fields
    with pytest.raises(ScenarioError) as err:
        get_scenario("merge9")
    assert err.value.field == "scenario" and "merge9" in str(err.value)
    with pytest.raises(ScenarioError):
        ScenarioConfig.from_dict({"name": "x", "bogus": 1})


def test_cache_keys_follow_the_parameters():
    from merge_scenario import network

    a = get_scenario("merge0")
    # Seed and horizon are passed per run; they must not fork the file cache.
    assert network.files_key(a) == network.files_key(a.replace(seed=7, horizon=10))
    assert network.network_key(a) == network.network_key(get_scenario("merge2"))
    assert network.files_key(a) != network.files_key(get_scenario("merge2"))
    assert network.network_key(a) != network.network_key(a.replace(pre_merge_length=300))
    # Flow's periodic inflows keep their keys (the field is absent); Poisson inflows are other files
    assert "inflow_process" not in a.traffic_params()
    assert network.files_key(a) != network.files_key(a.replace(inflow_process="poisson"))


def test_variant_can_be_renamed():
    cfg = get_scenario("merge1", name="merge1_short", pre_merge_length=300)
    assert cfg.name == "merge1_short" and cfg.num_rl == 13


def test_scenario_core_imports_no_ros():
    """The trainer imports the scenario without ROS: nothing here may pull rclpy in."""
    import subprocess
    import sys

    code = ("import sys, sumo_bridge_node, merge_scenario, avfleet.scenario_cmds;"
            "import merge_scenario.pettingzoo_env, merge_scenario.export,"
            " merge_scenario.plot, merge_scenario.outputs;"
            "bad = [m for m in sys.modules if m.startswith(('rclpy', 'rosidl', 'av_msgs'))];"
            "print(bad); sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
