"""`avfleet check`: the targets' table from the committed checks byte for byte, bad input refused
before anything runs, and a small real run (one short episode per scenario, in-process)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import targets

REPO = Path(__file__).resolve().parents[1]
FIGURES = REPO / "docs" / "figures"


def _check(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "avfleet.cli", "check", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=900)


@pytest.mark.parametrize("name", ["targets", "targets_poisson"])
def test_the_committed_table_is_what_the_command_writes_of_its_checks(name):
    committed = json.loads((FIGURES / f"{name}.json").read_text())
    traffic = targets.Traffic(committed["seed"], committed["episodes"], tuple(committed.get("set", [])))  # older checks: no --set
    lines = targets.markdown(committed["checks"], traffic)
    assert "\n".join(lines) + "\n" == (FIGURES / f"{name}.md").read_text()


def test_a_ratio_to_an_idm_of_zero_backlog_holds_only_at_zero():
    result = {"x_idm": {"insertion_backlog": None}, "insertion_backlog": 0.0, "idm": {"insertion_backlog": 0.0,
              "collisions": 0}, "collisions": 0}
    assert all(row["ok"] for row in targets.check(result, [("insertion_backlog", None, 1.0)]))
    result["insertion_backlog"] = 1.0
    assert [row["ok"] for row in targets.check(result, [("insertion_backlog", None, 1.0)])] == [False, True]


@pytest.mark.parametrize("args, says", [
    (["--via", "fleet"], "--via fleet"),
    (["--via", ""], "--via"),
    (["--merge0", "/nonexistent/ckpt"], "cannot use policy /nonexistent/ckpt"),
    (["--set", "no_such_field=1"], "--set"),
    (["--episodes", "0"], "--episodes"),
    (["--seed", "2147483647", "--episodes", "2"], "largest SUMO seed"),
    (["--json", str(REPO)], "is a folder"),
])
def test_bad_input_is_refused_with_one_line(args, says):
    proc = _check(*args)
    assert proc.returncode == 2, proc.stderr
    assert says in proc.stderr and "Traceback" not in proc.stderr


def test_help():
    proc = subprocess.run([sys.executable, "-m", "avfleet.cli", "check", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and "--via" in proc.stdout and "--out PREFIX" in proc.stdout


@pytest.mark.slow
def test_a_short_check_in_process_writes_its_table_and_exits_by_the_targets(tmp_path):
    proc = _check("--via", "eval", "--episodes", "1", "--horizon", "60", "--out", str(tmp_path / "t"),
                  "--json", str(tmp_path / "all.json"))
    assert proc.returncode in (0, 1), proc.stderr
    result = json.loads((tmp_path / "t.json").read_text())
    assert result == json.loads((tmp_path / "all.json").read_text())
    assert [(c["trained_on"], c["scenario"], c["via"]) for c in result["checks"]] == [
        ("merge2", "merge2", "eval"), ("merge2", "merge0", "eval"), ("merge2", "merge1", "eval"),
        ("merge0", "merge0", "eval"), ("merge0", "merge1", "eval"), ("merge0", "merge2", "eval")]
    assert result["checks"][0]["policy"] == "checkpoints/merge2_attention"  # no machine path
    rows = [row for c in result["checks"] for row in c["rows"]]
    assert len(rows) == 5 + 3 + 3 + 4 + 3 + 3
    assert proc.returncode == (1 if any(not row["ok"] for row in rows) else 0)
    table = (tmp_path / "t.md").read_text()
    assert table in proc.stdout + "\n" and "60 control steps per episode" in table
    assert f"{sum(not row['ok'] for row in rows)} of {len(rows)} targets missed." in table
