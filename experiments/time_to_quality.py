"""A study's time-to-quality table and figure (`[[time_to]]`): for every run the study folder logs,
finished or not, the wall-clock time at which its measure, averaged over its last ``smooth``
iterations, first reached each level; per group the mean over its seeds and the ratio to the first
group's. The time is progress.csv's ``wall_s`` (a resumed run carries it on). Runs trained side by
side (`avfleet study --workers N`) share the cores, so the ratios compare them under one load; the
minutes themselves are that load's."""

from __future__ import annotations

import math

from experiments.folder import read_progress
from experiments.png import png_bytes, pyplot
from experiments.spec import METRIC_LABELS, Study, TimeTo


def smoothed(rows: list[dict], measure: str, smooth: int) -> list[tuple[float, int, float]]:
    """(wall s, steps, the measure's mean over the last ``smooth`` iterations) after each iteration;
    the first ``smooth - 1`` iterations average what there is."""
    out, values = [], []
    for r in rows:
        values.append(float(r[measure]))
        window = values[-smooth:]
        out.append((float(r["wall_s"]), int(r["timesteps"]), sum(window) / len(window)))
    return out


def first_reach(points: list[tuple[float, int, float]], level: float) -> tuple[float, int] | None:
    """(wall s, steps) of the first point at or above ``level``, or None."""
    return next(((w, s) for w, s, v in points if v >= level), None)


def logged_runs(study: Study, group: str) -> dict[int, list[dict]]:
    """seed -> progress rows of every run of ``group`` the study folder logs, finished or not."""
    runs = {}
    for seed in study.group(group).seeds:
        rows = read_progress(study.folder / "logs" / f"{group}_s{seed}" / "progress.csv")
        if rows:
            runs[seed] = rows
    return runs


def _minutes(wall_s: float) -> str:
    return f"{wall_s / 60:.1f}"


def _steps(steps: float) -> str:
    return f"{steps / 1e6:.2f}M"


def render(study: Study, tt: TimeTo) -> tuple[bytes, str] | None:
    """The figure (PNG bytes) and the table (markdown); None before any run has an iteration."""
    curves = {g: {seed: smoothed(rows, tt.measure, tt.smooth) for seed, rows in logged_runs(study, g).items()}
              for g in tt.groups}
    if not any(curves.values()):
        return None
    return _figure(study, tt, curves), _table(study, tt, curves)


def _table(study: Study, tt: TimeTo, curves: dict) -> str:
    label = METRIC_LABELS.get(tt.measure, tt.measure)
    lines = [f"# {tt.title}", "",
             f"Minutes of wall-clock time from scratch until the {label} of the training episodes, averaged "
             f"over the last {tt.smooth} iterations, first reached each level; in brackets the steps trained "
             "by then. A run that has not reached a level shows how far it got; a group's mean over seeds is "
             "a lower bound (>) while any of its seeds has not. The ratio is to the first group's mean.", "",
             "| run | iterations | steps | minutes | " + f"{label} (last {tt.smooth}) |", "|---|---|---|---|---|"]
    for g in tt.groups:
        for seed, pts in curves[g].items():
            w, s, v = pts[-1]
            lines.append(f"| {g}_s{seed} | {len(pts)} | {_steps(s)} | {_minutes(w)} | {v:.2f} |")
    seeds = _all_seeds(study, tt)
    lines += ["", "| level | group | " + " | ".join(f"seed {s}" for s in seeds) + " | mean minutes | vs "
              + tt.groups[0] + " |", "|---|---|" + "---|" * len(seeds) + "---|---|"]
    for level in tt.levels:
        first_mean = None
        for g in tt.groups:
            cells, times, bound = [], [], False
            for seed in seeds:
                pts = curves[g].get(seed)
                hit = first_reach(pts, level) if pts else None
                if hit is not None:
                    cells.append(f"{_minutes(hit[0])} ({_steps(hit[1])})")
                    times.append(hit[0])
                elif pts:
                    cells.append(f"not yet (> {_minutes(pts[-1][0])})")
                    times.append(pts[-1][0])
                    bound = True
                else:
                    cells.append("not started")
                    bound = True
            mean = sum(times) / len(times) if times else math.nan
            if first_mean is None:
                first_mean, first_bound = mean, bound
            ratio = _ratio(mean, bound, first_mean, first_bound)
            mean_cell = "n/a" if math.isnan(mean) else ("> " if bound else "") + _minutes(mean)
            lines.append(f"| {level:g} | {study.group(g).label} | " + " | ".join(cells) + f" | {mean_cell} | {ratio} |")
    return "\n".join(lines) + "\n"


def _all_seeds(study: Study, tt: TimeTo) -> list[int]:
    return sorted({s for g in tt.groups for s in study.group(g).seeds})


def _ratio(mean: float, bound: bool, first: float, first_bound: bool) -> str:
    """mean / first, where a lower bound on either side bounds the ratio only one way."""
    if math.isnan(mean) or math.isnan(first) or first <= 0:
        return "n/a"
    r = f"{mean / first:.2f}x"
    if bound and first_bound:
        return "n/a"
    if first_bound:  # the first group's time is only a lower bound: the ratio is at most this
        return f"< {r}"
    return ("> " if bound else "") + r


def _figure(study: Study, tt: TimeTo, curves: dict) -> bytes:
    plt = pyplot()

    fig, (by_time, by_steps) = plt.subplots(1, 2, figsize=(11, 4.2))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, g in enumerate(tt.groups):
        for j, (_, pts) in enumerate(sorted(curves[g].items())):
            label = study.group(g).label if j == 0 else None
            style = {"color": colours[k % len(colours)], "lw": 1.2, "label": label}
            by_time.plot([w / 60 for w, _, _ in pts], [v for _, _, v in pts], **style)
            by_steps.plot([s / 1e6 for _, s, _ in pts], [v for _, _, v in pts], **style)
    for ax, xlabel in ((by_time, "wall-clock minutes (runs side by side)"), (by_steps, "training steps (millions)")):
        for level in tt.levels:
            ax.axhline(level, color="grey", ls=":", lw=1)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(f"{METRIC_LABELS.get(tt.measure, tt.measure)}, last {tt.smooth} iterations")
        ax.grid(alpha=0.3)
    by_time.legend(fontsize=8)
    fig.suptitle(f"{tt.title}: one line per seed")
    fig.tight_layout()
    return png_bytes(fig)
