"""The rule-based controllers (fleet_control.classical) against hand computations of Stern et al.
2018's equations, their specs and refusals, and their runs: in-process, and through the ROS fleet
(exactly the in-process episode in lockstep without loss; a live swap from a policy to one).

Every expected value below is worked out by hand in its comment from the defaults
(FollowerStopper: dx_k^0 = 4.5, 5.25, 6.0 m, d_k = 1.5, 1.0, 0.5 m/s^2; PI with saturation:
g_l = 7 m, g_u = 30 m, gamma = 2 m, v_catch = 1 m/s, a 38 s window).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from fleet_util import avfleet, make_policy, run_fleet

from fleet_control.classical import (
    ControllerSpec,
    ControllerSpecError,
    PIState,
    Road,
    RuleController,
    follower_stopper_speed,
    idm_acceleration,
    is_spec,
    parse_spec,
    road_for,
    road_of,
    sensed,
)
from fleet_control.comms import CommConfig
from fleet_control.controller import Heard, VehicleController
from merge_scenario.observation import feature_row

L = 947.68  # merge0-2's network length, as SUMO builds it
ROAD = Road(L, 1.0, (-1.5, 1.5))
FS = parse_spec("follower-stopper").params


def features(v, v_lead, gap):
    """An AV's float32 features with a leader (follower: none)."""
    return np.asarray(feature_row(v, v_lead, gap, None, None, L), np.float32)


# -- FollowerStopper ----------------------------------------------------------------------------

@pytest.mark.parametrize("gap, expected", [
    # v = 10, v_lead = 6: dv- = -4, dv-^2 = 16, so dx1 = 4.5 + 16/3 = 9.8333, dx2 = 5.25 + 16/2 = 13.25,
    # dx3 = 6 + 16/1 = 22; the speed followed is min(max(6, 0), 15) = 6.
    (8.0, 0.0),                                   # band 1: gap <= dx1, stop
    (9.8333, 0.0),                                # just inside band 1
    (12.0, 156 / 41),                             # band 2: 6 (12 - 59/6) / (53/4 - 59/6) = 156/41 = 3.8049
    (20.0, 6 + 9 * 6.75 / 8.75),                 # band 3: 6 + (15 - 6) (20 - 13.25) / (22 - 13.25) = 12.9429
    (22.0, 15.0),                                 # the top of band 3 is r
    (30.0, 15.0),                                 # above dx3: r
])
def test_follower_stopper_bands_when_closing_in(gap, expected):
    assert follower_stopper_speed(FS, 10.0, 6.0, gap) == pytest.approx(expected, abs=1e-9)
    assert expected in (0.0, 15.0) or 0 < expected < 15  # the hand values are the bands' own


def test_follower_stopper_bands_behind_a_faster_leader():
    # v_lead = 12 > v = 10: dv- = 0, the bands are dx_k^0; the speed followed is 12.
    assert follower_stopper_speed(FS, 10.0, 12.0, 4.5) == 0.0
    assert follower_stopper_speed(FS, 10.0, 12.0, 5.0) == pytest.approx(12 * 0.5 / 0.75)   # 8
    assert follower_stopper_speed(FS, 10.0, 12.0, 5.5) == pytest.approx(12 + 3 * 0.25 / 0.75)  # 13
    # a leader faster than r is followed at r only: min(max(20, 0), 15) = 15 in bands 2 and 3
    assert follower_stopper_speed(FS, 10.0, 20.0, 5.0) == pytest.approx(15 * 0.5 / 0.75)   # 10
    assert follower_stopper_speed(FS, 10.0, 20.0, 5.9) == pytest.approx(15.0)


