"""`avfleet plot contexts` (experiments/contexts.py): a run's training episodes by the traffic each ran,
read from committed run folders."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import contexts

REPO = Path(__file__).resolve().parents[1]
AVFLEET = str(Path(sys.executable).with_name("avfleet"))
MIX = REPO / "checkpoints" / "demand" / "mix_attention_s0"  # merge0+merge1+merge2
DRAWN = REPO / "studies" / "ablation" / "logs" / "mixed_arrivals_s0"  # inflow_process drawn per episode


def test_a_mix_episode_is_told_by_the_context_it_ran():
    kinds = [k for _, k, _ in contexts.traffic(MIX)]
    assert set(kinds) == {"merge0", "merge1", "merge2"}
    # the label is checked against the episode itself: merge0 puts 10% AVs on the road, merge2 a third
    with open(MIX / "episodes.csv", newline="") as f:
        max_avs = [int(row["max_avs"]) for row in csv.DictReader(f)]
    most = {k: max(n for n, kk in zip(max_avs, kinds) if kk == k) for k in set(kinds)}
    least = {k: min(n for n, kk in zip(max_avs, kinds) if kk == k) for k in set(kinds)}
    assert most["merge0"] < least["merge2"], (most, least)


def test_drawn_arrivals_are_told_by_the_draw_and_split_about_evenly():
    episodes = contexts.traffic(DRAWN)
    kinds = [k for _, k, _ in episodes]
    assert set(kinds) == {"periodic", "poisson"}
    assert 0.45 < kinds.count("periodic") / len(kinds) < 0.55
    ws = contexts.windows(episodes, 40)
    assert [w[0] for w in ws["poisson"]] == [1, 41, 81, 121]
    assert sum(n for _, n, _ in ws["periodic"]) == kinds.count("periodic")


def test_windows_and_summary_by_hand():
    def ep(iteration, kind, outflow, speed):
        return iteration, kind, {"outflow_veh_per_hour": outflow, "system_mean_speed": speed}

    episodes = [ep(1, "a", 1000, 2), ep(1, "b", 1600, 6), ep(2, "a", 1200, 4), ep(3, "a", 1500, 5), ep(4, "b", 1400, 4)]
    ws = contexts.windows(episodes, 2)
    assert ws["a"] == [(1, 2, {"outflow_veh_per_hour": 1100, "system_mean_speed": 3}),
                       (3, 1, {"outflow_veh_per_hour": 1500, "system_mean_speed": 5})]
    assert ws["b"] == [(1, 1, {"outflow_veh_per_hour": 1600, "system_mean_speed": 6}),
                       (3, 1, {"outflow_veh_per_hour": 1400, "system_mean_speed": 4})]
    rows = {r["traffic"]: r for r in contexts.summary({"run": ws})}
    assert rows["a"]["episodes"] == 3 and rows["a"]["first"]["outflow_veh_per_hour"] == 1100
    assert rows["b"]["last"] == {"iteration": 3, "outflow_veh_per_hour": 1400, "system_mean_speed": 4}


def _plot(*args):
    return subprocess.run([AVFLEET, "plot", "contexts", *args], capture_output=True, text=True, timeout=120)


def test_the_command_writes_the_figure_and_its_summary(tmp_path):
    proc = _plot(str(MIX), str(DRAWN), "--window", "25", "--out", str(tmp_path / "c.png"),
                 "--json", str(tmp_path / "c.json"))
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((tmp_path / "c.json").read_text())
    assert summary["window"] == 25
    assert [(r["run"], r["traffic"]) for r in summary["runs"]] == [
        ("mix_attention_s0", "merge0"), ("mix_attention_s0", "merge1"), ("mix_attention_s0", "merge2"),
        ("mixed_arrivals_s0", "periodic"), ("mixed_arrivals_s0", "poisson")]
    assert "mixed_arrivals_s0" in proc.stdout and "periodic" in proc.stdout


@pytest.mark.parametrize("runs, says", [
    (["/nonexistent/run"], "no config.json or episodes.csv"),
    ([str(REPO / "studies" / "ablation" / "logs" / "base_s0")], "no episodes.csv"),
    ([str(DRAWN), str(DRAWN)], "two runs named alike"),
    (["cut"], "episodes.csv: no column outflow_veh_per_hour, system_mean_speed"),
])
def test_bad_input_is_refused_with_one_line(tmp_path, runs, says):
    if runs == ["cut"]:  # a log without its measures
        (tmp_path / "cut").mkdir()
        (tmp_path / "cut" / "config.json").write_text('{"scenario": "merge2"}')
        (tmp_path / "cut" / "episodes.csv").write_text("iteration,seed\n1,7\n")
        runs = [str(tmp_path / "cut")]
    proc = _plot(*runs, "--out", str(tmp_path / "c.png"))
    assert proc.returncode == 2, proc.stderr
    assert says in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "c.png").exists()


def test_the_committed_figure_is_what_the_command_writes(tmp_path):
    logs = REPO / "studies" / "ablation" / "logs"
    names = ("benchmark_and_random_s0", "idm_benchmark_and_random_s0", "mixed_from_default_s0", "mixed_arrivals_s0")
    runs = [str(logs / r) for r in names]
    proc = _plot(*runs, "--out", str(tmp_path / "c.png"), "--json", str(tmp_path / "c.json"))
    assert proc.returncode == 0, proc.stderr
    figures = REPO / "docs" / "figures"
    assert (tmp_path / "c.png").read_bytes() == (figures / "ablation_contexts.png").read_bytes()
    assert json.loads((tmp_path / "c.json").read_text()) == json.loads((figures / "ablation_contexts.json").read_text())
