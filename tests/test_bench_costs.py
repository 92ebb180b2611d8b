"""`avfleet bench`'s cost sections, asked for by name (--sections overhead,flood,fault,record,swap):
the figures each derives, its part of the report, its targets, its load note, and bad input.
(Speeds themselves are never asserted: they are the benchmark's output, not a test's.)"""

from __future__ import annotations

import json
import subprocess

import pytest
from fleet_util import AVFLEET

from avfleet import bench
from benchmarks import fault_cost, results, scenario_overhead, swap_cost
from fleet_contract import topics


def _bench(*args: str, env: dict | None = None, timeout: float = 900, cwd=None) -> subprocess.CompletedProcess:
    # --settle 0: beside other tests the load average stays above the cores, and each section would
    # wait its 120 s for it to fall (what these tests check holds on a loaded machine too)
    return subprocess.run([str(AVFLEET), "bench", "--settle", "0", *args], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=cwd)


def test_the_cost_sections_are_not_in_the_default_run():
    assert set(bench.DEFAULT_SECTIONS).isdisjoint(results.COST_SECTIONS)
    assert set(results.COST_SECTIONS) <= set(bench.SECTIONS)


@pytest.mark.parametrize("args, message", [
    (["--sections", "overhead,flod"], "--sections: unknown flod"),
    (["--sections", "swap", "--swap-policy", "/nowhere/ckpt"], "/nowhere/ckpt"),
])
def test_bad_options_are_refused_before_anything_runs(args, message, tmp_path):
    r = _bench(*args, "--out", str(tmp_path / "B.md"), timeout=120, cwd=tmp_path)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "B.md").exists()


def test_swap_times_are_read_from_the_bridges_step_timing():
    # Two episodes; the swap was asked during episode 1's step 3 and drove from its step 4.
    bridge = {"step_timing": [[0, 0, 100.0, 5.0], [0, 1, 101.0, 6.0], [1, 3, 110.0, 40.0], [1, 4, 110.5, 7.0]],
              "swaps": [{"requested_wall": 110.2, "during_step": 3, "at_step": 4, "load_ms": 30.0, "success": True}]}
    res = swap_cost.measured(bridge, [(109.9, 0)])
    (row,) = res["swaps"]
    assert row["ok"] and row["swap_step_collect_ms"] == 40.0 and row["load_ms"] == 30.0
    assert row["from_call_ms"] == pytest.approx(600.0) and row["from_bridge_ms"] == pytest.approx(300.0)
    assert res["normal_collect_median_ms"] == 6.0 and res["slowest_step_ms"] == 40.0


def test_cost_targets_are_judged_from_the_figures():
    res = {"overhead": {"contexts": {"merge0": {"command_all": False, "ratio": {"wall_median": 1.2}},
                                     "merge2": {"command_all": False, "ratio": {"wall_median": 1.6}},
                                     "merge2, every AV commanded": {"command_all": True,
                                                                    "ratio": {"wall_median": 1.9}}}},
           "fault": {"ratio": 1.3},
           "swap": {"slowest_step_ms": 510.0, "deadline_ms": 500.0, "swaps": [{"ok": True}]}}
    met = {t: ok for t, _, ok in results.targets(res)}
    assert met == {
        f"MergeSimulation at most {scenario_overhead.TARGET_RATIO}x raw SUMO's time (merge0)": True,
        f"MergeSimulation at most {scenario_overhead.TARGET_RATIO}x raw SUMO's time (merge2)": False,
        f"an episode with a controller killed at most {fault_cost.TARGET_RATIO}x a clean one": True,
        "no step slower than the lockstep deadline while a swap loads": False}


@pytest.mark.slow
@pytest.mark.ros
def test_the_overhead_and_flood_sections_write_their_figures(tmp_path, ros_env):
    md, js = tmp_path / "B.md", tmp_path / "b.json"
    r = _bench("--quick", "--sections", "overhead,flood", "--out", str(md), "--json", str(js), env=ros_env)
    assert r.returncode == 0, r.stderr
    res = json.loads(js.read_text())
    contexts = res["overhead"]["contexts"]
    assert list(contexts) == [*scenario_overhead.CONTEXTS, "merge2, every AV commanded"]
    for c in contexts.values():
        assert c["ratio"]["wall_median"] == pytest.approx(c["sim"]["wall_s"]["median"] / c["raw"]["wall_s"]["median"])
    assert res["overhead"]["repeats"] == 2 and len(res["overhead"]["calls_us"]) == 7
    flood = res["flood"]
    assert flood["count"] == bench.FLOOD_MESSAGES == topics.READER_DEPTH and len(flood["us_per_message"]) == 9
    text = md.read_text()
    for section in ("## MergeSimulation against raw SUMO", "## What a flood costs a receiver"):
        assert section in text
    assert f"| merge2 | {contexts['merge2']['mean_avs']:.1f} |" in text
    assert res["load"]["overhead"]["cores"] >= 1 and res["load"]["flood"]["cores"] >= 1
    assert len([t for t in res["targets"] if t[0].startswith("MergeSimulation")]) == 3


@pytest.mark.slow
@pytest.mark.ros
def test_the_fault_record_and_swap_sections_act_on_real_fleets(tmp_path, ros_env):
    md, js = tmp_path / "B.md", tmp_path / "b.json"
    # a pool of 4: every section's fleets are real, at a fifth of the default's processes
    r = _bench("--quick", "--sections", "fault,record,swap", "--pool", "4", "--out", str(md), "--json", str(js),
               env=ros_env, timeout=1500)
    assert r.returncode == 0, r.stderr
    res = json.loads(js.read_text())
    fault = res["fault"]
    assert len(fault["runs"]["clean"]) == len(fault["runs"]["killed"]) == 1  # --quick: one of each
    (killed,) = fault["runs"]["killed"]
    assert killed["restarts"] == 1 and killed["steps_out"] is not None
    assert fault["ratio"] == pytest.approx(fault["killed_wall_s"] / fault["clean_wall_s"])
    record = res["record"]
    assert record["median"]["record"]["bag_mb"] > 0 and record["median"]["plain"]["bag_mb"] == 0
    swap = res["swap"]
    assert len(swap["swaps"]) == swap_cost.SWAPS and all(s["ok"] for s in swap["swaps"])
    text = md.read_text()
    for section in ("## A controller killed mid-episode", "## Recording a bag", "## Live policy swaps"):
        assert section in text
