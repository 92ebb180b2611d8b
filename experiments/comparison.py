"""The tables and tests of `avfleet compare`: trained policies against IDM and each other (mean ±
95% CI over training seeds, the ratio to IDM, Welch's t and Mann-Whitney U between architectures),
and single policies and rule-based controllers over the episodes (a default against the best
controller on each measure). The study's tables (experiments.render) use the same measures."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

from fleet_contract import report
from fleet_launch.commandline import CommandError

# The measures of the table and of the tests: the ones that count the whole demand first.
MEASURES = report.COMPARED_KEYS
HEADERS = {"outflow_veh_per_hour": "outflow (veh/h)", "system_mean_speed": "system speed (m/s)",
           "insertion_backlog": "backlog (veh)", "mean_speed": "mean speed (m/s)", "return": "return"}


def comparison_lines(table: dict, groups: list[str], scenarios: list[str], results: dict) -> list[str]:
    """Attention against the MLP trained on the same scenario: Welch's t and Mann-Whitney U over
    the training seeds, per evaluated scenario and measure (uncorrected for the several tests);
    also into ``results["comparisons"]``."""
    lines, results["comparisons"] = [], []
    for g in groups:
        if not g.endswith("_attention") or g.replace("_attention", "_mlp") not in groups:
            continue
        mlp = g.replace("_attention", "_mlp")
        for scen in scenarios:
            a, b = table.get((g, scen), []), table.get((mlp, scen), [])
            if len(a) < 2 or len(b) < 2:
                continue
            for k in MEASURES:
                xa, xb = [r[k] for r in a], [r[k] for r in b]
                t, pv, pu = report.two_sample_tests(xa, xb)
                results["comparisons"].append({"attention": g, "mlp": mlp, "scenario": scen, "measure": k,
                                               "seeds": [len(a), len(b)], "t": t, "welch_p": pv,
                                               "mann_whitney_p": pu})
                lines.append(f"| {g.split('_')[0]} | {scen} | {HEADERS[k]} | {len(a)} vs {len(b)} | {t:.2f} "
                             f"| {pv:.3f} | {pu:.3f} |")
    if lines:
        lines = ["", "Attention against the MLP trained on the same scenario (Welch's t and Mann-Whitney U over "
                 "training seeds, uncorrected for the several tests; t > 0: attention higher, which is ahead "
                 "on every measure but the backlog, where lower is better):", "",
                 "| trained on | evaluated on | measure | seeds | t | Welch p | Mann-Whitney p |",
                 "|---|---|---|---|---|---|---|", *lines]
    return lines


def earlier_policies(path: Path, results: dict) -> list[dict]:
    """The per-policy rows of an earlier comparison, if it measured what this one measures."""
    try:
        earlier = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CommandError(f"--with {path}: {e}") from None
    for k in ("seed", "episodes", "idm"):
        if earlier.get(k) != results[k]:
            raise CommandError(f"{path} is not comparable: its {k} is {earlier.get(k)!r}, this run's {results[k]!r}")
    return earlier["policies"]


def digits(k: str) -> int:
    """Decimals a measure is shown with."""
    return 0 if k in ("outflow_veh_per_hour", "insertion_backlog") else 1 if k == "return" else 2


def measure_cell(k: str, mean: float, ci: float | None, idm: dict) -> str:
    """A table cell: the mean, ± its 95% CI (None: not shown), and its ratio to ``idm`` where it has one."""
    d = digits(k)
    text = f"{mean:.{d}f}" + ("" if ci is None else f" ± {ci:.{d}f}")
    if k in report.RATIO_KEYS:
        text += f" ({mean / idm[k]:.2f}x)" if idm[k] else " (n/a)"
    return text


def table_lines(results: dict, groups: list[str], scenarios: list[str]) -> list[str]:
    """One row per (trained on, arch, evaluated on): mean ± 95% CI over the training seeds, and the
    ratio to IDM of every measure that has one; then the tests."""
    table = defaultdict(list)
    for p in results["policies"]:
        table[(p["group"], p["scenario"])].append(p)

    def cell(k, rows, idm):
        mean, ci = report.mean_ci95([r[k] for r in rows])
        return measure_cell(k, mean, ci if len(rows) >= 2 else None, idm)

    first, last = results["seed"], results["seed"] + results["episodes"] - 1
    lines = [f"Held-out traffic seeds {first}..{last}, deterministic policies; mean ± 95% CI over training seeds "
             "(each the mean of its episodes), and in brackets the ratio to IDM on the same seeds."
             + (f" {results['with']['policies']} of the policy rows are from {results['with']['path']} (same seeds "
                "and episodes; its IDM baseline reproduced exactly)." if "with" in results else ""), "",
             "| trained on / arch | evaluated on | seeds | " + " | ".join(HEADERS[k] for k in MEASURES)
             + " | collisions |", "|---|---|---|" + "---|" * len(MEASURES) + "---|"]
    for scen in scenarios:
        idm = results["idm"][scen]
        lines.append(f"| IDM baseline | {scen} | - | " + " | ".join(cell(k, [idm], idm) for k in MEASURES)
                     + f" | {idm['collisions']} |")
        for g in groups:
            rows = table.get((g, scen))
            if rows:
                lines.append(f"| {g.replace('_', ' / ')} | {scen} | {len(rows)} | "
                             + " | ".join(cell(k, rows, idm) for k in MEASURES)
                             + f" | {sum(r['collisions'] for r in rows)} |")
    return lines + comparison_lines(table, groups, scenarios, results)


# The measures of the entries' table, as the comparison with the classical controllers asks.
ENTRY_MEASURES = ("outflow_veh_per_hour", "system_mean_speed", "insertion_backlog", "mean_speed")
LOWER_IS_BETTER = {"insertion_backlog"}


def best_rows(rows: list[dict], measure: str) -> dict:
    """The row of the best mean on ``measure`` (the lowest for a backlog)."""
    sign = -1 if measure in LOWER_IS_BETTER else 1
    return max(rows, key=lambda r: sign * r[measure])


def default_tests(results: dict, default: str, scenarios: list[str]) -> list[str]:
    """``default`` against the best rule-based controller on each measure, per scenario: Welch's t
    and Mann-Whitney U (two-sided) over the episodes; also into ``results["tests"]``."""
    lines, results["tests"] = [], []
    for scen in scenarios:
        rows = [r for r in results["entries"] if r["scenario"] == scen]
        mine = [r for r in rows if r["label"] == default]
        rules = [r for r in rows if r["kind"] != "policy"]
        if not mine or not rules:
            continue
        d = mine[0]
        for k in ENTRY_MEASURES:
            best = best_rows(rules, k)
            xa, xb = d["values"][k], best["values"][k]
            if len(xa) < 2 or len(xb) < 2:
                continue
            t, pw, pu = report.two_sample_tests(xa, xb)
            ahead = (d[k] < best[k]) if k in LOWER_IS_BETTER else (d[k] > best[k])
            verdict = ("no significant difference" if pw >= 0.05
                       else f"{default} {'better' if ahead else 'worse'} (Welch p < 0.05)")
            results["tests"].append({"scenario": scen, "measure": k, "default": default, "classical": best["label"],
                                     "default_mean": d[k], "classical_mean": best[k], "t": t, "welch_p": pw,
                                     "mann_whitney_p": pu, "verdict": verdict})
            n = digits(k)
            lines.append(f"| {scen} | {HEADERS[k]} | {best['label']} | {d[k]:.{n}f} | {best[k]:.{n}f} "
                         f"| {t:.2f} | {pw:.3g} | {pu:.3g} | {verdict} |")
    if lines:
        lines = ["", f"{default} against the best rule-based controller on each measure (Welch's t and Mann-Whitney "
                 "U, two-sided, over the episodes; uncorrected for the several tests; t > 0: the default's mean "
                 "is higher):", "",
                 f"| on | measure | best controller | {default} | controller | t | Welch p | Mann-Whitney p | |",
                 "|---|---|---|---|---|---|---|---|---|", *lines]
    return lines


def entry_table_lines(results: dict, labels: list[str], scenarios: list[str]) -> list[str]:
    first, last = results["seed"], results["seed"] + results["episodes"] - 1
    lines = [f"Traffic seeds {first}..{last}; mean ± 95% CI over the episodes, and in brackets the ratio to IDM on "
             "the same seeds. Policies are deterministic; attention policies and controllers decide per vehicle, "
             "as the fleet does.", "",
             "| controller | on | what | hash | " + " | ".join(HEADERS[k] for k in ENTRY_MEASURES) + " | collisions |",
             "|---|---|---|---|" + "---|" * len(ENTRY_MEASURES) + "---|"]
    for scen in scenarios:
        idm = results["idm"][scen]
        lines.append(f"| IDM | {scen} | SUMO's IDM | - | "
                     + " | ".join(measure_cell(k, idm[k], idm["ci95"][k], idm) for k in ENTRY_MEASURES)
                     + f" | {idm['collisions']} |")
        for label in labels:
            for r in results["entries"]:
                if r["label"] == label and r["scenario"] == scen:
                    lines.append(f"| {label} | {scen} | `{r['what']}` | {r['policy_hash']} | "
                                 + " | ".join(measure_cell(k, r[k], r["ci95"][k], idm) for k in ENTRY_MEASURES)
                                 + f" | {r['collisions']} |")
    return lines
