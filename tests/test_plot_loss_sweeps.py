"""scripts/plot_loss_sweeps.py (figure 1c): means over seeds, 95% CIs and tests by hand, and bad inputs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
KEYS = ("outflow_veh_per_hour", "system_mean_speed", "insertion_backlog", "mean_speed", "return")


def plot(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "scripts" / "plot_loss_sweeps.py"), *args],
                          capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)


def sweep(folder: Path, by_rate: dict[float, float], timeouts: dict[float, int] | None = None) -> str:
    """A sweep-loss folder whose every measure at rate r is by_rate[r] (CI 0.5), with timeouts[r]
    gather timeouts where given (a ROS sweep's count)."""
    rows = [{"rate": r, **{k: v for k in KEYS}, **{f"{k}_ci95": 0.5 for k in KEYS},
             **({"gather_timeouts": timeouts[r]} if timeouts else {})} for r, v in by_rate.items()]
    folder.mkdir(parents=True)
    (folder / "results.json").write_text(json.dumps({"rates": rows}))
    return str(folder)


def test_lines_are_means_over_seeds_with_t_intervals_and_tests_against_the_first(tmp_path):
    base = [sweep(tmp_path / f"a{s}", {0.0: 10.0 + s, 0.8: 4.0 + s}, {0.0: 0, 0.8: s}) for s in range(3)]  # 10,11,12 / 4,5,6
    # 9,10,11 / 8,10,12; the last seed's sweep has no gather-timeout count
    other = [sweep(tmp_path / f"b{s}", {0.0: 9.0 + s, 0.8: 8.0 + 2 * s}, {0.0: 1, 0.8: 1} if s < 2 else None)
             for s in range(3)]
    idm = tmp_path / "idm.json"
    idm.write_text(json.dumps({**{k: 5.0 for k in KEYS}, "ci95": {k: 0.0 for k in KEYS}}))
    r = plot("--out", str(tmp_path / "f.png"), "--json", str(tmp_path / "f.json"), "--idm", str(idm),
             "0=" + ",".join(base), "0.8=" + ",".join(other))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "f.png").stat().st_size > 10_000
    res = json.loads((tmp_path / "f.json").read_text())
    at0, at8 = res["lines"]["0"]
    # mean of 10, 11, 12 = 11; sd 1, so the half-width is t(0.975, 2) / sqrt(3) = 4.3027 / 1.7321
    assert at0["rate"] == 0.0 and at0["seeds"] == 3 and at0["system_mean_speed"] == 11.0
    assert abs(at0["system_mean_speed_ci95"] - 2.4841) < 1e-3
    assert res["lines"]["0.8"][1]["mean_speed"] == 10.0
    assert abs(res["lines"]["0.8"][1]["mean_speed_ci95"] - 4.9683) < 1e-3  # sd 2
    # Welch at loss 0.8: means 10 vs 5, variances 4 and 1, n 3: t = 5 / sqrt(5/3) = 3.873
    t8 = [t for t in res["tests"] if t["rate"] == 0.8 and t["metric"] == "outflow_veh_per_hour"]
    assert len(t8) == 1 and t8[0]["line"] == "0.8" and t8[0]["against"] == "0"
    assert abs(t8[0]["t"] - 3.873) < 1e-3 and t8[0]["welch_p"] < 0.05
    assert t8[0]["mannwhitney_p"] == 0.1  # 3 against 3, fully separated: the smallest two-sided p
    assert len(res["tests"]) == 2 * len(KEYS)  # one other line, two rates
    assert "(2.20x)" in r.stdout  # 11 / IDM's 5, in the table
    # gather timeouts summed over a line's seeds at each rate; unknown where a sweep has no count
    assert [row["gather_timeouts"] for row in res["lines"]["0"]] == [0, 0 + 1 + 2]
    assert [row["gather_timeouts"] for row in res["lines"]["0.8"]] == [None, None]
    assert "| 0 | 3 | 0.8 | " in r.stdout and r.stdout.count(" | n/a |") == 2


def test_bad_inputs_are_refused_with_the_reason(tmp_path):
    a = sweep(tmp_path / "a", {0.0: 1.0, 0.5: 1.0})
    b = sweep(tmp_path / "b", {0.0: 1.0, 0.8: 1.0})
    r = plot("--out", str(tmp_path / "f.png"), f"x={a},{b}")
    assert r.returncode != 0 and "differ from" in r.stderr
    r = plot("--out", str(tmp_path / "f.png"), a)
    assert r.returncode != 0 and "LABEL=DIR" in r.stderr
    old = tmp_path / "old"
    old.mkdir()
    (old / "results.json").write_text(json.dumps({"rates": [{"rate": 0.0, "mean_speed": 1.0, "return": 2.0}]}))
    r = plot("--out", str(tmp_path / "f.png"), f"x={old}")
    assert r.returncode != 0 and "sweep it again" in r.stderr
    assert not (tmp_path / "f.png").exists()
