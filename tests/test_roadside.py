"""The roadside unit on real SUMO: its rows are libsumo's own ramp vehicles, read independently
(each vehicle's route, route index, speed and SUMO's driving distance to the merge's post edge)."""

from __future__ import annotations

import libsumo
import pytest

from merge_scenario import MergeSimulation, get_scenario
from merge_scenario.roadside import RoadsideUnit
from merge_scenario.simulation import active_simulation


def sumo_ramp_vehicles(sim, range_m):
    """vehicle id -> (merge, merge distance, speed) of every vehicle SUMO has on a ramp, not yet on
    its merge's post edge, within range_m of it: SUMO's getDrivingDistance, not the unit's sums."""
    out = {}
    for vid in libsumo.vehicle.getIDList():
        route = libsumo.vehicle.getRoute(vid)
        for k, m in enumerate(sim.net.merges, 1):
            if route[0] == m.ramp_entrance and libsumo.vehicle.getRouteIndex(vid) < route.index(m.post):
                distance = libsumo.vehicle.getDrivingDistance(vid, m.post, 0.0)
                if distance <= range_m:
                    out[vid] = (k, distance, libsumo.vehicle.getSpeed(vid))
    return out


@pytest.fixture
def fresh(tmp_path, monkeypatch):
    monkeypatch.setenv("AVFLEET_CACHE_DIR", str(tmp_path / "cache"))
    stale = active_simulation()
    if stale is not None:
        stale.close()
    sims = []

    def make(cfg):
        sims.append(MergeSimulation(cfg))
        return sims[-1]

    yield make
    for s in sims:
        s.close()


@pytest.mark.parametrize("ramps, range_m", [(1, 200.0), (1, 40.0), (2, 200.0)])
def test_rows_are_sumos_own_ramp_vehicles(fresh, ramps, range_m):
    sim = fresh(get_scenario("merge2", ramps=ramps, horizon=120, seed=4))
    unit = RoadsideUnit(sim.net, range_m)
    sim.reset()
    seen, merges = 0, set()
    while not sim.done:
        sim.step()
        rows = unit.rows(sim)
        sumo = sumo_ramp_vehicles(sim, range_m)
        assert {r.vehicle_id for r in rows} == set(sumo)
        for r in rows:
            k, distance, speed = sumo[r.vehicle_id]
            assert r.merge == k and r.speed == speed
            assert r.merge_distance == pytest.approx(distance, abs=1e-6)
            # the AVs' frame: metres to the exit, the merge point the start of the post edge
            assert r.position == pytest.approx(distance + sim.net.exit_distance[f"{sim.net.merges[k - 1].post}_0"])
            assert 0.0 <= r.merge_distance <= range_m
        assert rows == sorted(rows, key=lambda r: (r.merge, r.merge_distance, r.vehicle_id))
        seen += len(rows)
        merges |= {r.merge for r in rows}
    assert seen > 5 and merges == set(range(1, ramps + 1))  # the ramps were busy: the test saw them


def test_merge_points_and_lanes_by_hand(fresh):
    sim = fresh(get_scenario("merge2", horizon=10))
    # Flow's lengths: the post edge `center` is 100 m long, the exit at its end; the ramp's internal
    # lane through the merge (22.95 m) ends at the merge point, `bottom` and `inflow_merge` before it.
    assert RoadsideUnit(sim.net).merge_points == (100.0,)
    assert set(RoadsideUnit(sim.net, 20.0).lanes) == {":center_0_0"}
    assert set(RoadsideUnit(sim.net, 30.0).lanes) == {":center_0_0", "bottom_0"}
    assert set(RoadsideUnit(sim.net, 200.0).lanes) == {":center_0_0", "bottom_0", ":bottom_0_0", "inflow_merge_0"}


@pytest.mark.parametrize("bad", [0.0, -5.0, float("nan"), float("inf")])
def test_a_bad_range_is_refused_by_name(fresh, bad):
    sim = fresh(get_scenario("merge2", horizon=10))
    with pytest.raises(ValueError, match="roadside range"):
        RoadsideUnit(sim.net, bad)
