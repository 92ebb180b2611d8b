"""Highways with several merges (``ramps``) and the dense presets merge2-x2/x4/x8, on real SUMO.

By hand: the geometry of three merges, the routes, the validation of ``ramps``, the demand of every
entrance. Against SUMO: the insertion backlog when one ramp is blocked (SUMO's own count of the
vehicles waiting, per entrance), every ramp's vehicles at the exit, positions and gaps against
SUMO's distances along the route, and a dense preset's metrics against its summary and tripinfo
outputs through `avfleet baseline`. The bundled attention policy acts on merge2-x2 unchanged, and
``ramps=1`` is Flow's network, byte for byte.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from collections import Counter

import libsumo
import numpy as np
import pytest

from merge_scenario import MergeSimulation, ScenarioError, get_scenario, network, outputs
from merge_scenario.config import DENSE_SCENARIOS, MAX_RAMPS, SCENARIOS
from merge_scenario.simulation import active_simulation

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
POLICY = os.path.join(REPO, "checkpoints", "merge2_attention")
LENGTH = 5.0
# merge2 on three merges: Flow's lengths (inflow 100, pre 500, post 100, ramp 100 m).
THREE = get_scenario("merge2", ramps=3)


# Every test of this module builds into a cache of the session's own (conftest.py).
pytestmark = pytest.mark.usefixtures("cache_dir")


@pytest.fixture
def open_sim():
    """A MergeSimulation of the given config, closed after the test (libsumo holds one per process)."""
    made = []

    def make(cfg, **kw):
        stale = active_simulation()
        if stale is not None:
            stale.close()
        made.append(MergeSimulation(cfg, **kw))
        return made[-1]

    yield make
    for sim in made:
        sim.close()


def _info(cfg):
    return network.network_info(str(network.scenario_files(cfg).net))


def _emitted(rate, horizon_s):
    """Vehicles a flow of `rate` veh/h schedules in an episode: one every 3600/rate s from t = 1 s,
    up to the start of SUMO's last step (T - 0.5 s)."""
    return math.floor((horizon_s - 0.5 - 1) * rate / 3600) + 1


def _trips(path):
    return [t.attrib for t in ET.parse(path).getroot().iter("tripinfo")]


