"""Random traffic: scenario fields drawn per episode from the episode's seed (merge_scenario.sampling).

On real SUMO: a sampled field is reproduced from the seed (the same value and the same departures),
differs across seeds within its range, runs exactly as the concrete config with the drawn values,
and is recorded in the results of `avfleet baseline`, `eval`, `run` and `train`; bad specs are
refused naming the field.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import libsumo
import pytest

from merge_scenario import MergeSimulation, ScenarioConfig, ScenarioError, get_scenario, network, run_idm
from merge_scenario.metrics import METRIC_KEYS
from merge_scenario.simulation import active_simulation

ROOT = Path(__file__).resolve().parents[1]
AVFLEET = str(Path(sys.executable).with_name("avfleet"))

RANDOM = {"av_share": "uniform:0.1:0.4", "highway_inflow": "uniform:1700:2300", "ramp_inflow": "uniform:85:115",
          "inflow_process": "choice:periodic|poisson"}


@pytest.fixture(autouse=True)
def cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("AVFLEET_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "avfleet-cache"))
    stale = active_simulation()
    if stale is not None:
        stale.close()


def cli(*args, timeout=300, env=None):
    return subprocess.run([AVFLEET, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                          env=env, stdin=subprocess.DEVNULL)


# ----------------------------------------------------------------------------- the config

def test_a_spec_is_kept_and_each_seed_draws_its_values():
    cfg = get_scenario("merge2", **RANDOM)
    assert cfg.av_share == "uniform:0.1:0.4" and cfg.highway_inflow == "uniform:1700.0:2300.0"
    assert cfg.sampled_fields == ("highway_inflow", "av_share", "ramp_inflow", "inflow_process")
    assert ScenarioConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg  # the spec round-trips
    assert hash(ScenarioConfig.from_dict(cfg.to_dict())) == hash(cfg)
    draws = [cfg.draw(seed) for seed in range(200)]
    assert cfg.draw(7) == draws[7]  # a function of the seed
    for key, (lo, hi) in (("av_share", (0.1, 0.4)), ("highway_inflow", (1700, 2300)), ("ramp_inflow", (85, 115))):
        values = [d[key] for d in draws]
        assert all(lo <= v <= hi for v in values) and len(set(values)) > 190, key
        assert min(values) < lo + 0.1 * (hi - lo) and max(values) > hi - 0.1 * (hi - lo), key  # spread over it
        assert all(v == round(v, 6) for v in values), key  # the value recorded is the value used
    assert {d["inflow_process"] for d in draws} == {"periodic", "poisson"}
    # A field's draw does not depend on which other fields are sampled.
    alone = get_scenario("merge2", av_share="uniform:0.1:0.4")
    assert [alone.draw(s) for s in range(20)] == [{"av_share": d["av_share"]} for d in draws[:20]]
    # The episode's concrete config: the draw and the seed, every other field the scenario's.
    ep = cfg.for_episode(7)
    assert ep.sampled_fields == () and ep.seed == 7 and ep.num_rl == 17 and ep.name == "merge2"
    assert {k: getattr(ep, k) for k in draws[7]} == draws[7]
    assert get_scenario("merge2").draw(7) == {} and get_scenario("merge2").for_episode(7).seed == 7
    # choice over numbers; a one-value spec is that value on every seed
    shares = get_scenario("merge2", av_share="choice:0.1|0.2|0.333|0.4")
    assert {shares.draw(s)["av_share"] for s in range(100)} == {0.1, 0.2, 0.333, 0.4}
    assert {get_scenario("merge2", av_share="uniform:0.25:0.25").draw(s)["av_share"] for s in range(5)} == {0.25}
    assert get_scenario("merge2", av_share="uniform:0.1:0.4", horizon=50.0).horizon == 50  # still normalised


@pytest.mark.parametrize("field,value,says", [
    ("av_share", "uniform:0.4:0.1", "LO 0.4 is above HI 0.1"),
    ("av_share", "uniform:0.1:1.4", "draws outside the field's range: must be in [0, 1], got 1.4"),
    ("av_share", "choice:0.2|-0.1", "draws outside the field's range: must be in [0, 1], got -0.1"),
    ("highway_inflow", "uniform:-100:2000", "must be in [0, 10000] veh/h, got -100.0"),
    ("ramp_inflow", "uniform:50:20000", "must be in [0, 10000] veh/h"),
    ("av_share", "normal:0.2:0.05", "unknown distribution 'normal'"),
    ("av_share", "uniform:0.1", "uniform takes two numbers"),
    ("av_share", "uniform:a:0.3", "'a' is not a number"),
    ("av_share", "uniform:0.1:inf", "is not finite"),
    ("av_share", "choice:", "choice takes one or more options"),
    ("inflow_process", "uniform:0:1", "uniform draws numbers"),
    ("inflow_process", "choice:poisson|bursty", "'bursty' not among periodic, poisson"),
    ("horizon", "uniform:100:200", "cannot be drawn per episode"),
    ("pre_merge_length", "choice:300|500", "cannot be drawn per episode"),
])
def test_a_bad_spec_is_refused_naming_the_field(field, value, says):
    with pytest.raises(ScenarioError) as err:
        get_scenario("merge2", **{field: value})
    assert err.value.field == field and str(err.value).startswith(f"{field}: ")
    assert says in str(err.value)


def test_a_bad_spec_on_the_command_line_is_one_line_naming_the_field():
    r = cli("baseline", "--scenario", "merge2", "--set", "av_share=uniform:0.4:0.1", "--no-progress")
    assert r.returncode == 2 and "av_share: 'uniform:0.4:0.1': LO 0.4 is above HI 0.1" in r.stderr
    assert "Traceback" not in r.stderr
    r = cli("train", "--scenario", "merge2", "--timesteps", "10", "--out", "/nonexistent/x",
            "--set", "av_share=beta:1:2")
    assert r.returncode == 2 and "av_share: unknown distribution 'beta'" in r.stderr


def test_cache_keys_of_a_sampled_config_are_its_own_seeds_draw():
    cfg = get_scenario("merge2", av_share="uniform:0.1:0.4", seed=3)
    assert network.scenario_files(cfg).directory == network.scenario_files(cfg.for_episode(3)).directory
    assert network.network_key(cfg) == network.network_key(get_scenario("merge2"))


# ----------------------------------------------------------------------------- on SUMO

def _episode(sim: MergeSimulation, seed: int, steps: int):
    """The episode's draw, metrics, and every vehicle's departure (id, type, time) in order."""
    sim.reset(seed)
    departures = {}
    for _ in range(steps):
        sim.step()
        for v in sim.vehicle_ids:  # in departure order; none crosses the network within a step
            if v not in departures:
                departures[v] = (libsumo.vehicle.getTypeID(v), libsumo.vehicle.getDeparture(v))
    return sim.scenario_draw, sim.metrics().to_dict(), list(departures.items())


def test_sampled_traffic_is_reproduced_from_the_seed_and_differs_across_seeds(tmp_path):
    cfg = get_scenario("merge2", av_share="uniform:0.1:0.4", highway_inflow="uniform:1700:2300",
                       inflow_process="poisson", horizon=200)
    cache_before = set((tmp_path.parent / "avfleet-cache" / "scenarios").glob("*")) \
        if (tmp_path.parent / "avfleet-cache" / "scenarios").exists() else set()
    with MergeSimulation(cfg) as sim:
        a = _episode(sim, 11, 200)
        b = _episode(sim, 12, 200)
        a2 = _episode(sim, 11, 200)  # after another episode in between
        draw_dir = sim._draw_dir
        assert len(list(draw_dir.glob("*.rou.xml"))) == 1  # only the running episode's routes
    assert not draw_dir.exists()  # close() removes the episodes' route files
    assert a == a2  # the same draw, metrics and departures, to the last vehicle
    assert a[0] == cfg.draw(11) and a[1]["scenario_draw"] == cfg.draw(11)
    assert a[0] != b[0] and a[2] != b[2]  # another seed: other values, other departures
    for draw in (a[0], b[0]):
        assert 0.1 <= draw["av_share"] <= 0.4 and 1700 <= draw["highway_inflow"] <= 2300
    assert len(a[2]) == a[1]["departures"] and sum(t == "rl" for _, (t, _) in a[2]) == a[1]["av_departures"]
    # no cache folder per draw: the episodes ran the cached network with routes of their own
    cache_after = set((Path(os.environ["AVFLEET_CACHE_DIR"]) / "scenarios").glob("*"))
    assert len(cache_after - cache_before) <= 1


def test_a_sampled_episode_is_the_concrete_config_with_its_drawn_values(tmp_path):
    cfg = get_scenario("merge2", **RANDOM, horizon=300)
    seeds = [5000, 5001, 5002]
    sampled = run_idm(cfg, seeds, sumo_output=tmp_path / "sampled")
    for seed, ep in zip(seeds, sampled):
        (concrete,) = run_idm(cfg.for_episode(seed), [seed])
        assert "scenario_draw" not in concrete  # fixed traffic: the results keep the keys they had
        assert ep["scenario_draw"] == cfg.draw(seed)
        assert {k: ep[k] for k in METRIC_KEYS} == {k: concrete[k] for k in METRIC_KEYS}, seed
        # --sumo-output's scenario.json is the episode's concrete config (what `plot` reads back)
        saved = json.loads((tmp_path / "sampled" / f"episode_{seeds.index(seed):03d}_seed_{seed}"
                            / "scenario.json").read_text())
        assert ScenarioConfig.from_dict(saved) == cfg.for_episode(seed)


def test_the_commands_record_each_episodes_draw_and_keep_the_spec(tmp_path):
    sets = ("--set", "av_share=uniform:0.1:0.4", "--set", "inflow_process=poisson")
    r = cli("baseline", "--scenario", "merge2", "--horizon", "60", "--episodes", "3", "--seed", "40",
            *sets, "--json", str(tmp_path / "baseline.json"), "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    base = json.loads((tmp_path / "baseline.json").read_text())
    cfg = get_scenario("merge2", av_share="uniform:0.1:0.4", inflow_process="poisson")
    assert base["config"]["av_share"] == "uniform:0.1:0.4" and base["config"]["inflow_process"] == "poisson"
    assert [e["scenario_draw"] for e in base["episodes"]] == [cfg.draw(s) for s in (40, 41, 42)]
    r = cli("eval", "--scenario", "merge2", "--policy", "checkpoints/merge2_attention", "--horizon", "60",
            "--episodes", "2", "--seed", "40", *sets, "--vs-idm", "--json", str(tmp_path / "eval.json"),
            "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    ev = json.loads((tmp_path / "eval.json").read_text())
    assert ev["config"]["av_share"] == "uniform:0.1:0.4"
    assert [e["scenario_draw"] for e in ev["episodes"]] == [cfg.draw(s) for s in (40, 41)]
    assert ev["x_idm"]["outflow_veh_per_hour"] is not None  # IDM ran on the same draws
    r = cli("scenario", "show", "--scenario", "merge2", *sets, "--seed", "41", "--json", str(tmp_path / "show.json"))
    assert r.returncode == 0, r.stderr[-2000:]
    show = json.loads((tmp_path / "show.json").read_text())
    assert show["derived"]["scenario_draw"] == cfg.draw(41)
    assert show["derived"]["av_inflow_veh_h"] == pytest.approx(2000 * cfg.draw(41)["av_share"])


def test_training_rollouts_draw_from_their_episode_seeds_and_log_the_draws(tmp_path):
    from training import ppo

    out = tmp_path / "train"
    r = cli("train", "--scenario", "merge2", "--timesteps", "60", "--seed", "2", "--out", str(out), "--workers", "0",
            "--horizon", "30", "--episodes-per-iter", "2", "--no-progress", "--no-compile",
            "--set", "av_share=uniform:0.1:0.4", "--set", "ramp_inflow=choice:50|150")
    assert r.returncode == 0, r.stderr[-3000:]
    cfg = get_scenario("merge2", av_share="uniform:0.1:0.4", ramp_inflow="choice:50|150")
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    assert len(rows) == 2
    for row in rows:
        seed = int(row["seed"])
        assert seed == ppo.env_seed(2, int(row["episode"]))
        assert json.loads(row["scenario_draw"]) == cfg.draw(seed)
    assert json.loads((out / "config.json").read_text())["env_overrides"]["av_share"] == "uniform:0.1:0.4"


def test_pettingzoo_names_the_agents_of_the_largest_draw():
    from merge_scenario.pettingzoo_env import MergeParallelEnv, possible_av_ids

    cfg = get_scenario("merge2", av_share="uniform:0.1:0.4", horizon=100)
    assert possible_av_ids(cfg) == possible_av_ids(get_scenario("merge2", av_share=0.4, horizon=100))
    with pytest.raises(ScenarioError, match="inflow_process: .*periodic"):
        possible_av_ids(get_scenario("merge2", inflow_process="choice:periodic|poisson"))
    env = MergeParallelEnv("merge2", horizon=40, av_share="uniform:0.1:0.4")
    try:
        env.reset(seed=9)
        assert env.sim.scenario_draw == cfg.draw(9)
        while env.agents:
            env.step({a: 0.0 for a in env.agents})
        assert env.sim.metrics().to_dict()["scenario_draw"] == cfg.draw(9)
    finally:
        env.close()


@pytest.mark.ros
def test_the_ros_fleet_runs_the_same_draws_as_eval(ros_env, tmp_path):
    from fleet_util import make_policy, run_fleet

    policy = make_policy(tmp_path / "policy")
    sets = ("--set", "av_share=uniform:0.1:0.4", "--set", "inflow_process=poisson")
    res = run_fleet(ros_env, tmp_path / "run", "--scenario", "merge2", "--horizon", "50", "--pool", "8",
                    "--mode", "threads", "--seed", "6", "--policy", str(policy), *sets)
    (ep,) = res["episodes"]
    cfg = get_scenario("merge2", av_share="uniform:0.1:0.4", inflow_process="poisson")
    assert ep["scenario_draw"] == cfg.draw(6)
    r = cli("eval", "--scenario", "merge2", "--policy", str(policy), "--horizon", "50", "--seed", "6", "--pool", "8",
            "--episodes", "1", *sets, "--no-progress", "--json", str(tmp_path / "eval.json"), env=ros_env)
    assert r.returncode == 0, r.stderr[-2000:]
    (ref,) = json.loads((tmp_path / "eval.json").read_text())["episodes"]
    assert ref["scenario_draw"] == ep["scenario_draw"]
    for key in METRIC_KEYS:
        assert ep[key] == ref[key], key