def test_follower_stopper_acceleration_reaches_the_command_in_one_step_within_the_bounds():
    spec = parse_spec("follower-stopper:v_des=12.5")
    # v = 12, v_lead = 11: dv-^2 = 1, dx2 = 5.75, dx3 = 7; gap 6.5 is in band 3:
    # 11 + (12.5 - 11) (6.5 - 5.75) / 1.25 = 11.9, so a = (11.9 - 12) / dt
    for dt, accel in ((1.0, -0.1), (0.5, -0.2)):
        rule = RuleController(spec, Road(L, dt, (-1.5, 1.5))).vehicle()
        assert rule.act(features(12.0, 11.0, 6.5)) == pytest.approx(accel, abs=1e-5)  # float32 features
    rule = RuleController(spec, ROAD).vehicle()
    assert rule.act(features(12.0, 11.0, 3.0)) == -1.5      # band 1 commands 0: -12 m/s^2, clipped
    assert rule.act(features(5.0, 11.0, 400.0)) == 1.5      # free road, 7.5 m/s short of r: clipped
    assert rule.act(features(12.0, 11.0, 400.0)) == pytest.approx(0.5, abs=1e-5)
    # no leader: the observation says one at 30 m/s, L metres ahead, which reads as a free road
    no_leader = np.asarray(feature_row(12.0, None, None, None, None, L), np.float32)
    assert sensed(no_leader, L) == pytest.approx((12.0, 30.0, L))
    assert rule.act(no_leader) == pytest.approx(0.5, abs=1e-5)


def test_observations_are_read_back_in_metres_and_metres_per_second():
    s = sensed(features(13.7, 9.2, 41.3), L)
    assert s.v == pytest.approx(13.7, abs=1e-5) and s.v_lead == pytest.approx(9.2, abs=1e-5)
    assert s.gap == pytest.approx(41.3, abs=1e-3)


# -- the bounded IDM ----------------------------------------------------------------------------

IDM = parse_spec("bounded-idm").params


def test_the_bounded_idm_by_hand():
    # v = 20 behind a leader at 15, 30 m ahead: s* = 2.5 + 20 * 1 + 20 * 5 / (2 sqrt(2.6 * 4.5)) = 37.1176,
    # a = 2.6 (1 - (20/30)^4 - (37.1176/30)^2) = -1.8937
    assert idm_acceleration(IDM, 20.0, 15.0, 30.0) == pytest.approx(-1.8937, abs=1e-4)
    # at v0 on a free road the drive and the wish cancel: a = -2.6 (s0 + v0 T)^2 / L^2, almost 0
    assert idm_acceleration(IDM, 30.0, 30.0, L) == pytest.approx(-2.6 * (32.5 / L) ** 2)
    # standing far behind a standing leader: a = 2.6 (1 - (2.5 / 500)^2)
    assert idm_acceleration(IDM, 0.0, 0.0, 500.0) == pytest.approx(2.6 * (1 - (2.5 / 500) ** 2))
    # a leader pulling away 15 m/s faster: v T + v dv / (2 sqrt(a b)) = 10 - 21.9 < 0, so s* is s0 alone
    assert idm_acceleration(IDM, 10.0, 25.0, 40.0) == pytest.approx(2.6 * (1 - (1 / 3) ** 4 - (2.5 / 40) ** 2))
    # the AV acts it within its bounds: -1.8937 clipped to -1.5, 2.6 to 1.5; within them as it is
    rule = RuleController(parse_spec("bounded-idm"), ROAD).vehicle()
    assert rule.act(features(20.0, 15.0, 30.0)) == -1.5
    assert rule.act(features(0.0, 0.0, 500.0)) == 1.5
    assert rule.act(features(25.0, 25.0, 60.0)) == pytest.approx(
        idm_acceleration(IDM, 25.0, 25.0, 60.0), abs=1e-3)  # float32 features
    # 2.6 (1 - (25/30)^4 - (27.5/60)^2) = 0.80 m/s^2: inside the bounds
    assert idm_acceleration(IDM, 25.0, 25.0, 60.0) == pytest.approx(2.6 * (1 - (5 / 6) ** 4 - (27.5 / 60) ** 2))
    assert 0.79 < idm_acceleration(IDM, 25.0, 25.0, 60.0) < 0.81


