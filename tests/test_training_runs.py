"""The PPO trainer's runs: reproducible, resumed (after a kill, too), warm-started, learning the toy task;
the merge scenarios, their mixes and the CLI.

The trainer's parts by hand (losses, GAE, batches, rollouts) are in test_training_parts.py."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from fleet_policy import ObservationSpec, PolicyConfig, build_net, load_checkpoint
from training import ppo
from training.envs import EnvSpec
from training.evaluate import evaluate
from training.rollout import Job, numpy_actor, run_episode
from training.toy import FEATURE_NAMES

ROOT = Path(__file__).resolve().parents[1]
AVFLEET = str(Path(sys.executable).with_name("avfleet"))  # the console script (python -m avfleet.cli would
# import avfleet.cli twice, as __main__ and as avfleet.cli, with two CommandError classes)


# -- training runs ---------------------------------------------------------------------------------
def toy_cfg(out, **kw):
    base = dict(scenario="toy", arch="attention", timesteps=960, seed=3, out=str(out), workers=0,
                episodes_per_iter=4, minibatch_steps=64, update_epochs=2, progress=False, checkpoint_every=2,
                threads=1)
    base.update(kw)
    return ppo.PPOConfig(**base)


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_training_is_reproducible_and_writes_everything(tmp_path):
    a = ppo.train(toy_cfg(tmp_path / "a"))
    b = ppo.train(toy_cfg(tmp_path / "b", workers=2))  # worker count does not change the result
    assert a["policy_hash"] == b["policy_hash"]
    assert a["iterations"] == 4 and a["timesteps"] == 960
    out = tmp_path / "a"
    prog = rows(out / "progress.csv")
    assert [int(r["iteration"]) for r in prog] == [1, 2, 3, 4]
    for key in ("episode_return_mean", "mean_speed", "policy_loss", "value_loss", "kl", "entropy", "steps_per_s"):
        assert all(math.isfinite(float(r[key])) for r in prog), key
    assert len(rows(out / "episodes.csv")) == 16
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["iter_00002", "iter_00004"]
    assert list((out / "tb").glob("events.out.tfevents.*"))
    pol = load_checkpoint(out / "policy", expected_spec=FEATURE_NAMES)
    assert pol.policy_hash == a["policy_hash"]
    assert pol.training["scenario"] == "toy" and pol.training["steps"] == 960 and pol.training["seed"] == 3
    assert pol.training["iteration"] == 4
    assert float(pol.net.value_scale) != 1.0  # PopArt statistics travel with the weights
    c = ppo.train(toy_cfg(tmp_path / "c", seed=4))
    assert c["policy_hash"] != a["policy_hash"]


def test_resume_continues_exactly(tmp_path):
    full = ppo.train(toy_cfg(tmp_path / "full"))
    part = tmp_path / "part"
    ppo.train(toy_cfg(part, timesteps=480))  # stops after iteration 2
    with pytest.raises(ppo.TrainingError, match="pass --resume"):
        ppo.train(toy_cfg(part))
    with pytest.raises(ppo.TrainingError, match="lr was 0.0005, now 0.001"):
        ppo.train(toy_cfg(part, resume=True, lr=1e-3))
    res = ppo.train(toy_cfg(part, resume=True))
    assert res["policy_hash"] == full["policy_hash"]
    assert [int(r["iteration"]) for r in rows(part / "progress.csv")] == [1, 2, 3, 4]
    assert [r["return"] for r in rows(part / "episodes.csv")] == [r["return"] for r in rows(tmp_path / "full" / "episodes.csv")]


def test_resume_after_a_kill_mid_write_loses_nothing(tmp_path):
    """What a SIGKILL in the middle of each write leaves: a cut last CSV line, a half-written
    checkpoint folder and trainer state under their temporary names. Resuming ignores them all."""
    full = ppo.train(toy_cfg(tmp_path / "full"))
    part = tmp_path / "part"
    ppo.train(toy_cfg(part, timesteps=480))
    for name in ("progress.csv", "episodes.csv"):
        with open(part / name, "a") as f:
            f.write("1")  # a row cut inside its iteration number (of iteration 1x, say)
    (part / "checkpoints" / ".iter_00004.tmp-abc").mkdir()
    (part / "checkpoints" / ".iter_00004.tmp-abc" / "weights.safetensors").write_bytes(b"half")
    (part / f".{ppo.STATE_FILE}.tmp-999").write_bytes(b"half a state")
    res = ppo.train(toy_cfg(part, resume=True))
    assert res["policy_hash"] == full["policy_hash"]
    same = ("iteration", "timesteps", "episode_return_mean", "policy_loss", "policy_hash")
    assert [[r[k] for k in same] for r in rows(part / "progress.csv")] == \
        [[r[k] for k in same] for r in rows(tmp_path / "full" / "progress.csv")]
    assert [int(r["iteration"]) for r in rows(part / "progress.csv")] == [1, 2, 3, 4]
    assert [r["return"] for r in rows(part / "episodes.csv")] == [r["return"] for r in rows(tmp_path / "full" / "episodes.csv")]
    assert not list(part.glob(".*.tmp-*")) and not list((part / "checkpoints").glob(".*"))


def test_warm_start_begins_from_the_parents_weights_and_records_it(tmp_path):
    parent = ppo.train(toy_cfg(tmp_path / "parent", timesteps=480))
    parent_pol = load_checkpoint(tmp_path / "parent" / "policy")
    child = ppo.train(toy_cfg(tmp_path / "child", timesteps=240, seed=5, init_from=str(tmp_path / "parent" / "policy")))
    fresh = ppo.train(toy_cfg(tmp_path / "fresh", timesteps=240, seed=5))
    pol = load_checkpoint(tmp_path / "child" / "policy")
    assert pol.training["init_from"] == {"path": str(tmp_path / "parent" / "policy"),
                                         "policy_hash": parent["policy_hash"], "scenario": "toy", "steps": 480,
                                         "reward": "demand"}
    assert load_checkpoint(tmp_path / "fresh" / "policy").training["init_from"] is None
    assert child["policy_hash"] != fresh["policy_hash"]
    # one iteration moves the weights a little: the child stays far closer to its parent than a fresh run
    def dist(a, b):
        return sum(float((a[k] - b[k]).abs().sum()) for k in a)
    p, c, f = (x.net.state_dict() for x in (parent_pol, pol, load_checkpoint(tmp_path / "fresh" / "policy")))
    assert dist(p, c) < 0.2 * dist(p, f)
    mlp = tmp_path / "mlp"
    ppo.train(toy_cfg(mlp, arch="mlp", timesteps=240))
    with pytest.raises(ppo.TrainingError, match="--init-from .*differs from this run's"):
        ppo.train(toy_cfg(tmp_path / "bad", init_from=str(mlp / "policy")))
    with pytest.raises(ppo.TrainingError, match="--init-from"):
        ppo.train(toy_cfg(tmp_path / "bad2", init_from=str(tmp_path / "nowhere")))


def test_warm_start_keeps_the_parents_values_until_its_first_update(tmp_path):
    """A warm start carries the parent's PopArt statistics: its first iteration moves them towards
    the new returns with PopArt's output-preserving step, so before its first update the child's
    critic gives the parent's values, in return units, on the same batch."""
    ppo.train(toy_cfg(tmp_path / "parent", timesteps=480))
    parent = load_checkpoint(tmp_path / "parent" / "policy")
    run = ppo.open_run(toy_cfg(tmp_path / "child", timesteps=240, seed=5, init_from=str(tmp_path / "parent" / "policy")))
    try:
        assert float(run.net.value_shift) == float(parent.net.value_shift) != 0.0
        run.iteration = 1  # as train() does, then its steps 1-4
        trajs = ppo.collect(run)
        b, old_v, old_logp, boot = ppo.old_policy_quantities(run, trajs)
        _, ret_t, old_v_norm, _ = ppo.advantages(run, b, trajs, old_v, boot)
        mb = b.minibatch(torch.arange(len(b)))
        with torch.no_grad():
            child = run.net.value(mb["obs"], mb["pos"], mb["mask"])
            want = parent.net.value(mb["obs"], mb["pos"], mb["mask"])
            child_norm = run.net.value(mb["obs"], mb["pos"], mb["mask"], normalised=True)
        # the statistics moved (towards this batch's returns) ...
        assert float(run.net.value_shift) != float(parent.net.value_shift)
        assert float(run.net.value_scale) != float(parent.net.value_scale)
        # ... and the un-normalised values did not: the parent's, to float32 rounding
        torch.testing.assert_close(old_v, want, rtol=0, atol=0)
        torch.testing.assert_close(child, want, rtol=1e-5, atol=1e-4)
        # the value update starts from them: its old values are the network's own normalised outputs
        torch.testing.assert_close(old_v_norm, child_norm, rtol=1e-5, atol=1e-4)
        assert torch.isfinite(ret_t).all()
    finally:
        run.close()


