"""MergeSimulation on real SUMO: episodes, determinism, resets, hand-built observations, reward.

libsumo runs one simulation per process, so the module shares one MergeSimulation at a time
(``sims.get(cfg)`` closes the previous one when a test needs another config).
"""

from __future__ import annotations

import math

import libsumo
import numpy as np
import pytest

from merge_scenario import ACCEL_BOUNDS, MergeSimulation, SimulationStateError, get_scenario
from merge_scenario.simulation import active_simulation

MIN_GAP = 2.5
LENGTH = 5.0


class Sims:
    def __init__(self):
        self.sim: MergeSimulation | None = None

    def get(self, cfg) -> MergeSimulation:
        if self.sim is not None and not self.sim.closed and self.sim.cfg == cfg:
            return self.sim
        self.close()
        stale = active_simulation()
        if stale is not None:
            stale.close()
        self.sim = MergeSimulation(cfg)
        return self.sim

    def close(self):
        if self.sim is not None:
            self.sim.close()
            self.sim = None


@pytest.fixture(scope="module")
def sims(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("AVFLEET_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "avfleet-cache"))
        holder = Sims()
        yield holder
        holder.close()


# An empty road: no inflows, no initial vehicles; tests place vehicles with libsumo themselves.
EMPTY = get_scenario("merge0", highway_inflow=0, ramp_inflow=0, initial_vehicles=0, horizon=30)


def place(vid, edge, pos, speed, vtype="rl"):
    route = f"test_from_{edge}"
    if route not in libsumo.route.getIDList():
        edges = {"left": ["left", "center"], "center": ["center"], "bottom": ["bottom", "center"]}[edge]
        libsumo.route.add(route, edges)
    libsumo.vehicle.add(vid, route, vtype, depart="now", departLane="0", departPos=str(pos),
                        departSpeed=str(speed))


def empty_road(sims):
    sim = sims.get(EMPTY)
    sim.reset()
    return sim


# ----------------------------------------------------------------------------- whole episodes

def test_full_merge0_episode_and_per_step_invariants(sims):
    cfg = get_scenario("merge0", seed=0)
    sim = sims.get(cfg)
    sim.reset()
    speed_sum = vehicle_steps = arrivals = 0
    while not sim.done:
        res = sim.step()
        ids = libsumo.vehicle.getIDList()
        # The maintained vehicle set is exactly SUMO's.
        assert sorted(sim.vehicle_ids) == sorted(ids)
        assert res.num_vehicles == len(ids)
        speed_sum += sum(libsumo.vehicle.getSpeed(v) for v in ids)
        vehicle_steps += len(ids)
        arrivals += res.arrivals
        avs = sorted(v for v in ids if libsumo.vehicle.getTypeID(v) == "rl")
        assert sorted(sim.av_ids) == avs
        obs = sim.observations()
        assert list(obs) == sim.av_ids
        positions = [o.position for o in obs.values()]
        assert positions == sorted(positions)  # closest to the exit first
        feats = sim.features()
        assert feats.dtype == np.float32 and feats.shape == (len(avs), 5)
        assert np.isfinite(feats).all() and (feats > -2).all() and (feats < 2).all()
        for o in obs.values():
            assert o.features.shape == (5,) and o.features.dtype == np.float32
            assert o.speed == libsumo.vehicle.getSpeed(o.veh_id)
            assert o.edge == libsumo.vehicle.getRoadID(o.veh_id)
            assert o.lane == libsumo.vehicle.getLaneIndex(o.veh_id)
    m = sim.metrics()
    assert m.steps == 750 and m.sim_time == 750.0 and m.truncated and not m.terminated
    assert m.mean_speed == pytest.approx(speed_sum / vehicle_steps, rel=1e-12)
    assert m.arrivals == arrivals and m.outflow_veh_per_hour == pytest.approx(arrivals * 3600 / 750)
    # The baseline's acceptance band: 7.5-9.5 m/s, no collisions; return in [0, 750].
    assert 7.5 <= m.mean_speed <= 9.5
    assert m.collisions == 0
    assert 0 < m.episode_return < 750
    assert 1 <= m.max_avs <= 10 and m.max_controlled == 0 and m.idm_av_steps > 0
    assert m.insertion_backlog > 0  # demand exceeds the merge's capacity (docs/scenario.md)
    d = m.to_dict()
    assert {"mean_speed", "outflow_veh_per_hour", "return", "collisions", "max_avs", "mean_avs",
            "arrivals", "insertion_backlog"} <= set(d)
    with pytest.raises(SimulationStateError):
        sim.step()  # the episode is over


def _run(sim, seed, steps=None):
    sim.reset(seed)
    trace = []
    while not sim.done:
        res = sim.step({v: 0.5 for v in sim.av_ids[::2]})
        trace.append((res.reward, tuple(sim.av_ids), float(sim.features().sum())))
    return sim.metrics().to_dict(), trace


def test_same_seed_same_metrics_different_seed_differs(sims):
    sim = sims.get(get_scenario("merge1", horizon=200))
    a, ta = _run(sim, 3)
    b, tb = _run(sim, 3)
    c, _ = _run(sim, 4)
    assert a == b and ta == tb
    assert a["mean_speed"] != c["mean_speed"] and a["return"] != c["return"]
    assert a["seed"] == 3 and c["seed"] == 4


def _av_entry_gaps(sim, seed: int) -> list[int]:
    """Control steps between consecutive AVs' first appearances over one IDM episode."""
    sim.reset(seed)
    first_seen: dict[str, int] = {}
    while not sim.done:
        sim.step({})
        for v in sim.av_ids:
            first_seen.setdefault(v, sim.step_index)
    steps = sorted(first_seen.values())
    return [b - a for a, b in zip(steps, steps[1:])]


@pytest.mark.parametrize("process", ["periodic", "poisson"])
def test_inflow_process_periodic_or_poisson(sims, process):
    # 250 AVs/h on a light road, so each enters as it is due: one every 14.4 s on average
    cfg = get_scenario("merge0", highway_inflow=500, av_share=0.5, ramp_inflow=0, inflow_process=process)
    sim = sims.get(cfg)
    gaps = _av_entry_gaps(sim, 1)
    assert _av_entry_gaps(sim, 1) == gaps
    mean = sum(gaps) / len(gaps)
    cv = math.sqrt(sum((g - mean) ** 2 for g in gaps) / (len(gaps) - 1)) / mean
    if process == "periodic":  # Flow's: the same fixed period on every seed
        assert set(gaps[1:]) <= {14, 15} and _av_entry_gaps(sim, 2) == gaps  # the first AV enters at t = 1 s
    else:  # exponential gaps (coefficient of variation 1) at the same mean rate, redrawn per seed
        assert 10 < mean < 20 and cv > 0.6, (mean, cv)
        assert _av_entry_gaps(sim, 2) != gaps


def test_reset_clears_everything_and_ids_repeat_across_resets(sims):
    sim = sims.get(get_scenario("merge2", horizon=60))
    sim.reset(1)
    first_ep = sim.episode
    seen1 = set()
    while not sim.done:
        res = sim.step({v: 1.0 for v in sim.av_ids})
        seen1 |= set(sim.av_ids)
        assert res.episode == first_ep
    assert seen1 and sim.metrics().max_controlled > 0
    leftover = sorted(seen1)[0]
    sim.reset(1)
    assert sim.episode == first_ep + 1
    assert sim.av_ids == [] and sim.observations() == {} and sim.step_index == 0 and sim.time == 0.0
    assert sim.features().shape == (0, 5)
    m = sim.metrics()
    assert (m.steps, m.arrivals, m.departures, m.max_avs, m.episode_return) == (0, 0, 0, 0, 0.0)
    # An id from the last episode is not on the road yet: its action is ignored, not applied.
    res = sim.step({leftover: 1.5})
    assert res.ignored_actions == (leftover,) and res.controlled == ()
    seen2 = set(sim.av_ids)
    while not sim.done:
        sim.step()
        seen2 |= set(sim.av_ids)
    assert seen2 == seen1  # SUMO reuses the ids: same names, new vehicles


def test_usage_errors(sims):
    sim = sims.get(get_scenario("merge0", horizon=30))
    with pytest.raises(SimulationStateError):
        MergeSimulation(get_scenario("merge0"))  # one libsumo simulation per process
    sim.reset()
    while not sim.av_ids:
        sim.step()
    with pytest.raises(ValueError):
        sim.step({sim.av_ids[0]: float("nan")})
    sims.close()
    fresh = sims.get(get_scenario("merge0", horizon=5))
    with pytest.raises(SimulationStateError):
        fresh.step()  # before reset


# ----------------------------------------------------------------------------- hand-built

def test_no_leader_no_follower(sims):
    sim = empty_road(sims)
    place("av", "left", 200, 10)
    res = sim.step()
    assert res.departed_avs == ("av",) and sim.av_ids == ["av"]
    o = sim.observations()["av"]
    v = libsumo.vehicle.getSpeed("av")
    assert o.leader is None and o.follower is None
    np.testing.assert_allclose(o.features, [v / 30, (30 - v) / 30, 1.0, v / 30, 1.0], rtol=1e-6)
    assert o.position == pytest.approx(sim.net.exit_distance["left_0"] - libsumo.vehicle.getLanePosition("av"))
    assert (o.edge, o.lane, o.lane_id) == ("left", 0, "left_0")
    assert res.c2 == 0.0  # no leader: no headway penalty


def test_leader_and_follower_gaps_are_bumper_to_bumper(sims):
    sim = empty_road(sims)
    L = sim.network_length
    place("av", "left", 200, 10)
    place("h_ahead", "left", 250, 10, "human")
    place("h_behind", "left", 150, 10, "human")
    sim.step()
    x = {v: libsumo.vehicle.getLanePosition(v) for v in ("av", "h_ahead", "h_behind")}
    s = {v: libsumo.vehicle.getSpeed(v) for v in x}
    lead_gap = x["h_ahead"] - LENGTH - x["av"]      # positions are front bumpers
    follow_gap = x["av"] - LENGTH - x["h_behind"]
    o = sim.observations()["av"]
    assert (o.leader, o.follower) == ("h_ahead", "h_behind")
    assert o.leader_gap == pytest.approx(lead_gap, abs=1e-9)
    assert o.follower_gap == pytest.approx(follow_gap, abs=1e-9)
    v = s["av"]
    np.testing.assert_allclose(
        o.features, [v / 30, (s["h_ahead"] - v) / 30, lead_gap / L, (v - s["h_behind"]) / 30, follow_gap / L],
        rtol=1e-6, atol=1e-7)


def test_leader_across_the_merge_junction(sims):
    sim = empty_road(sims)
    # (SUMO refuses to insert a car too close to the minor link to stop: 450 m, not 480 m)
    place("av", "left", 450, 10)
    place("h", "center", 20, 10, "human")
    sim.step()
    o = sim.observations()["av"]
    assert o.leader == "h"
    internal = sim.net.lane_length[sim.net.internal_lane("highway")]
    expected = (sim.net.lane_length["left_0"] - libsumo.vehicle.getLanePosition("av")) + internal \
        + libsumo.vehicle.getLanePosition("h") - LENGTH
    assert o.leader_gap == pytest.approx(expected, abs=1e-6)
    # ...and the difference of the two positions along the road says the same.
    h_pos = sim.net.exit_distance["center_0"] - libsumo.vehicle.getLanePosition("h")
    assert o.position - h_pos - LENGTH == pytest.approx(expected, abs=1e-6)


def test_av_leaving_mid_step_leaks_nothing(sims):
    sim = empty_road(sims)
    place("av_exit", "center", 85, 20)  # leaves during the first sub-step of the 2nd step
    place("av_back", "center", 40, 20)
    sim.step()
    assert sim.av_ids == ["av_exit", "av_back"]
    assert sim.observations()["av_back"].leader == "av_exit"
    res = sim.step({"av_exit": 1.5, "av_back": 0.0})  # an action for the leaving AV too
    assert res.arrived_avs == ("av_exit",) and res.arrivals == 1
    # It left in sub-step 1 of 2: the last sub-step's arrivals no longer list it.
    assert "av_exit" not in libsumo.simulation.getArrivedIDList()
    assert sim.av_ids == ["av_back"] and set(sim.observations()) == {"av_back"}
    o = sim.observations()["av_back"]
    assert o.leader is None and o.leader_gap is None
    v = libsumo.vehicle.getSpeed("av_back")
    np.testing.assert_allclose(o.features, [v / 30, (30 - v) / 30, 1.0, v / 30, 1.0], rtol=1e-6)
    assert (np.abs(sim.features()) < 2).all()  # nothing like Flow's -1001
    assert res.controlled == ("av_exit", "av_back")


def test_actions_are_clipped_and_applied_per_substep(sims):
    sim = empty_road(sims)
    place("av", "left", 100, 10)
    sim.step()
    v0 = libsumo.vehicle.getSpeed("av")
    res = sim.step({"av": -1.5})
    # slowDown(v + a*dt) at each of the 2 sub-steps of 0.5 s: exactly a * 1 s on a free road.
    assert libsumo.vehicle.getSpeed("av") == pytest.approx(v0 - 1.5, abs=1e-9)
    assert res.controlled == ("av",) and res.idm_avs == ()
    v1 = libsumo.vehicle.getSpeed("av")
    sim.step({"av": 99.0})  # clipped to ACCEL_BOUNDS[1]
    assert libsumo.vehicle.getSpeed("av") == pytest.approx(v1 + ACCEL_BOUNDS[1], abs=1e-9)
    v2 = libsumo.vehicle.getSpeed("av")
    res = sim.step({"ghost": 1.0})  # no action for the AV: SUMO's IDM (accel 2.6 on a free road)
    assert res.ignored_actions == ("ghost",) and res.idm_avs == ("av",)
    assert libsumo.vehicle.getSpeed("av") - v2 > ACCEL_BOUNDS[1] + 0.1
    m = sim.metrics()
    # IDM AV-steps count AVs on the road at the start of a step without an action: only the last
    # (in the first step the AV was inserted, so nobody could have commanded it).
    assert m.max_controlled == 1 and m.idm_av_steps == 1


def test_collision_ends_the_episode_with_zero_reward(sims):
    # Speed mode 0 switches SUMO's safe-speed check off, so an AV told to accelerate hits a stopped car.
    sim = sims.get(EMPTY.replace(speed_mode=0))
    sim.reset()
    place("h", "left", 300, 0, "human")
    place("av", "left", 240, 20)
    res = sim.step()
    for _ in range(20):
        if res.done:
            break
        res = sim.step({"av": 1.5})
    assert res.collided and res.terminated and res.done and not res.truncated
    assert res.reward == 0.0 and res.collisions >= 1
    m = sim.metrics()
    assert m.collisions >= 1 and m.terminated and m.steps < 20
    with pytest.raises(SimulationStateError):
        sim.step()


# ----------------------------------------------------------------------------- reward

def _hand_reward(target=20.0):
    """The reward of the state SUMO is in now, from libsumo calls alone (docs/scenario.md)."""
    ids = libsumo.vehicle.getIDList()
    speeds = np.array([libsumo.vehicle.getSpeed(v) for v in ids])
    norm_target = np.linalg.norm(np.full(len(ids), target))
    c1 = max(norm_target - np.linalg.norm(speeds - target), 0) / norm_target
    c2 = 0.0
    for av in (v for v in ids if libsumo.vehicle.getTypeID(v) == "rl"):
        leader = libsumo.vehicle.getLeader(av, 2000)
        v = libsumo.vehicle.getSpeed(av)
        if leader and leader[0] and v > 0:
            gap = leader[1] + MIN_GAP  # SUMO's gap excludes the follower's minGap
            c2 += min(max(gap / v, 0) - 1, 0)
    return c1, c2, max(c1 + 0.1 * c2, 0)


def test_reward_equals_hand_computation_on_a_recorded_step(sims):
    # A busy merge2 step, AVs under random accelerations.
    sim = sims.get(get_scenario("merge2", seed=5, horizon=300))
    sim.reset()
    rng = np.random.default_rng(0)
    while sim.step_index < 250:
        res = sim.step({v: float(rng.uniform(-1.5, 1.5)) for v in sim.av_ids})
    assert res.num_vehicles > 30 and res.num_avs > 5
    c1, c2, r = _hand_reward()
    assert (res.c1, res.c2, res.reward) == pytest.approx((c1, c2, r), abs=1e-12)

    # With IDM's 1 s time gap the headway term is rarely active in traffic, so also record a step
    # with an AV closing in on a slower car (speed mode 0: no safe-speed cap on its command).
    sim = sims.get(EMPTY.replace(speed_mode=0))
    sim.reset()
    place("h", "left", 300, 8, "human")
    place("av", "left", 250, 15)
    place("av2", "left", 100, 10)  # no close leader: contributes nothing to c2
    res = sim.step()
    recorded = None
    for _ in range(20):
        res = sim.step({"av": 1.5})
        if res.c2 < 0 and not res.collided:
            recorded = res
            break
    assert recorded is not None
    c1, c2, r = _hand_reward()
    assert c2 < 0
    assert (recorded.c1, recorded.c2, recorded.reward) == pytest.approx((c1, c2, r), abs=1e-12)
    assert not math.isclose(recorded.reward, recorded.c1)  # the headway term mattered