def test_the_bounded_idm_is_the_vehicle_type_of_the_scenario():
    import xml.etree.ElementTree as ET

    from merge_scenario import get_scenario, network

    vtype = ET.fromstring(network.vtypes_xml(get_scenario("merge2"))).find("vType").attrib
    assert vtype["carFollowModel"] == "IDM" and "delta" not in vtype  # SUMO's default exponent: 4
    assert {k: float(vtype[k]) for k in ("accel", "decel", "tau", "minGap", "maxSpeed")} == {
        "accel": IDM["a"], "decel": IDM["b"], "tau": IDM["T"], "minGap": IDM["s0"], "maxSpeed": IDM["v0"]}
    assert IDM["delta"] == 4.0


# -- PI with saturation -------------------------------------------------------------------------

def test_pi_saturation_steps_by_hand():
    pi = PIState(parse_spec("pi-saturation").params, 1.0)
    # Step 1: v = v_lead = 10, gap 20. U = 10; v_target = 10 + 1 * (20 - 7) / 23 = 10.565217;
    # safe gap max(2 * 0, 4) = 4, alpha = min((20 - 4) / 2, 1) = 1, beta = 0.5; the previous command is
    # the own speed 10: v_cmd = 0.5 * 10.565217 + 0.5 * 10 = 10.282609.
    assert pi.speed(10.0, 10.0, 20.0) == pytest.approx(10.2826087, abs=1e-7)
    # Step 2: v = 10.3, gap 19.7: U = 10.15, v_target = 10.15 + 12.7 / 23 = 10.702174, alpha 1:
    # v_cmd = 0.5 * 10.702174 + 0.5 * 10.282609 = 10.492391.
    assert pi.speed(10.3, 10.0, 19.7) == pytest.approx(10.4923913, abs=1e-7)


@pytest.mark.parametrize("v, v_lead, gap, expected", [
    # gap 5, closing (v_lead 8 < v 10): safe gap max(-4, 4) = 4, alpha = (5 - 4) / 2 = 0.5, beta = 0.75;
    # v_target = U = 10 (gap below g_l adds nothing): 0.75 (0.5 * 10 + 0.5 * 8) + 0.25 * 10 = 9.25
    (10.0, 8.0, 5.0, 9.25),
    # gap 3 under the safe gap: alpha 0, beta 1, the leader's speed is commanded
    (10.0, 8.0, 3.0, 8.0),
    # a faster leader widens the safe gap: max(2 * 4, 4) = 8; gap 9: alpha 0.5, beta 0.75;
    # v_target = 10 + 2 / 23 = 10.086957: 0.75 (0.5 * 10.086957 + 0.5 * 14) + 2.5 = 11.532609
    (10.0, 14.0, 9.0, 11.5326087),
    # gap 40 above g_u: all of v_catch, alpha 1: 0.5 * 11 + 0.5 * 10 = 10.5
    (10.0, 10.0, 40.0, 10.5),
])
def test_pi_saturation_limits(v, v_lead, gap, expected):
    assert PIState(parse_spec("pi-saturation").params, 1.0).speed(v, v_lead, gap) == pytest.approx(expected, abs=1e-7)


def test_pi_saturation_averages_the_last_window_of_speeds():
    # v_catch 0 and a free road (alpha 1, beta 0.5): v_cmd = 0.5 U + 0.5 v_cmd_prev, U over 3 samples.
    pi = PIState(parse_spec("pi-saturation:v_catch=0,window_s=3").params, 1.0)
    got = [pi.speed(v, 30.0, 500.0) for v in (10.0, 11.0, 12.0, 13.0)]
    # U: 10, 10.5, 11, (11 + 12 + 13) / 3 = 12 (the 10 left the window)
    assert got == pytest.approx([10.0, 10.25, 10.625, 11.3125])
    assert list(pi.history) == [11.0, 12.0, 13.0]
    # the window is in seconds: 3 s at 0.5 s per control step is 6 samples
    assert PIState(parse_spec("pi-saturation:window_s=3").params, 0.5).history.maxlen == 6


