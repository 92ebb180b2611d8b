"""Several `avfleet sweep-loss` results on one figure (the paper's figure 1c: one line per policy).

    .venv/bin/python scripts/plot_loss_sweeps.py --out docs/figures/fig1c.png --json docs/figures/fig1c.json \\
        --idm runs/fig1c/idm.json \\
        "0=runs/sweep_drop0_s0,runs/sweep_drop0_s1,runs/sweep_drop0_s2" "0.2=runs/sweep_drop0.2_s0,..." ...

Each argument is LABEL=DIR[,DIR...] with each DIR an `avfleet sweep-loss --out` folder. With one
folder a line shows that sweep's means with their 95% CI over its evaluation episodes; with
several (one per training seed, swept at the same rates) it shows the mean over the seeds of each
seed's mean, with the 95% CI over seeds. Every measure a comparison reports is plotted against
the loss rate, the ones that count the whole demand first. ``--idm`` (the JSON of `avfleet
baseline` on the sweeps' traffic seeds; IDM does not communicate, so loss does not change it)
draws IDM's level and adds the ratios to the table.

With several seeds per line, Welch's t and the Mann-Whitney U test compare every line with the
first, at each rate and on each measure, over the training seeds. Prints the table and the tests
in Markdown.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from pathlib import Path

from fleet_contract.report import COMPARED_KEYS, mean_ci95, write_json

NAMES = {"outflow_veh_per_hour": "outflow (veh/h)", "system_mean_speed": "system speed (m/s)",
         "insertion_backlog": "backlog (veh)", "mean_speed": "mean speed (m/s)", "return": "return"}
DIGITS = {"outflow_veh_per_hour": 0, "insertion_backlog": 0, "return": 1}


def read_sweep(d: Path) -> dict:
    rows = json.loads((d / "results.json").read_text())
    missing = [k for k in COMPARED_KEYS if k not in rows["rates"][0]]
    if missing:
        raise SystemExit(f"{d}: results.json has no {', '.join(missing)}: sweep it again with this avfleet")
    return rows


def combine(dirs: list[Path]) -> tuple[list[dict], list[list[dict]]]:
    """Per rate: mean and 95% CI of each measure (over episodes for one sweep, over seeds for
    several); and the sweeps' own rows (per seed, per rate) for the tests."""
    sweeps = [read_sweep(d)["rates"] for d in dirs]
    rates = [r["rate"] for r in sweeps[0]]
    for d, rows in zip(dirs, sweeps):
        if [r["rate"] for r in rows] != rates:
            raise SystemExit(f"{d}: rates {[r['rate'] for r in rows]} differ from {rates}")
    if len(sweeps) == 1:
        return ([{"rate": r["rate"], "seeds": 1, **{k: r[k] for m in COMPARED_KEYS for k in (m, f"{m}_ci95")}}
                 for r in sweeps[0]], sweeps)
    out = []
    for i, rate in enumerate(rates):
        row = {"rate": rate, "seeds": len(sweeps)}
        for m in COMPARED_KEYS:
            row[m], row[f"{m}_ci95"] = mean_ci95([rows[i][m] for rows in sweeps])
        out.append(row)
    return out, sweeps


def tests(reference: str, seeds: dict[str, list[list[dict]]]) -> list[dict]:
    """Every line against ``reference`` at each rate, on each measure, over the seeds' means."""
    from scipy import stats

    out = []
    base = seeds[reference]
    for label, sweeps in seeds.items():
        if label == reference or len(sweeps) < 2 or len(base) < 2:
            continue
        for i, rate in enumerate(r["rate"] for r in base[0]):
            for m in COMPARED_KEYS:
                xa = [rows[i][m] for rows in base]
                xb = [rows[i][m] for rows in sweeps]
                with warnings.catch_warnings():  # identical samples: no t, which is reported as nan
                    warnings.simplefilter("ignore", RuntimeWarning)
                    t, pw = stats.ttest_ind(xb, xa, equal_var=False)
                pu = stats.mannwhitneyu(xb, xa, alternative="two-sided").pvalue
                out.append({"line": label, "against": reference, "rate": rate, "metric": m,
                            "t": float(t), "welch_p": float(pw), "mannwhitney_p": float(pu)})
    return out


def cell(k: str, mean: float, ci: float, idm: dict | None) -> str:
    d = DIGITS.get(k, 2)
    text = f"{mean:.{d}f} ± {ci:.{d}f}"
    if idm is not None and k in idm and idm[k]:
        text += f" ({mean / idm[k]:.2f}x)"
    return text


def _fmt_p(p: float) -> str:
    return "n/a" if math.isnan(p) else f"{p:.3f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweeps", nargs="+", metavar="LABEL=DIR[,DIR...]")
    ap.add_argument("--out", required=True, help="figure path (PNG)")
    ap.add_argument("--json", help="also write the combined table and the tests as JSON")
    ap.add_argument("--idm", type=Path, metavar="JSON", help="`avfleet baseline --json` on the sweeps' seeds")
    ap.add_argument("--title", default="")
    args = ap.parse_args()
    idm = json.loads(args.idm.read_text()) if args.idm else None
    table, seeds = {}, {}
    for item in args.sweeps:
        label, sep, dirs = item.partition("=")
        if not sep or not label or not dirs:
            raise SystemExit(f"{item!r}: give LABEL=DIR[,DIR...]")
        table[label], seeds[label] = combine([Path(d) for d in dirs.split(",")])
    found = tests(next(iter(seeds)), seeds)

    print("| trained with dropout | seeds | loss | " + " | ".join(NAMES[k] for k in COMPARED_KEYS) + " |")
    print("|---|---|---|" + "---|" * len(COMPARED_KEYS))
    if idm is not None:
        print("| IDM | | any | " + " | ".join(cell(k, idm[k], idm["ci95"][k], None) for k in COMPARED_KEYS) + " |")
    for label, rows in table.items():
        for r in rows:
            print(f"| {label} | {r['seeds']} | {r['rate']} | "
                  + " | ".join(cell(k, r[k], r[f"{k}_ci95"], idm) for k in COMPARED_KEYS) + " |")
    if found:
        print("\n| line | against | loss | measure | t | Welch p | Mann-Whitney p |")
        print("|---|---|---|---|---|---|---|")
        for t in found:
            print(f"| {t['line']} | {t['against']} | {t['rate']} | {NAMES[t['metric']]} | {t['t']:.2f} | "
                  f"{_fmt_p(t['welch_p'])} | {_fmt_p(t['mannwhitney_p'])} |")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(COMPARED_KEYS), figsize=(4.0 * len(COMPARED_KEYS), 3.8))
    for ax, k in zip(axes, COMPARED_KEYS):
        for label, rows in table.items():
            ax.errorbar([r["rate"] for r in rows], [r[k] for r in rows], yerr=[r[f"{k}_ci95"] for r in rows],
                        marker="o", capsize=3, label=label)
        if idm is not None and k in idm:
            ax.axhline(idm[k], color="grey", linestyle="--", label="IDM")
        ax.set_xlabel("communication loss rate (evaluation)")
        ax.set_title(NAMES[k])
        ax.grid(alpha=0.3)
    axes[0].legend(title="trained with edge dropout", fontsize=8)
    fig.suptitle(args.title)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}", file=sys.stderr)
    if args.json:
        write_json(args.json, {"lines": table, "tests": found,
                               "idm": None if idm is None else {k: idm[k] for k in COMPARED_KEYS if k in idm}})
    return 0


if __name__ == "__main__":
    sys.exit(main())