def _avfleet(env, *args, check=True):
    cmd = [sys.executable, "-c", "import sys; from avfleet.cli import main; sys.exit(main())", *args]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    if check and proc.returncode != 0:
        raise AssertionError(f"avfleet {' '.join(args)} -> {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


# ----------------------------------------------------------------------------- the network by hand
def test_three_merges_geometry_by_hand():
    info = _info(THREE)
    # Normal edges: the highway's entrance, then per merge pre + post + ramp + ramp entrance.
    assert THREE.total_edge_length == 100 + 3 * (500 + 100 + 100 + 100) == 2500
    normal = {lane: n for lane, n in info.lane_length.items() if not lane.startswith(":")}
    assert sum(normal.values()) == pytest.approx(2500)
    assert sorted(lane for lane in normal if lane.startswith("inflow_merge")) == \
        ["inflow_merge2_0", "inflow_merge3_0", "inflow_merge_0"]  # three ramp entrances
    assert info.ramps == 3 and [m.node for m in info.merges] == ["center", "center2", "center3"]
    # Every merge: exactly two links in (the ramp's the major one), and the highway runs on.
    root = ET.parse(network.scenario_files(THREE).net).getroot()
    conns = sorted((c.get("from"), c.get("to")) for c in root.iter("connection") if not c.get("from").startswith(":"))
    assert conns == sorted([("inflow_highway", "left"), ("center", "left2"), ("center2", "left3")]
                           + [(f"{e}{s}", f"center{s}") for s in ("", "2", "3") for e in ("left", "bottom")]
                           + [(f"inflow_merge{s}", f"bottom{s}") for s in ("", "2", "3")])
    assert info.link_state == {"left": "m", "bottom": "M", "left2": "m", "bottom2": "M", "left3": "m", "bottom3": "M"}
    assert info.merge_priority == "ramp"
    # Routes: the highway through every merge; ramp k onto the highway at merge k.
    assert network.highway_route(info.merges) == ("inflow_highway", "left", "center", "left2", "center2", "left3",
                                                  "center3")
    assert network.ramp_route(info.merges, 2) == ("inflow_merge2", "bottom2", "center2", "left3", "center3")
    assert network.ramp_route(info.merges, 3) == ("inflow_merge3", "bottom3", "center3")
    # Route lengths: the normal edges plus the internal lanes SUMO built on the way (0.1 m at each
    # plain node, 24.53 m through each merge for the highway, the ramp's curve for a ramp).
    hw_internal = info.lane_length[":center_1_0"]
    assert hw_internal == pytest.approx(24.53)
    assert info.highway_route_length == pytest.approx(100 + 3 * 600 + 3 * hw_internal + 3 * 0.1, abs=1e-6)
    for k in (1, 2, 3):
        ramp_curve = info.lane_length[info.internal_lane("ramp", k)]
        assert 22.5 < ramp_curve < 23.5  # netconvert's 45-degree connection (22.95 m at Flow's merge)
        rest = (3 - k) * (0.1 + 500 + hw_internal + 100)  # from merge k's exit edge over the later merges
        assert info.exit_distance[info.ramp_chains[k - 1][0]] == pytest.approx(100 + 0.1 + 100 + ramp_curve + 100 + rest,
                                                                                abs=1e-6)
    assert info.merge_position(2) - info.merge_position(1) == pytest.approx(600 + hw_internal + 0.1, abs=1e-6)
    # The observations' L is Flow's network length, the same on one merge or on three.
    assert info.feature_length == _info(SCENARIOS["merge2"]).total_length == pytest.approx(947.68, abs=0.01)
    assert info.total_length == pytest.approx(sum(info.lane_length.values()))


@pytest.mark.parametrize("ramps", [0, MAX_RAMPS + 1, 2.5])
def test_ramps_out_of_range_is_named(ramps):
    with pytest.raises(ScenarioError) as e:
        get_scenario("merge2", ramps=ramps)
    assert e.value.field == "ramps"
    assert "ramps" in str(e.value) and ("[1, 20]" in str(e.value) or "integer" in str(e.value))


def test_presets_are_merge2_on_more_merges():
    for name, cfg in DENSE_SCENARIOS.items():
        assert get_scenario(name) == cfg and cfg.name == name
        base = SCENARIOS["merge2"].replace(name=name, ramps=cfg.ramps, av_share=cfg.av_share, num_rl=cfg.num_rl)
        assert cfg == base  # nothing else differs from merge2
    assert [c.ramps for c in DENSE_SCENARIOS.values()] == [2, 4, 8]
    assert all(c.av_share > SCENARIOS["merge2"].av_share for c in DENSE_SCENARIOS.values())
    assert get_scenario("merge0", ramps=5).ramps == 5  # any scenario takes ramps


def test_the_share_variant_is_merge2_with_twice_its_av_share_and_nothing_else():
    share = get_scenario("merge2-share2x").to_dict()
    base = SCENARIOS["merge2"].to_dict()
    assert {k for k in share if share[k] != base[k]} == {"name", "av_share", "num_rl"}
    assert share["av_share"] == pytest.approx(2 * base["av_share"], abs=0.002)


# Files the single-merge code wrote for merge2 (SUMO 1.28.0): sha256 prefixes, the net file
# without its "generated on" line.
MERGE2_KEY = "f66e81593fc37cc5"
MERGE2_FILES = {"merge.nod.xml": "4ce55be999045dff", "merge.edg.xml": "b86f31bcf3303d53",
                "merge.typ.xml": "8ced5746ffc667ad", "merge.rou.xml": "3a295250f53cf63c",
                "merge.add.xml": "5b14734abd505686", "merge.sumocfg": "d0ec21f1d153f735",
                "merge.net.xml": "084cd8c5800a0671"}


def test_one_ramp_is_flows_network_byte_for_byte():
    cfg = get_scenario("merge2", ramps=1)
    assert cfg == SCENARIOS["merge2"]
    assert "ramps" not in cfg.network_params() and "ramps" in get_scenario("merge2", ramps=2).network_params()
    if network.sumo_version() != "1.28.0":
        pytest.skip(f"the reference hashes are SUMO 1.28.0's, this is {network.sumo_version()}")
    files = network.scenario_files(cfg)
    assert files.directory.name == network.files_key(cfg) == MERGE2_KEY
    got = {}
    for name in MERGE2_FILES:
        lines = (files.directory / name).read_text().splitlines(keepends=True)
        got[name] = hashlib.sha256("".join(x for x in lines if "generated on" not in x).encode()).hexdigest()[:16]
    assert got == MERGE2_FILES


# ----------------------------------------------------------------------------- demand and exits
def test_blocked_ramp_backlog_is_sumos_count_at_every_entrance(open_sim, tmp_path):
    """A car stopped at the start of ramp 2 keeps every ramp-2 vehicle waiting: the backlog holds
    all of them (by hand) plus the highway's queue, as SUMO counts them itself."""
    horizon = 300
    cfg = THREE.replace(horizon=horizon)
    out = tmp_path / "blocked"
    sim = open_sim(cfg)
    sim.reset(2, sumo_output=out)
    libsumo.vehicle.add("blocker", "ramp2", "human", depart="now", departPos="base", departSpeed="0")
    sim.step()
    libsumo.vehicle.setSpeed("blocker", 0.0)
    while not sim.done:
        sim.step()
    m = sim.metrics()
    pending = Counter(v.rpartition(".")[0] for v in libsumo.simulation.getPendingVehicles())
    sim.close()

    hand_ramp2 = _emitted(cfg.ramp_inflow, horizon)
    assert hand_ramp2 == 9
    assert pending["human_ramp2"] == hand_ramp2          # every ramp-2 vehicle is still waiting
    assert pending["human_highway"] + pending["rl_highway"] > 0  # and the highway has its own queue
    assert m.insertion_backlog == sum(pending.values())
    demand = (cfg.initial_vehicles + 1 + _emitted(cfg.human_highway_inflow, horizon) + _emitted(cfg.av_inflow, horizon)
              + 3 * _emitted(cfg.ramp_inflow, horizon))  # + 1: the blocker
    assert m.vehicles_scheduled == m.departures + m.insertion_backlog == demand

    # SUMO's own files: the summary's waiting count and the undeparted trips, per entrance.
    rows = outputs.read_summary(out / outputs.SUMMARY_FILE)
    last = [r for r in rows if r.time + cfg.sim_step <= cfg.episode_seconds + 1e-9][-1]
    assert last.waiting == m.insertion_backlog and last.inserted == m.departures
    sumo = outputs.summary_metrics(rows, cfg.sim_step, every=cfg.control_dt, until=cfg.episode_seconds)
    assert sumo.mean_waiting == pytest.approx(m.mean_waiting, rel=5e-3)
    assert sumo.system_mean_speed == pytest.approx(m.system_mean_speed, rel=5e-3)
    trips = _trips(out / outputs.TRIPINFO_FILE)
    assert len(trips) == m.vehicles_scheduled
    undeparted = Counter(t["id"].rpartition(".")[0] for t in trips if float(t["depart"]) < 0)
    assert undeparted == pending
    total_delay = sum(float(t["timeLoss"]) + float(t["departDelay"]) for t in trips)
    assert m.mean_delay_s == pytest.approx(total_delay / len(trips), rel=5e-3)


def test_every_ramps_vehicles_reach_the_exit(open_sim, tmp_path):
    cfg = THREE.replace(horizon=400)
    out = tmp_path / "exit"
    sim = open_sim(cfg)
    m = sim.run_episode(None, 0, sumo_output=out)
    sim.close()
    trips = _trips(out / outputs.TRIPINFO_FILE)
    finished = [t for t in trips if float(t["arrival"]) >= 0]
    # Every vehicle that left did so at the end of the highway, and the outflow counts exactly them.
    assert {t["arrivalLane"] for t in finished} == {"center3_0"}
    assert len(finished) == m.arrivals
    assert m.outflow_veh_per_hour == pytest.approx(m.arrivals / cfg.episode_seconds * 3600)
    by_flow = Counter(t["id"].rpartition(".")[0] for t in finished)
    for flow in ("human_highway", "rl_highway", "human_ramp", "human_ramp2", "human_ramp3"):
        assert by_flow[flow] > 0, f"no {flow} vehicle reached the exit: {by_flow}"
    departed = Counter(t["id"].rpartition(".")[0] for t in trips if float(t["depart"]) >= 0)
    for k in ("", "2", "3"):
        assert departed[f"human_ramp{k}"] >= _emitted(cfg.ramp_inflow, 400) - 1  # the ramps are not blocked


# ----------------------------------------------------------------------------- observations across merges
EMPTY_TWO = get_scenario("merge0", ramps=2, highway_inflow=0, ramp_inflow=0, initial_vehicles=0, horizon=30)


def test_leader_across_the_node_between_two_merges(open_sim):
    sim = open_sim(EMPTY_TWO)
    sim.reset()
    libsumo.route.add("r_center", ["center", "left2", "center2"])
    libsumo.route.add("r_left2", ["left2", "center2"])
    libsumo.vehicle.add("av", "r_center", "rl", depart="now", departPos="60", departSpeed="10")
    libsumo.vehicle.add("h", "r_left2", "human", depart="now", departPos="30", departSpeed="10")
    sim.step()
    o = sim.observations()["av"]
    x_av, x_h = libsumo.vehicle.getLanePosition("av"), libsumo.vehicle.getLanePosition("h")
    node = sim.net.lane_length[":right_0_0"]  # the plain node `right` between the merges
    assert o.leader == "h" and libsumo.vehicle.getLaneID("h") == "left2_0"
    expected = (100 - x_av) + node + x_h - LENGTH
    assert o.leader_gap == pytest.approx(expected, abs=1e-6)
    # Positions along the road: to the end of center2, and they differ by the gap plus a length.
    assert o.position == pytest.approx((100 - x_av) + node + 500 + sim.net.lane_length[":center2_1_0"] + 100, abs=1e-6)
    h_pos = sim.net.exit_distance["left2_0"] - x_h
    assert o.position - h_pos - LENGTH == pytest.approx(expected, abs=1e-6)
    assert o.features[2] == pytest.approx(expected / 947.68, rel=1e-4)  # L is Flow's network length


def test_positions_gaps_and_order_agree_with_sumo_on_merge2_x2(open_sim):
    """Every AV at several busy steps: position = SUMO's driving distance to the exit; a leader or
    follower on the highway route is that far away by position; av_ids (the order the attention's
    relative-position classes rank) is SUMO's order along the road."""
    cfg = DENSE_SCENARIOS["merge2-x2"].replace(horizon=400)
    sim = open_sim(cfg)
    sim.reset(1)
    exit_edge = sim.net.merges[-1].post
    highway = set(sim.net.highway_lanes)
    checked = pairs = 0
    while not sim.done:
        sim.step()
        if sim.step_index % 50:
            continue
        obs = sim.observations()
        pos_of = {}
        for vid, o in obs.items():
            drive = libsumo.vehicle.getDrivingDistance(vid, exit_edge, 100.0)
            assert o.position == pytest.approx(drive, abs=1e-6), (vid, o.lane_id)
            pos_of[vid] = o.position
            checked += 1
        for o in obs.values():
            for other, gap, sign in ((o.leader, o.leader_gap, 1), (o.follower, o.follower_gap, -1)):
                if other is None or libsumo.vehicle.getLaneID(other) not in highway:
                    continue
                other_pos = sim.net.exit_distance[libsumo.vehicle.getLaneID(other)] - libsumo.vehicle.getLanePosition(other)
                assert sign * (o.position - other_pos) - LENGTH == pytest.approx(gap, abs=1e-6)
                pairs += 1
        assert list(obs) == sim.av_ids == sorted(pos_of, key=lambda v: (pos_of[v], v))
        edges = {libsumo.vehicle.getRoadID(v) for v in obs}
        if sim.step_index == 400:
            assert {"left2", "center2"} & edges and {"left", "inflow_highway"} & edges  # AVs on both merges
    assert checked > 100 and pairs > 50


def test_attention_policy_acts_on_merge2_x2(open_sim):
    """The merge2 policy, unchanged, on a full two-merge highway: each AV's own decision from every
    other AV equals the batched forward, and every AV on the road gets an action."""
    from fleet_policy import load_checkpoint
    from merge_scenario import FEATURE_NAMES

    policy = load_checkpoint(POLICY, expected_spec=FEATURE_NAMES)
    cfg = DENSE_SCENARIOS["merge2-x2"].replace(horizon=320)
    sim = open_sim(cfg)
    sim.reset(0)
    for _ in range(300):  # IDM fills the highway
        sim.step()
    assert len(sim.av_ids) > SCENARIOS["merge2"].num_rl  # more AVs than merge2 ever has
    while not sim.done:
        obs = sim.observations()
        batched = policy.act_observations(obs)
        feats = np.stack([o.features for o in obs.values()])
        pos = np.array([o.position for o in obs.values()])
        for i, vid in enumerate(obs):
            others = [j for j in range(len(obs)) if j != i]
            alone = policy.act_one(feats[i], pos[i], feats[others], pos[others])
            assert alone == pytest.approx(batched[vid], abs=1e-4)
        assert set(batched) == set(obs) and all(-1.5 <= a <= 1.5 for a in batched.values())
        res = sim.step(batched)
        assert res.idm_avs == () and res.ignored_actions == () and len(res.controlled) == len(obs)
    assert sim.metrics().collisions == 0


# ----------------------------------------------------------------------------- the commands
def test_commands_take_the_presets_and_metrics_agree_with_sumo(tmp_path):
    env = dict(os.environ)
    out = tmp_path / "x2"
    _avfleet(env, "baseline", "--scenario", "merge2-x2", "--seed", "5000", "--sumo-output", str(out),
             "--json", str(tmp_path / "b.json"), "--no-progress")
    ep = json.loads((tmp_path / "b.json").read_text())["episodes"][0]
    cfg = DENSE_SCENARIOS["merge2-x2"]
    d = out / outputs.EPISODE_DIR.format(index=0, seed=5000)
    assert json.loads((d / outputs.SCENARIO_FILE).read_text())["ramps"] == 2
    rows = outputs.read_summary(d / outputs.SUMMARY_FILE)
    sumo = outputs.summary_metrics(rows, cfg.sim_step, every=cfg.control_dt, until=cfg.episode_seconds)
    assert sumo.rows == ep["steps"] == cfg.horizon
    assert ep["mean_waiting"] > 10  # a queue formed: the check is not vacuous
    for key in ("system_mean_speed", "mean_waiting", "mean_speed"):
        assert ep[key] == pytest.approx(getattr(sumo, key), rel=5e-3), key
    last = [r for r in rows if r.time + cfg.sim_step <= cfg.episode_seconds + 1e-9][-1]
    assert ep["insertion_backlog"] == last.waiting and ep["departures"] == last.inserted
    assert ep["arrivals"] == last.arrived
    trips, delay = outputs.tripinfo_delay(d / outputs.TRIPINFO_FILE)
    assert trips == ep["vehicles_scheduled"] and ep["mean_delay_s"] == pytest.approx(delay / trips, rel=5e-3)
    assert ep["max_avs"] <= cfg.num_rl  # num_rl is the most AVs measured at once

    png = tmp_path / "ts.png"
    _avfleet(env, "plot", "timespace", "--run", str(out), "--out", str(png), "--dpi", "40")
    assert png.read_bytes()[:4] == b"\x89PNG"
    show = _avfleet(env, "scenario", "show", "--scenario", "merge2-x4", "--json", str(tmp_path / "s.json"))
    facts = json.loads((tmp_path / "s.json").read_text())["network"]
    assert "internal lane ramp :center4_0_0" in show.stdout and len(facts["internal_lane_speed_m_s"]) == 8
    bad = _avfleet(env, "baseline", "--scenario", "merge2", "--set", "ramps=21", check=False)
    assert bad.returncode == 2 and "ramps: must be in [1, 20]" in bad.stderr and "Traceback" not in bad.stderr