def test_each_vehicle_and_each_swap_start_a_fresh_pi_state():
    driver = RuleController(parse_spec("pi-saturation:v_catch=0"), ROAD)
    own = Heard("av_0", features(10.0, 30.0, 500.0), 300.0)
    ctrl = VehicleController(driver, CommConfig(), "av_0", 0)
    fresh = VehicleController(driver, CommConfig(), "av_0", 0)
    first = ctrl.decide(0, own, []).accel
    assert first == 0.0  # U = v, command = v
    faster = Heard("av_0", features(12.0, 30.0, 500.0), 290.0)
    # history (10, 12): U = 11, v_cmd = 0.5 * 11 + 0.5 * 10 = 10.5: a = 10.5 - 12 = -1.5
    assert ctrl.decide(1, faster, []).accel == pytest.approx(-1.5, abs=1e-5)
    # a new vehicle's controller (what a slot makes when it is rebound) starts from its own speed
    assert fresh.decide(1, faster, []).accel == pytest.approx(0.0, abs=1e-6)
    ctrl.policy = driver  # a swap
    assert ctrl.decide(2, faster, []).accel == pytest.approx(0.0, abs=1e-6)


def test_a_rule_controller_uses_no_neighbour_and_its_receiver_still_counts_them():
    driver = RuleController(parse_spec("follower-stopper"), ROAD)
    ctrl = VehicleController(driver, CommConfig(), "av_0", 0)
    own = Heard("av_0", features(10.0, 12.0, 5.0), 300.0)
    other = Heard("av_1", features(3.0, 0.0, 1.0), 250.0)
    decision = ctrl.decide(0, own, [own, other])
    assert decision.neighbours_used == 0 and decision.accel == -1.5  # 8 m/s commanded from 10
    assert ctrl.receiver.totals().offered == 1


# -- specs --------------------------------------------------------------------------------------

def test_the_same_controller_has_the_same_hash_however_it_is_written(tmp_path):
    toml = tmp_path / "fs.toml"
    toml.write_text('# hand-written\ncontroller = "follower-stopper"\n\n[params]\nv_des = 15\n\n'
                    '[tuned]\nscenario = "merge2"\n')
    js = tmp_path / "fs.json"
    js.write_text(json.dumps({"controller": "follower-stopper", "params": {"d1": 1.5}}))
    specs = [parse_spec(t) for t in ("follower-stopper", "follower-stopper:v_des=15", " follower-stopper:v_des=15.0 ",
                                     str(toml), str(js))]
    assert {s.policy_hash for s in specs} == {"ba9b60d80fadd917"}  # pinned: results and bags name it
    assert specs[3].tuned == {"scenario": "merge2"} and specs[0].tuned == {}
    assert parse_spec("follower-stopper:v_des=12").policy_hash != specs[0].policy_hash
    assert parse_spec("pi-saturation").policy_hash not in {specs[0].policy_hash}
    # a spec's full form and its file both read back as the same controller
    again = parse_spec(specs[3].describe())
    assert again.params == specs[3].params and again.policy_hash == specs[3].policy_hash
    out = tmp_path / "round.toml"
    out.write_text(ControllerSpec.build("pi-saturation", {"v_catch": 2.5}, {"seeds": [1, 2], "note": "a \"b\""})
                   .to_toml("tuned\nby hand"))
    back = parse_spec(str(out))
    assert back.params["v_catch"] == 2.5 and back.tuned == {"seeds": [1, 2], "note": 'a "b"'}
    assert back.changed() == {"v_catch": 2.5}


def test_what_names_a_controller_and_what_names_a_checkpoint():
    assert is_spec("follower-stopper") and is_spec("pi-saturation:v_catch=2") and is_spec("/x/merge2_fs.toml")
    assert not is_spec("/work/checkpoints/merge2_attention") and not is_spec("follower_stopper")


