"""Several `avfleet sweep-loss` results as one figure and table (the paper's figure 1c: one line per
trained policy, or per group of training seeds, against the loss rate).

A line of one sweep shows its means with their 95% CI over its evaluation episodes; a line of
several (one per training seed, swept at the same rates) shows the mean over the seeds of each
seed's mean, with the 95% CI over the seeds. Every measure a comparison reports is drawn, the ones
that count the whole demand first, with IDM's level where its baseline on the sweeps' traffic
seeds is given (IDM does not communicate: loss does not change it). Welch's t and the Mann-Whitney
U test compare every line of several seeds with the first line, at each rate and on each measure.
Used by `avfleet study` (a spec's [[loss_figure]]).
"""

from __future__ import annotations

from experiments.png import png_bytes, pyplot
from fleet_contract.report import COMPARED_KEYS, RATIO_KEYS, mean_ci95, two_sample_tests

NAMES = {"outflow_veh_per_hour": "outflow (veh/h)", "system_mean_speed": "system speed (m/s)",
         "insertion_backlog": "backlog (veh)", "mean_speed": "mean speed (m/s)", "return": "return"}
DIGITS = {"outflow_veh_per_hour": 0, "insertion_backlog": 0, "return": 1}


class SweepError(ValueError):
    pass


def check_sweep(where: str, result: dict) -> dict:
    """A sweep-loss results.json with every compared measure, or SweepError saying what is missing."""
    rates = result.get("rates") if isinstance(result, dict) else None
    if not isinstance(rates, list) or not rates:
        raise SweepError(f"{where}: not a sweep-loss result (no rates)")
    missing = [k for k in COMPARED_KEYS if k not in rates[0]]
    if missing:
        raise SweepError(f"{where}: has no {', '.join(missing)}: sweep it again with this avfleet")
    return result


def combine(sweeps: dict[str, dict]) -> tuple[list[dict], list[list[dict]]]:
    """Per rate: mean and 95% CI of each measure (over episodes for one sweep, over seeds for
    several); and the sweeps' own rows (per sweep, per rate) for the tests. ``sweeps`` maps where
    each came from (for the errors) to its result."""
    rows_of = [check_sweep(where, res)["rates"] for where, res in sweeps.items()]
    rates = [r["rate"] for r in rows_of[0]]
    for where, rows in zip(sweeps, rows_of):
        if [r["rate"] for r in rows] != rates:
            raise SweepError(f"{where}: rates {[r['rate'] for r in rows]} differ from {rates}")
    if len(rows_of) == 1:
        return ([{"rate": r["rate"], "seeds": 1, "gather_timeouts": _timeouts([r]),
                  **{k: r[k] for m in COMPARED_KEYS for k in (m, f"{m}_ci95")}} for r in rows_of[0]], rows_of)
    out = []
    for i, rate in enumerate(rates):
        row = {"rate": rate, "seeds": len(rows_of), "gather_timeouts": _timeouts([rows[i] for rows in rows_of])}
        for m in COMPARED_KEYS:
            row[m], row[f"{m}_ci95"] = mean_ci95([rows[i][m] for rows in rows_of])
        out.append(row)
    return out, rows_of


def _timeouts(rows: list[dict]) -> int | None:
    """The AV-steps decided without a neighbour the roster listed, summed over the sweeps of one
    rate (a ROS sweep counts them); None where a sweep has no count (in-process, or an older sweep)."""
    counts = [r.get("gather_timeouts") for r in rows]
    return None if any(c is None for c in counts) else sum(int(c) for c in counts)


def tests(per_seed: dict[str, list[list[dict]]]) -> list[dict]:
    """Every line against the first, at each rate, on each measure, over the seeds' means."""
    out = []
    reference, base = next(iter(per_seed.items()))
    for label, sweeps in per_seed.items():
        if label == reference or len(sweeps) < 2 or len(base) < 2:
            continue
        for i, rate in enumerate(r["rate"] for r in base[0]):
            for m in COMPARED_KEYS:
                xa = [rows[i][m] for rows in base]
                xb = [rows[i][m] for rows in sweeps]
                t, pw, pu = two_sample_tests(xb, xa)
                out.append({"line": label, "against": reference, "rate": rate, "metric": m,
                            "t": t, "welch_p": pw, "mannwhitney_p": pu})
    return out


def _cell(k: str, mean: float, ci: float, idm: dict | None) -> str:
    """mean ± CI, with the ratio to IDM for the measures a result states against it."""
    d = DIGITS.get(k, 2)
    text = f"{mean:.{d}f} ± {ci:.{d}f}"
    if idm is not None and k in RATIO_KEYS and idm.get(k):
        text += f" ({mean / idm[k]:.2f}x)"
    return text


def markdown(lines: dict[str, list[dict]], found: list[dict], idm: dict | None, what: str) -> list[str]:
    """The table (every line at every rate, IDM's row first) and the tests, in Markdown; ``what``
    heads the first column."""
    out = [f"| {what} | seeds | loss | " + " | ".join(NAMES[k] for k in COMPARED_KEYS) + " | gather timeouts |",
           "|---|---|---|" + "---|" * (len(COMPARED_KEYS) + 1)]
    if idm is not None:
        out.append("| IDM | | any | " + " | ".join(_cell(k, idm[k], idm["ci95"][k], None) for k in COMPARED_KEYS)
                   + " | |")
    for label, rows in lines.items():
        out += [f"| {label} | {r['seeds']} | {r['rate']} | "
                + " | ".join(_cell(k, r[k], r[f"{k}_ci95"], idm) for k in COMPARED_KEYS)
                + f" | {'n/a' if r['gather_timeouts'] is None else r['gather_timeouts']} |" for r in rows]
    if found:
        out += ["", "Each line against the first, over the training seeds (Welch's t and the Mann-Whitney U test, "
                "two-sided, uncorrected for the several tests; t > 0: the line's mean is higher):", "",
                "| line | against | loss | measure | t | Welch p | Mann-Whitney p |", "|---|---|---|---|---|---|---|"]
        out += [f"| {t['line']} | {t['against']} | {t['rate']} | {NAMES[t['metric']]} | {t['t']:.2f} | "
                f"{t['welch_p']:.3f} | {t['mannwhitney_p']:.3f} |" for t in found]
    return out


def render_png(lines: dict[str, list[dict]], idm: dict | None, title: str, legend: str) -> bytes:
    """The figure as PNG bytes; the same lines give the same bytes (no software stamp)."""
    plt = pyplot()

    fig, axes = plt.subplots(1, len(COMPARED_KEYS), figsize=(4.0 * len(COMPARED_KEYS), 3.8))
    for ax, k in zip(axes, COMPARED_KEYS):
        for label, rows in lines.items():
            ax.errorbar([r["rate"] for r in rows], [r[k] for r in rows], yerr=[r[f"{k}_ci95"] for r in rows],
                        marker="o", capsize=3, label=label)
        if idm is not None and k in idm:
            ax.axhline(idm[k], color="grey", linestyle="--", label="IDM")
        ax.set_xlabel("communication loss rate (evaluation)")
        ax.set_title(NAMES[k])
        ax.grid(alpha=0.3)
    axes[0].legend(title=legend, fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return png_bytes(fig)
