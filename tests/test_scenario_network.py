"""The generated network: what SUMO 1.28's netconvert builds from the scenario parameters."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import pytest

from merge_scenario import get_scenario, network

# Every test of this module builds into a cache of the session's own (conftest.py).
pytestmark = pytest.mark.usefixtures("cache_dir")


def _net(cfg):
    files = network.scenario_files(cfg)
    return files, ET.parse(files.net).getroot()


def test_edge_lengths_and_internal_lanes():
    files, root = _net(get_scenario("merge0"))
    edges = {e.get("id"): e for e in root.iter("edge")}
    normal = {k: float(v.find("lane").get("length")) for k, v in edges.items() if not k.startswith(":")}
    assert normal == {"inflow_highway": 100.0, "left": 500.0, "inflow_merge": 100.0, "bottom": 100.0,
                      "center": 100.0}
    for e in edges.values():
        assert len(e.findall("lane")) == 1  # single lanes everywhere
    for k in normal:
        assert float(edges[k].find("lane").get("speed")) == 30.0
    info = network.network_info(str(files.net))
    assert info.highway_lanes == ("inflow_highway_0", ":left_0_0", "left_0", ":center_1_0", "center_0")
    assert info.ramp_lanes == ("inflow_merge_0", ":bottom_0_0", "bottom_0", ":center_0_0", "center_0")
    # L: every lane, internal ones included (about 948 m).
    assert info.total_length == pytest.approx(947.68, abs=0.01)
    assert info.highway_route_length == pytest.approx(724.63, abs=0.01)
    assert info.ramp_route_length == pytest.approx(323.05, abs=0.01)
    # No turnarounds: exactly the two approaches into `center` and one link per other node.
    conns = [(c.get("from"), c.get("to")) for c in root.iter("connection") if not c.get("from").startswith(":")]
    assert sorted(conns) == [("bottom", "center"), ("inflow_highway", "left"), ("inflow_merge", "bottom"),
                             ("left", "center")]


def test_ramp_has_priority_at_the_merge_and_a_capped_internal_lane():
    files, root = _net(get_scenario("merge1"))
    info = network.network_info(str(files.net))
    state = {c.get("from"): c.get("state") for c in root.iter("connection") if c.get("to") == "center"
             and not c.get("from").startswith(":")}
    assert state == {"bottom": "M", "left": "m"}  # M: major link (right of way), m: minor (yields)
    assert info.merge_priority == "ramp"
    ramp, highway = info.internal_lane("ramp"), info.internal_lane("highway")
    assert info.lane_speed[ramp] == pytest.approx(15.67, abs=0.01)  # curvature cap (about 15.7 m/s)
    assert info.lane_speed[highway] == 30.0
    junction = next(j for j in root.iter("junction") if j.get("id") == "center")
    assert junction.get("type") == "priority" and float(junction.get("radius")) == 10.0


def test_pre_merge_length_variant_changes_the_geometry():
    base = network.network_info(str(network.scenario_files(get_scenario("merge0")).net))
    short = network.network_info(str(network.scenario_files(get_scenario("merge0", pre_merge_length=300)).net))
    assert short.lane_length["left_0"] == 300.0
    # The internal lanes follow the moved junction geometry too (748.00 vs 947.68 - 200 here).
    assert short.total_length == pytest.approx(sum(short.lane_length.values()))
    assert short.total_length == pytest.approx(base.total_length - 200, abs=1.0)
    assert short.merge_priority == "ramp"


def test_files_are_cached_by_parameter_hash(cache_dir):
    cfg = get_scenario("merge2")
    first = network.scenario_files(cfg)
    assert first.directory.is_relative_to(cache_dir)
    assert first.directory.name == network.files_key(cfg)
    mtime = first.net.stat().st_mtime_ns
    again = network.scenario_files(cfg.replace(seed=5, horizon=3))
    assert again == first and again.net.stat().st_mtime_ns == mtime  # not rebuilt
    other = network.scenario_files(cfg.replace(av_share=0.2))
    assert other.directory != first.directory
    assert not list(cache_dir.glob("scenarios/.tmp-*"))  # no half-written folders left


def test_routes_flows_and_initial_vehicles():
    cfg = get_scenario("merge2")
    files = network.scenario_files(cfg)
    root = ET.parse(files.routes).getroot()
    flows = {f.get("id"): f for f in root.iter("flow")}
    assert {k: float(f.get("vehsPerHour")) for k, f in flows.items()} == \
        {"human_highway": 1334.0, "rl_highway": 666.0, "human_ramp": 100.0}
    assert {f.get("type") for f in flows.values()} == {"human", "rl"}
    assert all(f.get("begin") == "1" and f.get("departLane") == "free" for f in flows.values())
    assert flows["rl_highway"].get("departSpeed") == "10" and flows["human_ramp"].get("departSpeed") == "7.5"
    init = [v for v in root.iter("vehicle")]
    assert len(init) == 5 and all(v.get("departSpeed") == "0" and v.get("type") == "human" for v in init)
    info = network.network_info(str(files.net))
    # Flow's even spacing: L/5 apart from x = 0 along highway then ramp, never on an internal lane.
    assert network.initial_positions(cfg, info) == [
        ("inflow_highway", 0.0), ("left", 89.436), ("left", 278.972), ("left", 468.508), ("inflow_merge", 33.514)]
    vtypes = ET.parse(files.additional).getroot().findall("vType")
    for vt in vtypes:
        assert (vt.get("carFollowModel"), vt.get("accel"), vt.get("decel"), vt.get("tau"), vt.get("minGap"),
                vt.get("maxSpeed"), vt.get("length")) == ("IDM", "2.6", "4.5", "1.0", "2.5", "30", "5")
    assert sorted(vt.get("id") for vt in vtypes) == ["human", "rl"]
    # Poisson inflows: SUMO's exponential gaps at the same rates, in vehicles per second
    poisson = ET.parse(network.scenario_files(cfg.replace(inflow_process="poisson")).routes).getroot()
    assert {f.get("id"): f.get("period") for f in poisson.iter("flow")} == \
        {"human_highway": "exp(0.370555556)", "rl_highway": "exp(0.185)", "human_ramp": "exp(0.0277777778)"}
    assert all(f.get("vehsPerHour") is None for f in poisson.iter("flow"))
    # No flow line for a zero inflow (SUMO rejects vehsPerHour=0).
    empty = ET.parse(network.scenario_files(cfg.replace(ramp_inflow=0)).routes).getroot()
    assert "human_ramp" not in {f.get("id") for f in empty.iter("flow")}


def test_concurrent_builders_share_one_cache_entry(tmp_path):
    """Rollout workers start together: several processes building the same files must all
    succeed and agree, with no half-written folder left behind."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, AVFLEET_CACHE_DIR=str(tmp_path))
    code = ("from merge_scenario import get_scenario, scenario_files;"
            "f = scenario_files(get_scenario('merge1', pre_merge_length=444));"
            "print(f.directory)")
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, text=True)
             for _ in range(4)]
    dirs = {p.communicate(timeout=120)[0].strip() for p in procs}
    assert all(p.returncode == 0 for p in procs)
    assert len(dirs) == 1
    assert len(list((tmp_path / "scenarios").iterdir())) == 1
    assert len(list((tmp_path / "nets").iterdir())) == 1