@pytest.mark.parametrize("text, says", [
    ("", "empty controller spec"),
    ("bang-bang", "unknown controller 'bang-bang'; known: follower-stopper, pi-saturation, bounded-idm"),
    ("follower-stopper:", "no parameters after ':'"),
    ("follower-stopper:v_des", "'v_des' is not NAME=VALUE"),
    ("follower-stopper:v_des=fast", "v_des='fast' is not a number"),
    ("follower-stopper:v_des=nan", "v_des must be a finite number"),
    ("follower-stopper:v_des=-1", "v_des must be in [0, 40] m/s, got -1"),
    ("follower-stopper:speed=3", "unknown parameter 'speed'; it has v_des, dx1_0"),
    ("follower-stopper:v_des=1,v_des=2", "v_des is given twice"),
    ("follower-stopper:dx1_0=7", "needs dx1_0 < dx2_0 < dx3_0, got 7, 5.25, 6"),
    ("follower-stopper:d3=2", "needs d1 >= d2 >= d3, got 1.5, 1, 2"),
    ("pi-saturation:g_l=40", "needs g_l < g_u, got 40 and 30"),
    ("pi-saturation:gamma=0", "gamma must be in [0.01, 100] m, got 0"),
])
def test_bad_specs_are_refused_in_one_line(text, says):
    with pytest.raises(ControllerSpecError) as e:
        parse_spec(text)
    assert says in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("content, says", [
    (None, "No such file or directory"),
    ("controller = ", "not valid TOML"),
    ('controller = "follower-stopper"\nv_des = 3\n', "unknown key 'v_des'; a spec file has controller, params, tuned"),
    ("[params]\nv_des = 3\n", "needs controller = one of follower-stopper, pi-saturation, bounded-idm"),
    ('controller = "follower-stopper"\nparams = 3\n', "params must be a table"),
    ('controller = "follower-stopper"\n[params]\nv_des = "x"\n', "v_des='x' is not a number"),
    ('controller = "follower-stopper"\n[params]\nv_des = true\n', "v_des must be a finite number, got True"),
])
def test_bad_spec_files_are_refused_in_one_line(tmp_path, content, says):
    path = tmp_path / "c.toml"
    if content is not None:
        path.write_text(content)
    with pytest.raises(ControllerSpecError) as e:
        parse_spec(str(path))
    assert says in str(e.value) and str(path) in str(e.value) and "\n" not in str(e.value)


