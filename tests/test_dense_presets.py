"""The dense presets as docs/networks.md ("The dense presets") states them: under IDM on seeds 0-9,
the AVs on the road at once come to 2x, 4x and 8x merge2's (the mean over an episode's control steps,
averaged over the episodes), and each preset's `num_rl` is the most AVs seen at once, as Flow's
NUM_RL is for merge0-2. The table's other columns are `avfleet baseline --scenario S --seed 0
--episodes 10` of each."""

from __future__ import annotations

import statistics

import pytest

from merge_scenario import get_scenario, run_idm
from merge_scenario.config import DENSE_SCENARIOS

# One worker runs both tests: under `make test`'s two workers each would otherwise run the fixture's
# 40 episodes of IDM for itself.
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("dense_presets")]

SEEDS = range(10)
SIZE = {"merge2-x2": 2, "merge2-x4": 4, "merge2-x8": 8}


@pytest.fixture(scope="module")
def avs_on_the_road() -> dict[str, tuple[float, int]]:
    """(mean AVs on the road, most at once) of each scenario under IDM over the seeds."""
    out = {}
    for name in ("merge2", *DENSE_SCENARIOS):
        episodes = run_idm(get_scenario(name), SEEDS)
        out[name] = statistics.mean(e["mean_avs"] for e in episodes), max(e["max_avs"] for e in episodes)
    return out


def test_the_presets_put_2_4_and_8_times_merge2s_avs_on_the_road(avs_on_the_road):
    assert set(SIZE) == set(DENSE_SCENARIOS)
    merge2 = avs_on_the_road["merge2"][0]
    for name, times in SIZE.items():
        assert avs_on_the_road[name][0] / merge2 == pytest.approx(times, rel=0.03), name


def test_num_rl_is_the_most_avs_seen_at_once(avs_on_the_road):
    for name, (_, most) in avs_on_the_road.items():
        assert get_scenario(name).num_rl == most, name
