"""The PettingZoo ParallelEnv wrapper: PettingZoo's own API test, and agents coming and going."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from merge_scenario import get_scenario
from merge_scenario.pettingzoo_env import MergeParallelEnv, possible_av_ids
from merge_scenario.simulation import active_simulation


@pytest.fixture
def make_env(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("AVFLEET_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "avfleet-cache"))
    stale = active_simulation()
    if stale is not None:
        stale.close()
    envs = []

    def make(*args, **kwargs):
        env = MergeParallelEnv(*args, **kwargs)
        envs.append(env)
        return env

    yield make
    for env in envs:
        env.close()


def test_parallel_api_test(make_env):
    env = make_env("merge2", horizon=150)
    with warnings.catch_warnings():
        # AVs still in the insertion queue at the horizon never become agents: PettingZoo warns.
        warnings.filterwarnings("ignore", message="No agents present but not all possible_agents")
        parallel_api_test(env, num_cycles=1000)


def test_agents_come_and_go(make_env):
    env = make_env("merge0", horizon=200, seed=2)
    obs, infos = env.reset()
    assert env.agents and set(obs) == set(env.agents)  # reset skips the AV-less start
    assert infos[env.agents[0]]["skipped_steps"] > 0
    assert env.observation_space(env.agents[0]).shape == (5,)
    assert env.action_space(env.agents[0]).low[0] == -1.5
    left = entered = 0
    seen = set(env.agents)
    # Seeded, and never braking: unseeded samples from the whole range sometimes slowed every AV
    # so much that none left within the horizon, and the test failed by chance.
    rng = np.random.default_rng(0)
    while env.agents:
        before = list(env.agents)
        actions = {}
        for a in env.agents:
            space = env.action_space(a)
            actions[a] = rng.uniform(0.0, space.high).astype(space.dtype)
            assert space.contains(actions[a])
        obs, rew, term, trunc, infos = env.step(actions)
        assert set(before) <= set(obs)  # everyone who acted hears back
        assert len(set(rew.values())) == 1  # one shared reward
        for a in obs:
            assert obs[a].shape == (5,) and obs[a].dtype == np.float32 and np.isfinite(obs[a]).all()
            if infos[a]["left_network"]:
                left += 1
                assert term[a] and a not in env.agents
            elif a not in before:
                entered += 1
                assert not term[a]
        seen |= set(env.agents)
        assert set(env.agents) <= set(env.possible_agents)
    assert left > 0 and entered > 0
    assert all(trunc[a] or term[a] for a in obs)  # the horizon ends every remaining agent
    assert seen <= set(possible_av_ids(get_scenario("merge0", horizon=200)))
    # Seeds: reset() advances one by one from cfg.seed; reset(seed) fixes it.
    env.reset(seed=11)
    assert env.sim.seed == 11
    env.reset()
    assert env.sim.seed == 12


def test_poisson_inflows_are_refused_with_the_reason():
    from merge_scenario import ScenarioError

    with pytest.raises(ScenarioError, match="inflow_process: the PettingZoo environment names its possible agents"):
        possible_av_ids(get_scenario("merge0", inflow_process="poisson"))