def test_the_cli_refuses_bad_controllers_in_one_line(tmp_path):
    import os

    env = dict(os.environ)
    r = avfleet(env, "eval", "--scenario", "merge2", "--controller", "follower-stopper:v_des=99", "--no-progress")
    assert r.returncode == 2
    assert r.stderr.strip() == ("avfleet eval: error: cannot use controller follower-stopper:v_des=99: "
                                "follower-stopper: v_des must be in [0, 40] m/s, got 99")
    r = avfleet(env, "run", "--controller", "follower-stopper", "--policy", str(tmp_path), "--out", str(tmp_path))
    assert r.returncode == 2 and r.stderr.strip() == "avfleet run: error: give --policy or --controller, not both"
    r = avfleet(env, "swap", "--controller", "pi-saturation:g_u=1", "--key-file", str(tmp_path / "k"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "needs g_l < g_u, got 7 and 1" in r.stderr


# -- roads and runs -----------------------------------------------------------------------------

@pytest.mark.parametrize("overrides", [{}, {"pre_merge_length": 300.0, "sim_step": 0.25}])
def test_a_node_reads_the_road_the_simulation_builds(overrides):
    from merge_scenario import MergeSimulation, get_scenario

    cfg = get_scenario("merge2", **overrides)
    sim = MergeSimulation(cfg)  # builds the files and reads the network; SUMO starts at reset()
    try:
        assert road_for(cfg) == road_of(sim)
    finally:
        sim.close()
    assert road_for(cfg).control_dt == cfg.sim_step * cfg.sims_per_step


def test_an_inprocess_evaluation_records_the_controller():
    from training.envs import EnvSpec
    from training.evaluate import evaluate

    spec = parse_spec("follower-stopper:v_des=20")
    res = evaluate(spec, EnvSpec("merge2", {"horizon": 60}), 1, 7, fleet=(20, CommConfig()))
    assert res["controller"] == "follower-stopper" and res["policy_hash"] == spec.policy_hash
    assert res["policy_training"] == {"controller": spec.describe()}
    assert res["evaluation"] == "decentralised" and res["episodes"][0]["commands_applied"] > 0
    with pytest.raises(ValueError, match="decides per vehicle"):
        evaluate(spec, EnvSpec("merge2", {"horizon": 60}), 1, 7)



def _eval(*args):
    import os
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        r = avfleet(dict(os.environ), "eval", *args, "--no-progress", "--json", f"{d}/eval.json")
        assert r.returncode == 0, r.stderr
        return json.loads(open(f"{d}/eval.json").read())


@pytest.mark.ros
def test_a_lockstep_controller_fleet_reproduces_its_inprocess_evaluation(ros_env, tmp_path):
    # The PI controller keeps a state per vehicle: the fleet must bind and reset it as eval does.
    spec = "pi-saturation:v_catch=3,window_s=20"
    common = ("--scenario", "merge2", "--horizon", "80", "--seed", "5", "--pool", "10", "--controller", spec)
    res = run_fleet(ros_env, tmp_path / "run", *common, "--mode", "threads", "--sync", "lockstep")
    ref = _eval(*common)
    (ep,), (want,) = res["episodes"], ref["episodes"]
    from merge_scenario.metrics import METRIC_KEYS

    for key in METRIC_KEYS:
        assert ep[key] == want[key], key
    assert ep["commands_applied"] == want["commands_applied"] > 0 and res["commands_missing"] == 0
    assert ep["avs_uncontrolled"] == want["avs_uncontrolled"] > 0  # the pool's fallback to IDM is compared too
    assert res["policy_hash"] == ref["policy_hash"] == parse_spec(spec).policy_hash
    assert [p["policy_hash"] for p in ep["policies"]] == [res["policy_hash"]]
    assert ep["neighbours_used_max"] == 0
    # not IDM: the controller moved the traffic
    assert want["mean_speed"] != _eval(*common[:-2], "--controller", "follower-stopper")["episodes"][0]["mean_speed"]


@pytest.mark.ros
def test_a_running_fleet_swaps_from_a_policy_to_a_controller(spawn, ros_env, tmp_path, fleet_key):
    from test_swap import _finish, _fleet

    old = make_policy(tmp_path / "old", seed=1)
    spec = tmp_path / "fs.toml"
    spec.write_text('controller = "follower-stopper"\n[params]\nv_des = 11\n')
    bridge = _fleet(spawn, tmp_path, old, fleet_key)
    r = avfleet(ros_env, "swap", "--controller", str(spec), "--at-step", "120", "--key-file", fleet_key.path)
    assert r.returncode == 0, r.stdout + r.stderr
    new_hash = parse_spec(str(spec)).policy_hash
    assert f"every controller swaps to {new_hash} at step 120" in r.stdout
    ep = _finish(bridge, tmp_path)
    spans = [(p["policy_hash"], p["first_step"]) for p in ep["policies"]]
    assert spans[-1] == (new_hash, 120) and spans[0][0] != new_hash


# -- avfleet tune and the comparison of single entries ---------------------------------------------

def test_refinement_goes_halfway_to_the_grid_neighbours_within_bounds():
    from avfleet.tune import Grid, refinements

    grid = Grid("v_des", (6.0, 10.0, 14.0), ({},))
    assert refinements(grid, 10.0, 0, 40) == [8.0, 12.0]
    assert refinements(grid, 14.0, 0, 40) == [12.0, 16.0]   # past the end by half the last spacing
    assert refinements(grid, 6.0, 0, 7) == [4.0]             # 8 is out of bounds
    assert refinements(grid, 6.0, 5, 7) == []                # and 4 too
    assert refinements(Grid("v_des", (6.0,), ({},)), 6.0, 0, 40) == []


def test_of_equal_scores_the_first_point_evaluated_is_the_best():
    from avfleet.tune import best_point

    points = [{"score": 0.9, "v": 6}, {"score": 0.97, "v": 30}, {"score": 0.95, "v": 28}, {"score": 0.97, "v": 32}]
    assert best_point(points)["v"] == 30  # 32 m/s drives as 30 where the AVs cannot go faster


def test_tune_writes_the_best_point_as_a_spec_file_that_drives(tmp_path):
    import os

    out = tmp_path / "tuned"
    r = avfleet(dict(os.environ), "tune", "--scenarios", "merge0", "--controllers", "follower-stopper",
                "--values", "8,20", "--episodes", "1", "--horizon", "40", "--seed", "3", "--out", str(out),
                "--no-progress", "--json", str(tmp_path / "t.json"))
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "t.json").read_text())
    c = res["scenarios"]["merge0"]["controllers"]["follower-stopper"]
    points = c["points"]
    assert len(points) == 2 * 3 + 2  # two values x three band settings, then two refinements
    assert c["best"]["score"] == max(p["score"] for p in points)
    idm = res["scenarios"]["merge0"]["idm"]
    best = c["best"]
    assert best["score"] == pytest.approx((best["outflow_veh_per_hour"] / idm["outflow_veh_per_hour"]
                                           + best["system_mean_speed"] / idm["system_mean_speed"]) / 2)
    spec = parse_spec(str(out / "merge0_follower_stopper.toml"))
    assert spec.policy_hash == best["policy_hash"] and spec.tuned["scenario"] == "merge0"
    assert spec.tuned["seeds"] == [3, 3] and spec.tuned["points"] == len(points)
    assert json.loads((out / "tune.json").read_text()) == res
    # the file drives: eval on the same seed reproduces the tuned figure
    again = _eval("--scenario", "merge0", "--horizon", "40", "--seed", "3", "--controller",
                  str(out / "merge0_follower_stopper.toml"))
    assert again["system_mean_speed"] == pytest.approx(best["system_mean_speed"])
    assert again["policy_training"]["tuned"]["scenario"] == "merge0"
    bad = avfleet(dict(os.environ), "tune", "--controllers", "follower-stopper", "--values", "8,50", "--out",
                  str(out))
    assert bad.returncode == 2 and "v_des must be in [0, 40] m/s, got 50" in bad.stderr


