"""A run's training episodes by the traffic each one ran (`avfleet plot contexts`).

An episode of a mix (``merge2+merge2-random``) ran the context its seed chose
(training.envs.context_index); an episode whose arrivals are drawn (``inflow_process =
"choice:periodic|poisson"``) ran the arrivals it drew (its ``scenario_draw`` in episodes.csv). Outflow
and system mean speed over training, one line per kind of traffic, show whether a policy learns one
at the cost of the other, which a run's overall means hide.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

from training.envs import EnvSpec, context_index

MEASURES = (("outflow_veh_per_hour", "outflow (veh/h)"), ("system_mean_speed", "system mean speed (m/s)"))
FILES = ("config.json", "episodes.csv")
COLUMNS = ("iteration", "seed", *(k for k, _ in MEASURES))


class ContextsError(ValueError):
    """A run folder that has no episode log to read."""


def traffic(run: Path) -> list[tuple[int, str, dict[str, float]]]:
    """(iteration, the episode's traffic, its measures) of every training episode of ``run``."""
    missing = [f for f in FILES if not (run / f).is_file()]
    if missing:
        raise ContextsError(f"{run}: no {' or '.join(missing)} (a folder written by `avfleet train`)")
    contexts = EnvSpec(json.loads((run / "config.json").read_text())["scenario"]).contexts
    episodes = []
    with open(run / "episodes.csv", newline="") as f:
        rows = csv.DictReader(f)
        lacks = [k for k in COLUMNS if k not in (rows.fieldnames or [])]
        if lacks:
            raise ContextsError(f"{run}/episodes.csv: no column {', '.join(lacks)}")
        for row in rows:
            name = contexts[context_index(int(row["seed"]), len(contexts))] if len(contexts) > 1 else ""
            draw = json.loads(row.get("scenario_draw") or "{}")
            kind = ", ".join(k for k in (name, draw.get("inflow_process", "")) if k) or contexts[0]
            episodes.append((int(row["iteration"]), kind, {k: float(row[k]) for k, _ in MEASURES}))
    if not episodes:
        raise ContextsError(f"{run}: episodes.csv holds no episode yet")
    return episodes


def windows(episodes: list[tuple[int, str, dict]], window: int) -> dict[str, list[tuple[int, int, dict]]]:
    """traffic -> (first iteration, episodes, mean measures) of each ``window`` iterations, in order."""
    bins: dict[tuple[str, int], list[dict]] = {}
    for iteration, kind, measures in episodes:
        bins.setdefault((kind, (iteration - 1) // window), []).append(measures)
    out: dict[str, list] = {}
    for (kind, b), rows in sorted(bins.items()):
        means = {k: sum(r[k] for r in rows) / len(rows) for k, _ in MEASURES}
        out.setdefault(kind, []).append((b * window + 1, len(rows), means))
    return out


def summary(runs: dict[str, dict[str, list]]) -> list[dict]:
    """Per run and traffic: its episodes and the means of its first and last window."""
    return [{"run": name, "traffic": kind, "episodes": sum(n for _, n, _ in ws),
             "first": {"iteration": ws[0][0], **ws[0][2]}, "last": {"iteration": ws[-1][0], **ws[-1][2]}}
            for name, by_kind in runs.items() for kind, ws in by_kind.items()]


def plot(runs: dict[str, dict[str, list]], window: int) -> bytes:
    """The PNG: one panel per measure, a line per run and traffic, each point a window's mean."""
    from experiments.png import png_bytes, pyplot

    plt = pyplot()
    fig, axes = plt.subplots(1, len(MEASURES), figsize=(6 * len(MEASURES), 4.2))
    for ax, (key, label) in zip(axes, MEASURES):
        for name, by_kind in runs.items():
            for kind, ws in by_kind.items():
                ax.plot([w[0] for w in ws], [w[2][key] for w in ws], marker=".", label=f"{name}: {kind}")
        ax.set_xlabel(f"iteration (mean over {window} iterations)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Training episodes by the traffic each ran")
    fig.tight_layout()
    return png_bytes(fig)
