"""Several `avfleet sweep-loss` results on one figure (the paper's figure 1c: one line per policy).

    .venv/bin/python scripts/plot_loss_sweeps.py --out docs/figures/fig1c.png \\
        "drop 0=runs/sweep_drop0" "drop 0.2=runs/sweep_drop0.2" ...

Each argument is LABEL=DIR with DIR an `avfleet sweep-loss --out` folder; plots mean speed and
return against the loss rate with their 95% CI, and prints the table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweeps", nargs="+", metavar="LABEL=DIR")
    ap.add_argument("--out", required=True)
    ap.add_argument("--title", default="")
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    print("| policy | " + " | ".join(["loss", "mean speed (m/s)", "return"]) + " |")
    print("|---|---|---|---|")
    for item in args.sweeps:
        label, _, d = item.partition("=")
        res = json.loads((Path(d) / "results.json").read_text())
        rows = res["rates"]
        for ax, k in zip(axes, ("mean_speed", "return")):
            ax.errorbar([r["rate"] for r in rows], [r[k] for r in rows], yerr=[r[f"{k}_ci95"] for r in rows],
                        marker="o", capsize=3, label=label)
        for r in rows:
            print(f"| {label} | {r['rate']} | {r['mean_speed']:.2f} ± {r['mean_speed_ci95']:.2f} | "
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
