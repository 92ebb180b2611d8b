"""Several `avfleet sweep-loss` results on one figure (the paper's figure 1c: one line per policy).

    .venv/bin/python scripts/plot_loss_sweeps.py --out docs/figures/fig1c.png --json docs/figures/fig1c.json \\
        "0=runs/sweep_drop0_s0,runs/sweep_drop0_s1,runs/sweep_drop0_s2" "0.2=runs/sweep_drop0.2_s0,..." ...

Each argument is LABEL=DIR[,DIR...] with each DIR an `avfleet sweep-loss --out` folder. With one
folder a line shows that sweep's means with their 95% CI over its evaluation episodes; with
several (one per training seed, swept at the same rates) it shows the mean over the seeds of each
seed's mean, with the 95% CI over seeds. Plots mean speed and return against the loss rate and
prints the table in Markdown.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fleet_contract.report import mean_ci95, write_json

METRICS = ("mean_speed", "return")


def combine(dirs: list[Path]) -> list[dict]:
    """Per rate: mean and 95% CI of each metric (over episodes for one sweep, over seeds for several)."""
    sweeps = [json.loads((d / "results.json").read_text())["rates"] for d in dirs]
    rates = [r["rate"] for r in sweeps[0]]
    for d, rows in zip(dirs, sweeps):
        if [r["rate"] for r in rows] != rates:
            raise SystemExit(f"{d}: rates {[r['rate'] for r in rows]} differ from {rates}")
    if len(sweeps) == 1:
        return [{"rate": r["rate"], "seeds": 1, **{k: r[k] for m in METRICS for k in (m, f"{m}_ci95")}}
                for r in sweeps[0]]
    out = []
    for i, rate in enumerate(rates):
        row = {"rate": rate, "seeds": len(sweeps)}
        for m in METRICS:
            row[m], row[f"{m}_ci95"] = mean_ci95([rows[i][m] for rows in sweeps])
        out.append(row)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweeps", nargs="+", metavar="LABEL=DIR[,DIR...]")
    ap.add_argument("--out", required=True, help="figure path (PNG)")
    ap.add_argument("--json", help="also write the combined table as JSON")
    ap.add_argument("--title", default="")
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    table = {}
    print("| trained with dropout | seeds | loss | mean speed (m/s) | return |")
    print("|---|---|---|---|---|")
    for item in args.sweeps:
        label, _, dirs = item.partition("=")
        rows = combine([Path(d) for d in dirs.split(",")])
        table[label] = rows
        for ax, k in zip(axes, METRICS):
            ax.errorbar([r["rate"] for r in rows], [r[k] for r in rows], yerr=[r[f"{k}_ci95"] for r in rows],
                        marker="o", capsize=3, label=label)
        for r in rows:
            print(f"| {label} | {r['seeds']} | {r['rate']} | {r['mean_speed']:.2f} ± {r['mean_speed_ci95']:.2f} | "
                  f"{r['return']:.1f} ± {r['return_ci95']:.1f} |")
    for ax, name in zip(axes, ("mean speed (m/s)", "return")):
        ax.set_xlabel("communication loss rate (evaluation)")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
        ax.legend(title="trained with edge dropout")
    fig.suptitle(args.title)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}", file=sys.stderr)
    if args.json:
        write_json(args.json, table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
