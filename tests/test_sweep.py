"""`avfleet sweep-loss`: results, plot, Welch tests, resumability, and the ROS path."""

from __future__ import annotations

import csv
import json

import pytest
from fleet_util import avfleet, make_policy

from avfleet.sweep import comm_spec
from fleet_control.comms import parse_comm


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    return make_policy(tmp_path_factory.mktemp("policy") / "p")


@pytest.mark.parametrize("rate", [0.0, 0.2, 0.5, 0.8, 1.0])
def test_gilbert_elliott_spec_has_the_requested_mean_loss_and_burst(rate):
    c = parse_comm(comm_spec("gilbert-elliott", rate, 4.0))
    assert c.mean_loss == pytest.approx(rate)
    if 0 < rate < 1:
        assert c.mean_burst_length == pytest.approx(4.0)
    assert parse_comm(comm_spec("bernoulli", rate, 4.0)).mean_loss == rate


def test_gilbert_elliott_spec_refuses_impossible_bursts():
    with pytest.raises(ValueError, match="shorter bursts"):
        comm_spec("gilbert-elliott", 0.9, 1.0)


def _sweep(env, out, policy, *extra):
    return avfleet(env, "sweep-loss", "--scenario", "merge2", "--policy", str(policy), "--horizon", "40",
                   "--pool", "8", "--out", str(out), *extra, timeout=600)


def test_inprocess_sweep_writes_csv_json_plot_and_resumes(tmp_path, policy_dir):
    out = tmp_path / "sweep"
    r = _sweep({}, out, policy_dir, "--rates", "0,1", "--episodes", "2", "--via", "inprocess")
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((out / "results.json").read_text())
    assert [row["rate"] for row in res["rates"]] == [0.0, 1.0]
    zero, one = res["rates"]
    assert zero["delivered_ratio"] == 1.0 and one["delivered_ratio"] == 0.0
    assert zero["gather_timeouts"] is None  # in-process nobody waits for a message
    assert {"mean_speed", "mean_speed_ci95", "return_ci95", "outflow_veh_per_hour_ci95", "system_mean_speed_ci95",
            "insertion_backlog_ci95"} <= zero.keys()
    assert {(t["rate_a"], t["rate_b"], t["metric"]) for t in res["welch"]} == {
        (0.0, 1.0, k) for k in ("outflow_veh_per_hour", "system_mean_speed", "insertion_backlog", "mean_speed", "return")}
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert [float(row["rate"]) for row in rows] == [0.0, 1.0]
    assert float(rows[0]["mean_speed"]) == pytest.approx(zero["mean_speed"])
    assert (out / "loss_sweep.png").read_bytes()[:4] == b"\x89PNG"

    again = _sweep({}, out, policy_dir, "--rates", "0,0.5,1", "--episodes", "2", "--via", "inprocess")
    assert again.returncode == 0
    assert "resuming, 2 rate(s) already done" in again.stdout
    res2 = json.loads((out / "results.json").read_text())
    assert [row["rate"] for row in res2["rates"]] == [0.0, 0.5, 1.0]
    assert res2["rates"][0] == zero  # the finished rate was kept, not rerun

    other = _sweep({}, out, policy_dir, "--rates", "0", "--episodes", "3", "--via", "inprocess")
    assert other.returncode == 2 and "other settings" in other.stderr


def test_bad_rates_are_refused(tmp_path, policy_dir):
    for rates in ("0,1.5", "a,b", "0.2,0.2"):
        r = _sweep({}, tmp_path / "x", policy_dir, "--rates", rates, "--via", "inprocess")
        assert r.returncode == 2 and "--rates" in r.stderr


@pytest.mark.ros
def test_sweep_through_the_ros_fleet(ros_env, tmp_path, policy_dir):
    out = tmp_path / "sweep"
    r = _sweep(ros_env, out, policy_dir, "--rates", "0,1", "--episodes", "1", "--mode", "threads")
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((out / "results.json").read_text())
    assert res["via"] == "ros"
    assert [row["delivered_ratio"] for row in res["rates"]] == [1.0, 0.0]
    # counted per rate (test_agent_gather checks the count itself); how many depends on the load
    assert all(isinstance(row["gather_timeouts"], int) and row["gather_timeouts"] >= 0 for row in res["rates"])
    assert (out / "rates" / "0.0" / "results.json").exists()
