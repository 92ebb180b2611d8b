"""`avfleet compare`'s statistics: which groups it compares, its Welch's t, and `--with`'s refusals."""

from __future__ import annotations

import json
import math

import pytest

from experiments import comparison
from fleet_launch.commandline import CommandError


def rows(speeds, scenario="merge2"):
    return [{"mean_speed": v, "return": 30 * v, "outflow_veh_per_hour": 1500.0 + i, "system_mean_speed": v / 2,
             "insertion_backlog": 60 - i, "scenario": scenario} for i, v in enumerate(speeds)]


def welch_t(a, b):
    def var(x):
        m = sum(x) / len(x)
        return sum((v - m) ** 2 for v in x) / (len(x) - 1)
    return (sum(a) / len(a) - sum(b) / len(b)) / math.sqrt(var(a) / len(a) + var(b) / len(b))


def test_attention_is_compared_with_the_mlp_of_its_own_training_scenario_only():
    att, mlp = [17.0, 18.0, 17.5], [16.0, 16.5, 16.8, 15.5]
    table = {("merge2_attention", "merge2"): rows(att), ("merge2_mlp", "merge2"): rows(mlp),
             # one seed cannot be tested, and merge0's attention has no MLP to be compared with
             ("merge2_attention", "merge0"): rows([9.0], "merge0"), ("merge2_mlp", "merge0"): rows([8.0], "merge0"),
             ("merge0_attention", "merge0"): rows([15.0, 14.0], "merge0")}
    groups = ["merge0_attention", "merge2_attention", "merge2_mlp"]
    results = {}
    lines = comparison.comparison_lines(table, groups, ["merge0", "merge2"], results)
    tests = results["comparisons"]
    assert [(t["attention"], t["mlp"], t["scenario"]) for t in tests] == [("merge2_attention", "merge2_mlp", "merge2")] * 5
    assert [t["measure"] for t in tests] == ["outflow_veh_per_hour", "system_mean_speed", "insertion_backlog",
                                             "mean_speed", "return"]
    speed = tests[3]
    assert speed["seeds"] == [3, 4]
    assert speed["t"] == pytest.approx(welch_t(att, mlp))  # 3.20 by hand: attention ahead
    assert speed["t"] > 0 and 0 < speed["welch_p"] < 0.05
    assert tests[4]["t"] == pytest.approx(speed["t"])  # return is 30x the speed here: same t
    assert tests[1]["t"] == pytest.approx(speed["t"])  # and the system speed half of it
    # every attention seed beats every MLP seed (no ties): the exact two-sided rank p is 2 / C(7, 3)
    assert speed["mann_whitney_p"] == pytest.approx(2 / math.comb(7, 3))
    assert sum(line.startswith("| merge2 | merge2 |") for line in lines) == 5


def test_nothing_to_compare_gives_no_lines():
    results = {}
    assert comparison.comparison_lines({("merge2_mlp", "merge2"): rows([1.0, 2.0])}, ["merge2_mlp"], ["merge2"],
                                       results) == []
    assert results["comparisons"] == []


@pytest.mark.parametrize("key, value", [("seed", 2000), ("episodes", 3), ("idm", {"merge2": {"mean_speed": 8.1}})])
def test_with_refuses_an_earlier_evaluation_that_measured_something_else(tmp_path, key, value):
    now = {"seed": 1000, "episodes": 5, "idm": {"merge2": {"mean_speed": 8.0}}}
    earlier = tmp_path / "earlier.json"
    earlier.write_text(json.dumps({**now, key: value, "policies": [{"group": "merge2_mlp"}]}))
    with pytest.raises(CommandError, match=f"not comparable: its {key}"):
        comparison.earlier_policies(earlier, now)
    earlier.write_text(json.dumps({**now, "policies": [{"group": "merge2_mlp"}]}))
    assert comparison.earlier_policies(earlier, now) == [{"group": "merge2_mlp"}]


def test_compare_evaluates_run_folders_against_idm_on_the_same_seeds(tmp_path):
    import os

    from fleet_util import avfleet, make_policy

    runs = tmp_path / "runs"
    for seed in (0, 1):
        make_policy(runs / f"merge2_attention_s{seed}" / "policy", seed=seed)
    (runs / "notes").mkdir()  # not a run folder: ignored
    out = tmp_path / "table"
    r = avfleet(dict(os.environ), "compare", "--runs", str(runs), "--groups", "merge2_attention",
                "--scenarios", "merge2", "--seed", "7", "--episodes", "1", "--out", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr
    res = json.loads(out.with_suffix(".json").read_text())
    assert [(p["group"], p["train_seed"], p["scenario"]) for p in res["policies"]] == [
        ("merge2_attention", 0, "merge2"), ("merge2_attention", 1, "merge2")]
    # The IDM row is the baseline command's own result on the same seed.
    base = avfleet(dict(os.environ), "baseline", "--scenario", "merge2", "--seed", "7", "--json",
                   str(tmp_path / "b.json"), "--no-progress")
    assert base.returncode == 0
    assert res["idm"]["merge2"]["system_mean_speed"] == json.loads((tmp_path / "b.json").read_text())["system_mean_speed"]
    md = out.with_suffix(".md").read_text()
    assert "| merge2 / attention | merge2 | 2 |" in md and "(1.00x)" in md  # IDM's own ratio
    missing = avfleet(dict(os.environ), "compare", "--runs", str(tmp_path / "nope"), "--out", str(out))
    assert missing.returncode == 2 and "no such folder" in missing.stderr
