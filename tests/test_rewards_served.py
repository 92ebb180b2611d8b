"""The rewards that count the vehicles served, `time-spent` and `distance` (merge_scenario/reward.py):
their terms by hand, the properties that make them safe for PPO, real SUMO episodes recomputed
from the recorded N, W and speeds, and a bad name refused with the choices named."""

from __future__ import annotations

import os

import libsumo
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from merge_scenario import MergeSimulation, ScenarioError, get_scenario
from merge_scenario.reward import (
    REWARDS,
    distance_term,
    free_flow_vehicles,
    scheduled_vehicles,
    step_reward,
    system_speed_term,
    time_spent_term,
)
from merge_scenario.simulation import active_simulation
from training.config import ConfigError, PPOConfig

TARGET = 20.0


# ----------------------------------------------------------------------------- by hand

def test_time_spent_term_by_hand():
    # merge2's demand over 750 s: 5 initial vehicles, 2000 + 100 veh/h -> 5 + 2100 * 750 / 3600.
    assert scheduled_vehicles(5, 2100.0, 750.0) == 442.5
    # 40 in the network and 20 waiting: 1 - 60 / 442.5 = 382.5 / 442.5
    assert time_spent_term(60, 442.5) == pytest.approx(382.5 / 442.5, abs=1e-15)
    assert time_spent_term(0, 442.5) == 1.0
    assert time_spent_term(500, 442.5) == 0.0  # beyond the bound: clipped, never negative
    assert step_reward(time_spent_term(60, 442.5), -0.5, False) == pytest.approx(382.5 / 442.5 - 0.05, abs=1e-15)


def test_distance_term_by_hand():
    # 2000 veh/h over a 700 m route and 100 veh/h over 300 m at 20 m/s:
    # F = (2000 * 700 + 100 * 300) / 3600 / 20 = 1430000 / 72000 vehicles.
    free_flow = free_flow_vehicles([(2000.0, 700.0), (100.0, 300.0)], TARGET)
    assert free_flow == pytest.approx(1_430_000 / 72_000, abs=1e-12)
    # 300 m/s summed in the network and 25 m/s of a vehicle that left: 325 * 3600 / 1430000 = 9/11.
    assert distance_term(300.0, 25.0, free_flow, TARGET) == pytest.approx(9 / 11, abs=1e-12)
    assert step_reward(distance_term(300.0, 25.0, free_flow, TARGET), -0.5, False) == \
        pytest.approx(9 / 11 - 0.05, abs=1e-12)


# ----------------------------------------------------------------------------- properties

def test_twenty_and_forty_vehicles_at_10_m_s_now_differ_the_right_way():
    free_flow, scheduled = 20.0, 400.0
    # demand's mean cannot tell them apart...
    assert system_speed_term(20 * 10.0, 20, TARGET) == system_speed_term(40 * 10.0, 40, TARGET) == 0.5
    # ...distance pays twice the distance carried, time-spent charges twice the time spent.
    assert distance_term(40 * 10.0, 0.0, free_flow, TARGET) == 2 * distance_term(20 * 10.0, 0.0, free_flow, TARGET)
    assert time_spent_term(40, scheduled) < time_spent_term(20, scheduled)
    assert 1 - time_spent_term(40, scheduled) == pytest.approx(2 * (1 - time_spent_term(20, scheduled)))


step = st.fixed_dictionaries({
    "n": st.integers(0, 300), "w": st.integers(0, 300), "mean_speed": st.floats(0.0, 30.0),
    "served": st.floats(0.0, 60.0), "c2": st.floats(-20.0, 0.0)})


def _c1(reward: str, s: dict) -> float:
    return (time_spent_term(s["n"] + s["w"], 442.5) if reward == "time-spent"
            else distance_term(s["n"] * s["mean_speed"], s["served"], 19.0, TARGET))


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(("time-spent", "distance")), st.lists(step, min_size=1, max_size=30), st.data())
def test_a_collision_is_never_better_than_driving_on(reward, steps, data):
    rewards = [step_reward(_c1(reward, s), s["c2"], False) for s in steps]
    assert min(rewards) >= 0.0
    # The same step with a collision earns no more...
    for s, r in zip(steps, rewards):
        assert step_reward(_c1(reward, s), s["c2"], True) <= r
    # ...and a crash at step k (0 there, the episode over) returns no more than driving on.
    k = data.draw(st.integers(0, len(steps) - 1))
    assert sum(rewards[:k]) + 0.0 <= sum(rewards)


def test_the_plain_time_spent_penalty_would_pay_for_crashing():
    # Why time-spent is offset: with r = -(N + W) / M a crash's 0 beats every step driven on.
    plain = [-(n + w) / 442.5 for n, w in ((30, 10), (35, 20), (40, 30))]
    assert 0.0 > max(plain)
    assert min(time_spent_term(n + w, 442.5) for n, w in ((30, 10), (35, 20), (40, 30))) > 0.0


def test_a_served_vehicle_does_not_lower_distance_as_it_lowers_demand():
    # 20 vehicles summing 200 m/s in the network, and one more at 25 m/s that then leaves.
    before_demand = system_speed_term(200.0 + 25.0, 21, TARGET)
    after_demand = system_speed_term(200.0, 20, TARGET)
    assert after_demand < before_demand  # demand's mean drops as the fast vehicle is served
    before = distance_term(200.0 + 25.0, 0.0, 19.0, TARGET)
    assert distance_term(200.0, 25.0, 19.0, TARGET) == before  # served this step: as if it drove on


