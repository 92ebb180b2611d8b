"""Learning curves (the paper's figure 1a/1c): mean and 95% CI over seeds, one line per setting.

    .venv/bin/python scripts/plot_learning_curves.py --out docs/figures/learning_curves.png \\
        [--runs checkpoints/flow/training_logs | runs/train] [--groups merge0_attention,...] [--metric mean_speed]

Reads the trainer's ``progress.csv`` of every run ``<group>_s<seed>``: a run folder holding one
(``runs/train/<run>/progress.csv``) or a copy named ``<run>.progress.csv`` (the committed logs of
the bundled checkpoints). One panel per scenario prefix (``merge0``, ``merge2``), one line per
group. Seeds are aligned on the iteration; the CI is Student-t over the seeds that reached it.
"""

from __future__ import annotations

import argparse
import csv
import math
import re
import sys
from collections import defaultdict
from pathlib import Path

from fleet_contract.report import mean_ci95

REPO = Path(__file__).resolve().parents[1]


def load(runs: Path, groups: list[str], metric: str) -> dict[str, list[list[tuple[int, float]]]]:
    curves: dict[str, list] = defaultdict(list)
    for d in sorted(runs.iterdir()):
        name, csv_path = (d.name, d / "progress.csv") if d.is_dir() else (d.name.removesuffix(".progress.csv"), d)
        m = re.fullmatch(r"(.+)_s(\d+)", name)
        if not m or m.group(1) not in groups or not csv_path.exists():
            continue
        rows = list(csv.DictReader(open(csv_path)))
        curves[m.group(1)].append([(int(r["timesteps"]), float(r[metric])) for r in rows])
    return curves


def draw(ax, curves: dict, groups: list[str], panel: str, metric: str, baseline: float | None) -> None:
    """One panel: each group's mean over its seeds with the 95% CI band, and the IDM line."""
    for g in groups:
        if not g.startswith(panel + "_") or g not in curves:
            continue
        by_step = defaultdict(list)
        for run in curves[g]:
            for step, v in run:
                by_step[step].append(v)
        steps = sorted(by_step)
        stats = [mean_ci95(by_step[s]) for s in steps]
        mean = [m for m, _ in stats]
        ci = [0.0 if math.isnan(c) else c for _, c in stats]
        line, = ax.plot(steps, mean, label=f"{g[len(panel) + 1:]} ({len(curves[g])} seed{'' if len(curves[g]) == 1 else 's'})")
        ax.fill_between(steps, [m - c for m, c in zip(mean, ci)], [m + c for m, c in zip(mean, ci)],
                        color=line.get_color(), alpha=0.2)
    if baseline is not None:
        ax.axhline(baseline, color="grey", ls="--", label="IDM baseline")
    ax.set_title(panel)
    ax.set_xlabel("training steps")
    unit = {"mean_speed": " (m/s)", "system_mean_speed": " (m/s)", "outflow_veh_per_hour": " (veh/h)"}.get(metric, "")
    ax.set_ylabel(f"{metric.replace('_', ' ')}{unit}, training episodes")
    ax.grid(alpha=0.3)
    ax.legend()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", default="checkpoints/flow/training_logs")
    ap.add_argument("--groups", default="merge0_attention,merge0_mlp,merge2_attention,merge2_mlp")
    ap.add_argument("--metric", default="mean_speed",
                    help="progress.csv columns, comma-separated: one row of panels each (default mean_speed)")
    ap.add_argument("--baseline", action="append", default=[], metavar="SCENARIO[:METRIC]=VALUE",
                    help="draw a horizontal IDM baseline line, e.g. merge2=8.01 (the first metric) or "
                         "merge2:system_mean_speed=5.21")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = args.groups.split(",")
    metrics = args.metric.split(",")
    baselines = {}
    for b in args.baseline:
        where, value = b.split("=")
        panel, _, metric = where.partition(":")
        baselines[(panel, metric or metrics[0])] = float(value)
    curves = {m: load(Path(args.runs), groups, m) for m in metrics}
    if not curves[metrics[0]]:
        raise SystemExit(f"no runs of {groups} under {args.runs}")
    panels = sorted({g.split("_")[0] for g in curves[metrics[0]]})
    fig, axes = plt.subplots(len(metrics), len(panels), figsize=(6 * len(panels), 4 * len(metrics)), squeeze=False)
    for row, metric in zip(axes, metrics):
        for ax, panel in zip(row, panels):
            draw(ax, curves[metric], groups, panel, metric, baselines.get((panel, metric)))
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}: " + ", ".join(f"{g} x{len(runs)}" for g, runs in curves[metrics[0]].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
