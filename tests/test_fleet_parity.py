"""The ROS fleet against the in-process fleet, episode by episode, with the bundled default policy:
every EpisodeMetrics measure equal to the last bit in lockstep (docs/fleet.md, "Parity").

Each case runs `avfleet run --episodes N` and replays every episode's seed in-process
(`fleet_control.decentralised.run_episode`, what `avfleet eval` does) with the run's scenario,
pool and comms. N is 1 here (full 750-step merge2 episodes); the documented 30-episode checks are

    AVFLEET_PARITY_EPISODES=30 .venv/bin/pytest -q tests/test_fleet_parity.py
"""

from __future__ import annotations

import os

import pytest
from fleet_util import run_fleet

from merge_scenario.metrics import METRIC_KEYS

pytestmark = [pytest.mark.ros, pytest.mark.slow]

EPISODES = int(os.environ.get("AVFLEET_PARITY_EPISODES", "1"))


def inprocess_replay(res: dict, comm) -> list[dict]:
    """Every episode of a fleet run, run again in this process with the same policy, pool and comms."""
    from fleet_control.decentralised import run_episode
    from fleet_launch.drivers import load_policy
    from fleet_launch.fleet_options import DEFAULT_POLICY
    from merge_scenario import MergeSimulation, ScenarioConfig

    policy = load_policy(str(DEFAULT_POLICY))
    assert policy.policy_hash == res["policy_hash"]
    sim = MergeSimulation(ScenarioConfig.from_dict(res["config"]))
    try:
        return [run_episode(sim, policy, pool=res["pool"], comm=comm, seed=ep["seed"], episode=ep["episode"])
                for ep in res["episodes"]]
    finally:
        sim.close()


CASES = {
    "processes": (("--pool", "20", "--seed", "100"), {}),
    "threads": (("--pool", "20", "--seed", "100", "--mode", "threads"), {}),
    "pool8": (("--pool", "8", "--seed", "300"), {}),
    "loss0.5-range200": (("--pool", "20", "--seed", "200", "--loss", "0.5", "--comm-range", "200"),
                         {"loss": 0.5, "range_m": 200.0}),
    "loss0.2": (("--pool", "20", "--seed", "400", "--loss", "0.2"), {"loss": 0.2}),
}
# The suite runs three of the five (threads mode and a loss are also checked on shorter episodes in
# test_fleet.py); the documented full check (AVFLEET_PARITY_EPISODES set) runs every case.
RUN = list(CASES) if os.environ.get("AVFLEET_PARITY_EPISODES") else ["processes", "pool8", "loss0.5-range200"]


@pytest.mark.parametrize("options, comm", [CASES[k] for k in RUN], ids=RUN)
def test_every_episode_of_a_lockstep_fleet_equals_the_inprocess_fleet(ros_env, tmp_path, options, comm):
    from fleet_control.comms import CommConfig

    # The lockstep deadline and the controllers' gather timeout far above any step's time, as liveness
    # bounds: on a loaded machine a command or a neighbour's message arrives late, never missing, so
    # the comparison does not depend on the machine's speed.
    res = run_fleet(ros_env, tmp_path / "run", "--scenario", "merge2", "--episodes", str(EPISODES), *options,
                    "--deadline", "30", "--gather-timeout", "10", timeout=300 + 240 * EPISODES)
    config = CommConfig(**comm)
    assert res["sync"] == "lockstep" and res["comm"] == config.describe()
    differ = [(ep["episode"], k, ep[k], ref[k]) for ep, ref in zip(res["episodes"], inprocess_replay(res, config))
              for k in METRIC_KEYS if ep[k] != ref[k]]
    assert not differ, f"{len(differ)} measures differ (episode, measure, fleet, in-process): {differ[:10]}"
    assert len(res["episodes"]) == EPISODES and res["commands_missing"] == 0