def test_entries_are_resolved_per_scenario():
    from avfleet.compare import parse_entries
    from fleet_launch.commandline import CommandError

    got = parse_entries(["FS=ckpt/{scenario}_fs.toml", "att@merge0=a0", "att=a2", "PI=pi-saturation:v_catch=2"],
                        ["merge0", "merge2"])
    assert got == {"FS": {"merge0": "ckpt/merge0_fs.toml", "merge2": "ckpt/merge2_fs.toml"},
                   "att": {"merge0": "a0", "merge2": "a2"},  # the scenario's own, whatever the order
                   "PI": {"merge0": "pi-saturation:v_catch=2", "merge2": "pi-saturation:v_catch=2"}}
    assert parse_entries(["only@merge0=a0"], ["merge0", "merge2"]) == {"only": {"merge0": "a0"}}
    for bad, says in (("noequals", "not LABEL=WHAT"), ("a@merge9=x", "'merge9' is not one of --scenarios"),
                      ("=x", "not LABEL=WHAT")):
        with pytest.raises(CommandError, match=says):
            parse_entries([bad], ["merge0", "merge2"])
    with pytest.raises(CommandError, match="given twice"):
        parse_entries(["a=x", "a=y"], ["merge0"])


def test_the_default_is_tested_against_the_best_controller_on_each_measure():
    from scipy import stats

    from experiments.comparison import default_tests

    def entry(label, kind, outflow, backlog):
        values = {"outflow_veh_per_hour": outflow, "system_mean_speed": [v / 300 for v in outflow],
                  "insertion_backlog": backlog, "mean_speed": [10.0, 11.0, 12.0]}
        return {"label": label, "scenario": "merge2", "kind": kind, "values": values,
                **{k: sum(v) / len(v) for k, v in values.items()}}

    results = {"entries": [entry("att", "policy", [1800.0, 1790.0, 1810.0], [50.0, 52.0, 48.0]),
                           entry("FS", "follower-stopper", [1500.0, 1520.0, 1490.0], [90.0, 80.0, 85.0]),
                           entry("PI", "pi-saturation", [1400.0, 1410.0, 1390.0], [70.0, 60.0, 65.0]),
                           entry("MLP", "policy", [1900.0, 1950.0, 1920.0], [10.0, 12.0, 11.0])]}
    lines = default_tests(results, "att", ["merge2"])
    tests = {t["measure"]: t for t in results["tests"]}
    # the best controller is per measure (the MLP is a policy, not a controller): FS on outflow, PI on backlog
    assert tests["outflow_veh_per_hour"]["classical"] == "FS" and tests["insertion_backlog"]["classical"] == "PI"
    t, p = stats.ttest_ind([1800.0, 1790.0, 1810.0], [1500.0, 1520.0, 1490.0], equal_var=False)
    assert tests["outflow_veh_per_hour"]["t"] == pytest.approx(t) and tests["outflow_veh_per_hour"]["welch_p"] == pytest.approx(p)
    assert tests["outflow_veh_per_hour"]["verdict"] == "att better (Welch p < 0.05)"
    assert tests["insertion_backlog"]["verdict"] == "att better (Welch p < 0.05)"  # lower is better
    # equal samples: no difference, not a NaN
    assert tests["mean_speed"]["t"] == 0.0 and tests["mean_speed"]["verdict"] == "no significant difference"
    assert tests["outflow_veh_per_hour"]["mann_whitney_p"] == pytest.approx(0.1)  # 3 vs 3, no overlap: 2 / C(6, 3)
    assert sum(line.startswith("| merge2 |") for line in lines) == 4


