"""The metrics that count the whole traffic demand, and the reward that does.

By hand: the accumulator's formulas on a made-up episode, and the demand of a real episode from
the flows' rates. Against SUMO: `avfleet baseline` and `avfleet eval` of a trained policy with
``--sumo-output``, every metric recomputed from SUMO's own summary and tripinfo files. And the
metering exploit itself: AVs that crawl on the entrance edge look better than IDM to Flow's
metric and reward, and worse to the ones that count the vehicles waiting to enter.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest

from merge_scenario import MergeSimulation, get_scenario, outputs
from merge_scenario.metrics import MetricsAccumulator
from merge_scenario.reward import system_speed_term

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
POLICY = os.path.join(REPO, "checkpoints", "merge2_attention")


def test_accumulator_formulas_by_hand():
    m = MetricsAccumulator()
    # (speed sum, in the network, waiting, AVs, controlled, on IDM, reward) of three control steps
    m.record_step(30.0, 3, 0, 1, 1, 0, 0.5)
    m.record_step(20.0, 4, 2, 1, 0, 1, 0.25)
    m.record_step(12.0, 2, 4, 0, 0, 0, 0.0)
    m.departures, m.arrivals = 6, 4
    got = m.finish("hand", 0, control_dt=2.0, total_delay_s=100.0, terminated=False, truncated=True)
    assert got.mean_speed == pytest.approx(62 / 9)              # sum of speeds / 9 vehicle-steps
    assert got.system_mean_speed == pytest.approx(62 / 15)      # and the 6 waiting-steps at 0 m/s
    assert got.mean_waiting == pytest.approx(2.0)               # (0 + 2 + 4) / 3
    assert got.insertion_backlog == 4 and got.vehicles_scheduled == 10
    assert got.total_time_spent_veh_h == pytest.approx(15 * 2.0 / 3600)
    assert got.mean_delay_s == pytest.approx(10.0)              # 100 s over 10 scheduled vehicles
    assert got.outflow_veh_per_hour == pytest.approx(4 / 6.0 * 3600)
    assert got.episode_return == pytest.approx(0.75)


def test_demand_reward_speed_term_by_hand():
    assert system_speed_term(60.0, 3, 20.0) == pytest.approx(1.0)
    assert system_speed_term(60.0, 6, 20.0) == pytest.approx(0.5)  # three more waiting halve it
    assert system_speed_term(0.0, 0, 20.0) == 0.0


def _episode(cfg, policy=None, seed=0):
    with MergeSimulation(cfg) as sim:
        m = sim.run_episode(policy, seed)
        return m, len(sim._S.getPendingVehicles())


@pytest.mark.parametrize("horizon", [100, 301])
def test_demand_is_what_the_flows_scheduled(horizon):
    """Flows insert one vehicle every 3600/rate s from t = 1 s; SUMO's last step of an episode of
    T s starts at T - 0.5 s. Plus the 5 initial vehicles."""
    cfg = get_scenario("merge2", horizon=horizon)
    m, pending = _episode(cfg, seed=1)
    emitted = lambda rate: math.floor((horizon - 0.5 - 1) * rate / 3600) + 1  # noqa: E731
    hand = 5 + emitted(cfg.human_highway_inflow) + emitted(cfg.av_inflow) + emitted(cfg.ramp_inflow)
    assert m.vehicles_scheduled == hand
    assert m.departures + m.insertion_backlog == hand
    assert m.insertion_backlog == pending > 0


def _crawl_at_entrance(speed):
    """Every AV on the entrance edge holds `speed`; everywhere else IDM drives it."""
    def policy(s):
        return {vid: max(-1.5, min(1.5, speed - o.speed)) for vid, o in s.observations().items()
                if o.edge == "inflow_highway"}
    return policy


def test_crawling_at_the_entrance_games_flow_metric_and_reward_not_the_demand_ones():
    results = {reward: {name: _episode(get_scenario("merge2", reward=reward), pol)[0]
                        for name, pol in (("idm", None), ("crawl", _crawl_at_entrance(5.0)))}
               for reward in ("flow", "demand")}
    idm, crawl = results["flow"]["idm"], results["flow"]["crawl"]
    # Flow's view: faster and more rewarded than IDM...
    assert crawl.mean_speed > 1.5 * idm.mean_speed
    assert crawl.episode_return > idm.episode_return
    # ...while it serves less of the demand, keeps twice the queue and slows the traffic as a whole.
    assert crawl.outflow_veh_per_hour < idm.outflow_veh_per_hour
    assert crawl.insertion_backlog > 2 * idm.insertion_backlog
    assert crawl.system_mean_speed < 0.7 * idm.system_mean_speed
    assert crawl.mean_delay_s > idm.mean_delay_s
    assert crawl.total_time_spent_veh_h > idm.total_time_spent_veh_h
    # The demand reward ranks the two as the demand-counting metrics do.
    assert results["demand"]["crawl"].episode_return < results["demand"]["idm"].episode_return
    # the traffic is the same under both rewards: only the reward differs
    assert results["demand"]["crawl"].mean_speed == crawl.mean_speed


def _avfleet(*args):
    env = dict(os.environ)
    proc = subprocess.run([sys.executable, "-c", "import sys; from avfleet.cli import main; sys.exit(main())",
                           *args], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


@pytest.mark.slow
@pytest.mark.parametrize("command", [("baseline",), ("eval", "--policy", POLICY)], ids=["idm", "policy"])
def test_metrics_agree_with_sumo_summary_and_tripinfo(tmp_path, command):
    out = tmp_path / "sumo"
    _avfleet(*command, "--scenario", "merge2", "--seed", "5000", "--episodes", "2", "--sumo-output", str(out),
             "--json", str(tmp_path / "r.json"), "--no-progress")
    res = json.loads((tmp_path / "r.json").read_text())
    cfg = get_scenario("merge2")
    for i, ep in enumerate(res["episodes"]):
        d = out / outputs.EPISODE_DIR.format(index=i, seed=ep["seed"])
        rows = outputs.read_summary(d / outputs.SUMMARY_FILE)
        sumo = outputs.summary_metrics(rows, cfg.sim_step, every=cfg.control_dt, until=cfg.episode_seconds)
        assert sumo.rows == ep["steps"] == cfg.horizon
        assert ep["mean_waiting"] > 10  # demand exceeds capacity: the check is not vacuous
        assert ep["system_mean_speed"] == pytest.approx(sumo.system_mean_speed, rel=5e-3)
        assert ep["mean_waiting"] == pytest.approx(sumo.mean_waiting, rel=5e-3)
        assert ep["mean_speed"] == pytest.approx(sumo.mean_speed, rel=5e-3)
        last = [r for r in rows if r.time + cfg.sim_step <= cfg.episode_seconds + 1e-9][-1]
        assert ep["insertion_backlog"] == last.waiting
        assert ep["departures"] == last.inserted
        trips, delay = outputs.tripinfo_delay(d / outputs.TRIPINFO_FILE)
        assert trips == ep["vehicles_scheduled"]  # unfinished and undeparted trips included
        assert ep["mean_delay_s"] == pytest.approx(delay / trips, rel=5e-3)
        assert ep["total_time_spent_veh_h"] == pytest.approx(
            sum(r.running + r.waiting for r in rows if abs((r.time + cfg.sim_step) % cfg.control_dt) < 1e-6
                and r.time + cfg.sim_step <= cfg.episode_seconds + 1e-9) * cfg.control_dt / 3600, rel=5e-3)