# ----------------------------------------------------------------------------- real SUMO episodes

@pytest.fixture
def sim_of(tmp_path, monkeypatch):
    monkeypatch.setenv("AVFLEET_CACHE_DIR", str(tmp_path / "avfleet-cache"))
    held: list[MergeSimulation] = []

    def make(cfg):
        stale = active_simulation()
        if stale is not None:
            stale.close()
        held.append(MergeSimulation(cfg))
        return held[-1]

    yield make
    for s in held:
        s.close()


def _route_length(first_edge: str) -> float:
    """SUMO's driving distance from a route's start to the exit (the end of `center`)."""
    return libsumo.simulation.getDistanceRoad(first_edge, 0.0, "center", libsumo.lane.getLength("center_0"), True)


@pytest.mark.parametrize("reward", ["time-spent", "distance"])
def test_a_merge2_episode_pays_the_formula_of_its_recorded_steps(sim_of, reward):
    cfg = get_scenario("merge2", reward=reward, seed=4, horizon=300)
    sim = sim_of(cfg)
    sim.reset()
    scheduled = 5 + (2000 + 100) * 300 / 3600
    rng = np.random.default_rng(1)
    speed_of: dict[str, float] = {}
    total = c2_sum = served_steps = 0
    free_flow = None
    while not sim.done:
        res = sim.step({v: float(rng.uniform(-1.5, 1.5)) for v in sim.av_ids})
        if free_flow is None:
            free_flow = (2000 / 3600 * _route_length("inflow_highway")
                         + 100 / 3600 * _route_length("inflow_merge")) / TARGET
        ids = libsumo.vehicle.getIDList()
        n, w = len(ids), len(libsumo.simulation.getPendingVehicles())
        speeds = [libsumo.vehicle.getSpeed(v) for v in ids]
        served = sum(v for vid, v in speed_of.items() if vid not in ids)  # left during this step
        speed_of = dict(zip(ids, speeds))
        assert (res.num_vehicles, res.waiting) == (n, w)
        c1 = 1 - (n + w) / scheduled if reward == "time-spent" else (sum(speeds) + served) / (TARGET * free_flow)
        assert res.c1 == pytest.approx(c1, abs=1e-12)
        assert res.reward == pytest.approx(max(c1 + 0.1 * res.c2, 0.0), abs=1e-12) and res.reward > 0
        total += res.reward
        c2_sum += res.c2
        served_steps += served > 0
    assert not res.collided and res.truncated
    assert served_steps > 20  # vehicles left, and the distance reward credited them
    m = sim.metrics()
    assert m.episode_return == pytest.approx(total, abs=1e-9)
    if reward == "time-spent":
        # No step was clipped, so its return is the horizon less the demand's total time spent in
        # units of M control steps, plus the headway term.
        time_spent_steps = m.total_time_spent_veh_h * 3600 / cfg.control_dt
        assert total == pytest.approx(300 - time_spent_steps / scheduled + 0.1 * c2_sum, abs=1e-9)


def test_crawling_at_the_entrance_loses_under_both(sim_of):
    # tests/test_metrics.py's scripted metering: every AV on the entrance edge holds 5 m/s.
    def crawl(s):
        return {vid: max(-1.5, min(1.5, 5.0 - o.speed)) for vid, o in s.observations().items()
                if o.edge == "inflow_highway"}

    for reward in ("time-spent", "distance"):
        sim = sim_of(get_scenario("merge2", reward=reward))
        idm, crawled = sim.run_episode(None, 0), sim.run_episode(crawl, 0)
        assert crawled.total_time_spent_veh_h > 1.3 * idm.total_time_spent_veh_h
        assert crawled.episode_return < idm.episode_return


def test_served_rewards_need_a_demand_to_measure_against():
    get_scenario("merge2", reward="distance", ramp_inflow=0)  # the highway's demand alone is enough
    for reward in ("time-spent", "distance"):
        with pytest.raises(ScenarioError, match="highway_inflow \\+ ramp_inflow > 0") as e:
            get_scenario("merge0", reward=reward, highway_inflow=0, ramp_inflow=0)
        assert e.value.field == "reward"


# ----------------------------------------------------------------------------- a bad name

def test_a_bad_reward_is_refused_with_the_choices_named():
    with pytest.raises(ScenarioError, match="must be one of flow, demand, time-spent, distance, got 'speed'"):
        get_scenario("merge2", reward="speed")
    with pytest.raises(ConfigError, match="must be one of flow, demand, time-spent, distance") as e:
        PPOConfig(reward="speed")
    assert e.value.field == "reward"
    for reward in REWARDS:
        assert PPOConfig(reward=reward).reward == reward


def test_avfleet_train_refuses_a_bad_reward_naming_the_choices():
    from fleet_util import avfleet

    r = avfleet(dict(os.environ), "train", "--reward", "speed", "--timesteps", "10", "--out", "/tmp/never")
    assert r.returncode == 2
    assert "argument --reward: invalid choice: 'speed' (choose from 'flow', 'demand', 'time-spent', 'distance')" \
        in r.stderr