def test_resume_after_kill(tmp_path):
    """SIGKILL the CLI mid-run; --resume completes it with no iteration lost or repeated."""
    out = tmp_path / "killed"
    cmd = [AVFLEET, "train", "--scenario", "toy", "--timesteps", "2400", "--seed", "1", "--threads", "1",
           "--out", str(out), "--workers", "0", "--episodes-per-iter", "4", "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            if (out / ppo.STATE_FILE).exists() and len(rows(out / "progress.csv")) >= 2:
                break
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            time.sleep(0.1)
        else:
            pytest.fail("no finished iteration within 90 s")
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode != 0
    done_before = torch.load(out / ppo.STATE_FILE, weights_only=True)["iteration"]
    res = subprocess.run(cmd + ["--resume"], cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-2000:]
    its = [int(r["iteration"]) for r in rows(out / "progress.csv")]
    assert its == list(range(1, len(its) + 1)) and len(its) == math.ceil(2400 / 240)
    assert done_before >= 1
    assert load_checkpoint(out / "policy").training["steps"] >= 2400


def test_attention_policy_learns_the_toy_task(tmp_path):
    """A random policy scores ~19 per episode on the toy (99th percentile of single episodes < 32;
    the best constant action ~25); after 8000 steps of PPO the deterministic policy averages > 35
    over 20 held-out episodes."""
    spec = EnvSpec("toy")
    res = ppo.train(ppo.PPOConfig(scenario="toy", arch="attention", timesteps=8000, seed=0, out=str(tmp_path / "learn"),
                                  workers=0, episodes_per_iter=8, minibatch_steps=64, progress=False, threads=1))
    untrained = ppo.Policy.create(PolicyConfig(), ObservationSpec(FEATURE_NAMES), seed=0)
    before = evaluate(untrained, spec, 20, seed=0)["return"]
    after = evaluate(load_checkpoint(res["policy"]), spec, 20, seed=0)["return"]
    first = float(rows(tmp_path / "learn" / "progress.csv")[0]["episode_return_mean"])
    assert before < 30 and first < 30
    assert after > 35, (before, first, after)


def test_mlp_baseline_trains_on_the_toy_task(tmp_path):
    res = ppo.train(ppo.PPOConfig(scenario="toy", arch="mlp", timesteps=8000, seed=0, out=str(tmp_path / "mlp"),
                                  workers=0, episodes_per_iter=8, minibatch_steps=64, progress=False, threads=1))
    pol = load_checkpoint(res["policy"])
    assert pol.arch == "mlp" and pol.config.num_rl == 3
    assert evaluate(pol, EnvSpec("toy"), 20, seed=0)["return"] > 27  # random: ~19 mean


def test_edge_dropout_training_runs(tmp_path):
    res = ppo.train(toy_cfg(tmp_path / "drop", edge_dropout=0.5, timesteps=480))
    assert load_checkpoint(res["policy"]).training["edge_dropout"] == 0.5


# -- the merge scenario and the CLI ----------------------------------------------------------------
def _cli(*args, timeout=300):
    return subprocess.run([AVFLEET, *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def test_train_and_eval_on_merge_via_cli(tmp_path):
    out = tmp_path / "m0"
    r = _cli("train", "--scenario", "merge0", "--arch", "attention", "--timesteps", "100", "--seed", "0",
             "--out", str(out), "--workers", "2", "--horizon", "50", "--episodes-per-iter", "2", "--no-progress",
             "--no-compile")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "policy" in r.stdout
    pol = load_checkpoint(out / "policy")
    assert pol.training["scenario"] == "merge0" and pol.training["scenario_config"]["horizon"] == 50
    # cross-context: the merge0 policy runs on merge2
    js = tmp_path / "eval.json"
    r = _cli("eval", "--scenario", "merge2", "--policy", str(out / "policy"), "--episodes", "2", "--seed", "7",
             "--horizon", "40", "--json", str(js), "--no-progress")
    assert r.returncode == 0, r.stderr[-3000:]
    d = json.loads(js.read_text())
    for key in ("scenario", "controller", "episodes", "mean_speed", "outflow_veh_per_hour", "return", "policy_hash"):
        assert key in d
    assert d["scenario"] == "merge2" and d["controller"] == "attention" and d["policy_hash"] == pol.policy_hash
    assert [e["seed"] for e in d["episodes"]] == [7, 8]
    for e in d["episodes"]:
        for key in ("seed", "mean_speed", "outflow_veh_per_hour", "return", "collisions", "max_avs"):
            assert key in e
    # deterministic: the same command gives the same numbers
    r2 = _cli("eval", "--scenario", "merge2", "--policy", str(out / "policy"), "--episodes", "2", "--seed", "7",
              "--horizon", "40", "--json", str(tmp_path / "eval2.json"), "--no-progress")
    assert r2.returncode == 0
    assert json.loads((tmp_path / "eval2.json").read_text())["episodes"][0]["mean_speed"] == d["episodes"][0]["mean_speed"]


def test_a_mix_of_scenarios_runs_each_episode_exactly_as_its_own_scenario():
    from merge_scenario import ScenarioError

    net = build_net(PolicyConfig(arch="attention"), ObservationSpec(EnvSpec("merge0").feature_names())).eval()
    mix, alone = EnvSpec("merge0+merge2", {"horizon": 30}), {n: EnvSpec(n, {"horizon": 30}) for n in ("merge0", "merge2")}
    assert mix.contexts == ("merge0", "merge2") and mix.num_rl() == 17 and mix.horizon() == 30
    assert [c["name"] for c in mix.describe()["contexts"]] == ["merge0", "merge2"]
    env = mix.make()
    try:
        trajs = [run_episode(env, numpy_actor(net), Job(k, seed, 3), (-1.5, 1.5)) for k, seed in enumerate((8, 5, 6))]
        assert env.sim.cfg.name == "merge0"  # seed 6 % 2: the first context
    finally:
        env.close()
    for seed, traj in zip((8, 5, 6), trajs):
        single = alone[("merge0", "merge2")[seed % 2]].make()
        try:
            ref = run_episode(single, numpy_actor(net), Job(0, seed, 3), (-1.5, 1.5))
        finally:
            single.close()
        for f in ("counts", "obs", "actions", "rewards"):
            assert np.array_equal(getattr(traj, f), getattr(ref, f)), (seed, f)
        assert traj.metrics == ref.metrics
    for bad, what in (("merge0+merge0", "distinct"), ("merge0+toy", "distinct"), ("merge0+merge9", "unknown")):
        with pytest.raises(ScenarioError, match=what):
            EnvSpec(bad).describe()
    with pytest.raises(ValueError, match="no SUMO output"):
        mix.make(sumo_output="/tmp/x")


def test_a_mix_trains_attention_and_refuses_the_mlp(tmp_path):
    out = tmp_path / "mix"
    r = _cli("train", "--scenario", "merge0+merge1", "--timesteps", "80", "--seed", "0", "--out", str(out),
             "--workers", "2", "--horizon", "20", "--episodes-per-iter", "4", "--no-progress", "--no-compile")
    assert r.returncode == 0, r.stderr[-3000:]
    pol = load_checkpoint(out / "policy")
    assert pol.training["scenario"] == "merge0+merge1"
    assert [c["name"] for c in pol.training["scenario_config"]["contexts"]] == ["merge0", "merge1"]
    episodes = list(csv.DictReader((out / "episodes.csv").open()))
    assert len(episodes) == 4
    r = _cli("train", "--scenario", "merge0+merge1", "--arch", "mlp", "--timesteps", "10", "--out", str(tmp_path / "m"))
    assert r.returncode == 2 and "use attention" in r.stderr


def test_cli_user_errors(tmp_path):
    r = _cli("eval", "--scenario", "merge0", "--policy", str(tmp_path / "missing"))
    assert r.returncode == 2 and "no such checkpoint" in r.stderr
    r = _cli("train", "--scenario", "merge9", "--timesteps", "10", "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "unknown scenario" in r.stderr
    r = _cli("train", "--scenario", "toy", "--timesteps", "10", "--out", str(tmp_path / "x"), "--edge-dropout", "1.5")
    assert r.returncode == 2 and "--edge-dropout" in r.stderr
    out = tmp_path / "done"
    assert _cli("train", "--scenario", "toy", "--timesteps", "60", "--out", str(out), "--workers", "0",
                "--episodes-per-iter", "1", "--no-progress").returncode == 0
    r = _cli("train", "--scenario", "toy", "--timesteps", "60", "--out", str(out), "--workers", "0", "--no-progress")
    assert r.returncode == 2 and "--resume" in r.stderr