def test_compare_puts_controllers_and_policies_beside_idm_on_the_same_seeds(tmp_path):
    import os

    policy = make_policy(tmp_path / "att", seed=4)
    out = tmp_path / "table"
    r = avfleet(dict(os.environ), "compare", "--scenarios", "merge2", "--seed", "7", "--episodes", "2", "--horizon",
                "100", "--entry", "FS=follower-stopper:v_des=20", "--entry", f"att={policy}", "--default", "att",
                "--out", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr
    res = json.loads(out.with_suffix(".json").read_text())
    fs, att = res["entries"]
    assert (fs["kind"], fs["policy_hash"]) == ("follower-stopper", parse_spec("follower-stopper:v_des=20").policy_hash)
    assert att["kind"] == "policy" and att["evaluation"] == "decentralised"
    # the controller's row is its own `avfleet eval` on the same seeds
    alone = _eval("--scenario", "merge2", "--seed", "7", "--episodes", "2", "--horizon", "100", "--controller",
                  "follower-stopper:v_des=20")
    assert fs["values"]["system_mean_speed"] == [e["system_mean_speed"] for e in alone["episodes"]]
    assert [t["classical"] for t in res["tests"]] == ["FS"] * 4
    md = out.with_suffix(".md").read_text()
    assert "| IDM | merge2 | SUMO's IDM | - |" in md and "| FS | merge2 | `follower-stopper:v_des=20` |" in md
    r = avfleet(dict(os.environ), "compare", "--entry", "a=follower-stopper", "--default", "b", "--out", str(out))
    assert r.returncode == 2 and "--default 'b' is not an --entry label (a)" in r.stderr
