"""`avfleet headroom` and `avfleet tune-alinea`: the committed headroom ran today's ALINEA defaults
(its table is regenerated from its JSON by test_results_docs.py), bad input is refused with one
line, and short real runs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import alinea_grid, headroom

REPO = Path(__file__).resolve().parents[1]
FIGURES = REPO / "docs" / "figures"
HEADROOM = REPO / "studies" / "ablation" / "headroom"  # the design-lever study's [headroom]


def _avfleet(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "avfleet.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=900)


def test_the_committed_headroom_ran_the_alinea_defaults_of_today():
    committed = json.loads((HEADROOM / "headroom.json").read_text())
    assert committed["alinea"] == headroom.alinea_settings()  # the metered rows ran the defaults of today
    assert committed["seeds"] == list(range(5000, 5010))


def test_the_alinea_defaults_are_the_best_of_the_committed_grids():
    best = max((row for name in ("alinea_tuning", "alinea_tuning_refine")
                for row in json.loads((FIGURES / f"{name}.json").read_text())["grid"]), key=lambda r: r["score"])
    assert (best["alinea_setpoint"], best["alinea_gain"]) == (headroom.alinea_settings()["alinea_setpoint"],
                                                             headroom.alinea_settings()["alinea_gain"])
    idm = json.loads((FIGURES / "alinea_tuning.json").read_text())["idm"]
    assert alinea_grid.score(best, idm) == pytest.approx(best["score"])


@pytest.mark.parametrize("args, says", [
    (["headroom"], "--sumo-output"),
    (["headroom", "--sumo-output", "x", "--episodes", "0"], "--episodes"),
    (["headroom", "--sumo-output", str(REPO / "README.md")], "--sumo-output"),
    (["headroom", "--sumo-output", "x", "--json", str(REPO)], "is a folder"),
    (["tune-alinea", "--gains", "1,x"], "--gains"),
    (["tune-alinea", "--setpoints", "-1"], "--setpoints"),
    (["tune-alinea", "--set", "no_such_field=1"], "no_such_field"),
])
def test_bad_input_is_refused_with_one_line(args, says):
    proc = _avfleet(*args)
    assert proc.returncode == 2, proc.stderr
    assert says in proc.stderr and "Traceback" not in proc.stderr


def test_help():
    for command in ("headroom", "tune-alinea"):
        proc = _avfleet(command, "--help")
        assert proc.returncode == 0 and "--json" in proc.stdout


@pytest.mark.slow
def test_one_episode_of_each_row_writes_the_table_and_checks_sumo(tmp_path):
    proc = _avfleet("headroom", "--episodes", "1", "--sumo-output", str(tmp_path / "sumo"),
                    "--out", str(tmp_path / "h.md"), "--json", str(tmp_path / "h.json"))
    assert proc.returncode == 0, proc.stderr
    res = json.loads((tmp_path / "h.json").read_text())
    assert res["seeds"] == [5000] and list(res["results"]) == ["0.1", "0.2", "0.333", "0.4"]
    assert res["command"].startswith("avfleet headroom")
    assert (tmp_path / "h.md").read_text() == "\n".join(
        headroom.table(res["results"], headroom.demand(), res["seeds"])) + "\n"
    assert all(list(rows) == list(headroom.MEASURED) for rows in res["results"].values())
    summaries = list((tmp_path / "sumo").rglob("summary.xml"))
    assert len(summaries) == len(headroom.SHARES) * len(headroom.MEASURED)


@pytest.mark.slow
def test_a_one_point_grid_scores_against_idm_unmetered(tmp_path):
    proc = _avfleet("tune-alinea", "--episodes", "1", "--horizon", "150", "--setpoints", "11", "--gains", "140",
                    "--set", "inflow_process=poisson", "--json", str(tmp_path / "g.json"))
    assert proc.returncode == 0, proc.stderr
    res = json.loads((tmp_path / "g.json").read_text())
    (row,) = res["grid"]
    assert row["score"] == pytest.approx(alinea_grid.score(row, res["idm"]))
    assert res["seeds"] == [100_000_000] and res["scenario"]["horizon"] == 150
