"""A policy that hears the roadside unit in the ROS fleet: `avfleet run` refuses it without --roadside,
and with --roadside a short lockstep episode of a policy trained with `--hears avs+roadside` equals the
in-process decentralised evaluation of the same episode (the controllers wait for each step's view
and read its ramp vehicles, as the in-process fleet reads them), every measure to the last bit; the
fleet's unit gets the range the policy trained with, and another range is refused."""

from __future__ import annotations

import json

import pytest
from fleet_util import avfleet, run_fleet

from fleet_control.roadside_view import NOT_HEARD
from merge_scenario.metrics import METRIC_KEYS

pytestmark = pytest.mark.ros

# A busy ramp (three times Flow's inflow), so that the views hold ramp vehicles.
SCENARIO = ("--scenario", "merge2", "--set", "ramp_inflow=600")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("roadside") / "run"
    r = avfleet({}, "train", *SCENARIO, "--hears", "avs+roadside", "--timesteps", "3000", "--episodes-per-iter", "2",
                "--workers", "1", "--horizon", "300", "--no-compile", "--no-progress", "--out", str(out), timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return out / "policy"


def test_a_policy_that_hears_the_roadside_is_refused_without_it(ros_env, tmp_path, trained):
    r = avfleet(ros_env, "run", *SCENARIO, "--horizon", "20", "--pool", "2", "--policy", str(trained),
                "--out", str(tmp_path / "run"))
    assert r.returncode == 2 and NOT_HEARD in r.stderr
    assert not (tmp_path / "run" / "bridge.log").exists()  # refused before anything started


def test_a_fleet_episode_with_the_roadside_equals_the_inprocess_one(ros_env, tmp_path, trained):
    horizon, seed, pool = 60, 5, 10
    res = run_fleet(ros_env, tmp_path / "run", *SCENARIO, "--horizon", str(horizon), "--pool", str(pool),
                    "--mode", "threads", "--seed", str(seed), "--policy", str(trained), "--roadside",
                    "--deadline", "30", "--gather-timeout", "10", timeout=300)
    side = res["roadside"]
    assert side["views_accepted"] > 0 and side["vehicles_accepted"] > 0
    assert side["steps_without_view"] == 0  # every decision read its own step's view
    out = tmp_path / "eval.json"
    r = avfleet(ros_env, "eval", *SCENARIO, "--policy", str(trained), "--horizon", str(horizon), "--seed", str(seed),
                "--pool", str(pool), "--episodes", "1", "--no-progress", "--json", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    ref = json.loads(out.read_text())
    assert ref["evaluation"] == "decentralised" and ref["roadside_range"] == 200.0
    (ep,) = res["episodes"]
    (ref_ep,) = ref["episodes"]
    assert {k: ep[k] for k in METRIC_KEYS} == {k: ref_ep[k] for k in METRIC_KEYS}
    assert ep["commands_applied"] == ref_ep["commands_applied"] > 0 and res["commands_missing"] == 0


def test_the_fleet_gives_its_unit_the_range_the_policy_trained_with_and_refuses_another(ros_env, tmp_path_factory):
    out = tmp_path_factory.mktemp("roadside150") / "run"
    r = avfleet({}, "train", *SCENARIO, "--hears", "avs+roadside", "--roadside-range", "150", "--timesteps", "600",
                "--episodes-per-iter", "2", "--workers", "0", "--horizon", "300", "--no-compile", "--no-progress",
                "--out", str(out), timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    tmp = tmp_path_factory.mktemp("fleet150")
    refused = avfleet(ros_env, "run", *SCENARIO, "--horizon", "20", "--pool", "2", "--policy", str(out / "policy"),
                      "--roadside", "--roadside-range", "200", "--out", str(tmp / "refused"))
    assert refused.returncode == 2 and "--roadside-range 200: " in refused.stderr and "150 m" in refused.stderr
    assert not (tmp / "refused" / "bridge.log").exists()  # refused before anything started
    res = run_fleet(ros_env, tmp / "run", *SCENARIO, "--horizon", "20", "--pool", "4", "--mode", "threads",
                    "--policy", str(out / "policy"), "--roadside", "--deadline", "30", "--gather-timeout", "10",
                    timeout=300)
    assert res["roadside"]["range_m"] == 150.0 and res["roadside"]["steps_without_view"] == 0
