"""`avfleet eval` evaluates an attention policy as the fleet runs it, or batched; options are checked."""

import json

import pytest
from fleet_util import avfleet, make_policy


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    return make_policy(tmp_path_factory.mktemp("policy") / "p")


def _eval(tmp_path, policy, *extra):
    out = tmp_path / f"eval{len(list(tmp_path.iterdir()))}.json"
    r = avfleet({}, "eval", "--scenario", "merge2", "--policy", str(policy), "--horizon", "60", "--seed", "4",
                "--no-progress", "--json", str(out), *extra)
    return r, (json.loads(out.read_text()) if r.returncode == 0 else None)


def test_decentralised_and_batched_agree(tmp_path, policy_dir):
    _, dec = _eval(tmp_path, policy_dir)
    _, bat = _eval(tmp_path, policy_dir, "--batched")
    assert (dec["evaluation"], bat["evaluation"]) == ("decentralised", "batched")
    assert dec["pool"] == 20 and "Bernoulli loss 0" in dec["comm"]
    # The same network, computed per vehicle or in one batch: float32 rounding apart, the same traffic.
    assert dec["mean_speed"] == pytest.approx(bat["mean_speed"], rel=0.01)


def test_loss_changes_what_the_fleet_hears(tmp_path, policy_dir):
    _, full = _eval(tmp_path, policy_dir)
    _, deaf = _eval(tmp_path, policy_dir, "--loss", "1")
    assert full["episodes"][0]["delivered_ratio"] == 1.0 and deaf["episodes"][0]["delivered_ratio"] == 0.0
    assert full["mean_speed"] != deaf["mean_speed"]


def test_comm_options_need_the_decentralised_evaluation(tmp_path, policy_dir):
    r, _ = _eval(tmp_path, policy_dir, "--batched", "--loss", "0.5")
    assert r.returncode == 2 and "need the decentralised evaluation" in r.stderr
    r, _ = _eval(tmp_path, policy_dir, "--comm", "model=bogus")
    assert r.returncode == 2 and "model must be one of" in r.stderr
