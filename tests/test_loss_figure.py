"""experiments/loss_figure.py (figure 1c, a study's [[loss_figure]]): means over seeds, 95% CIs and
tests by hand, and bad sweeps refused with the reason."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from experiments import loss_figure

KEYS = ("outflow_veh_per_hour", "system_mean_speed", "insertion_backlog", "mean_speed", "return")


def figure(lines_of: dict[str, list[str]], idm: dict | None = None) -> tuple[dict, list[dict], str, bytes]:
    """What a study's loss figure is made of: each label's line over its sweep folders, the tests
    between the lines, the Markdown table and the PNG."""
    lines, per_seed = {}, {}
    for label, dirs in lines_of.items():
        lines[label], per_seed[label] = loss_figure.combine(
            {d: json.loads((Path(d) / "results.json").read_text()) for d in dirs})
    found = loss_figure.tests(per_seed)
    text = "\n".join(loss_figure.markdown(lines, found, idm, "trained with dropout"))
    return lines, found, text, loss_figure.render_png(lines, idm, "", "trained with edge dropout")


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
    idm = {**{k: 5.0 for k in KEYS}, "ci95": {k: 0.0 for k in KEYS}}
    lines, found, text, png = figure({"0": base, "0.8": other}, idm)
    assert len(png) > 10_000
    res = {"lines": lines, "tests": found}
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
    assert "(2.20x)" in text  # 11 / IDM's 5, in the table
    # gather timeouts summed over a line's seeds at each rate; unknown where a sweep has no count
    assert [row["gather_timeouts"] for row in res["lines"]["0"]] == [0, 0 + 1 + 2]
    assert [row["gather_timeouts"] for row in res["lines"]["0.8"]] == [None, None]
    assert "| 0 | 3 | 0.8 | " in text and text.count(" | n/a |") == 2


def test_bad_inputs_are_refused_with_the_reason(tmp_path):
    a = sweep(tmp_path / "a", {0.0: 1.0, 0.5: 1.0})
    b = sweep(tmp_path / "b", {0.0: 1.0, 0.8: 1.0})
    with pytest.raises(loss_figure.SweepError, match="differ from"):
        figure({"x": [a, b]})
    old = tmp_path / "old"
    old.mkdir()
    (old / "results.json").write_text(json.dumps({"rates": [{"rate": 0.0, "mean_speed": 1.0, "return": 2.0}]}))
    with pytest.raises(loss_figure.SweepError, match="sweep it again"):
        figure({"x": [str(old)]})
