"""What every subcommand shares for its output: summary tables, confidence intervals, --json."""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path


def mean_ci95(values: Sequence[float]) -> tuple[float, float]:
    """Mean and the half-width of its 95% confidence interval (Student t; 0 for one value)."""
    n = len(values)
    if n == 0:
        return math.nan, math.nan
    mean = sum(values) / n
    if n == 1:
        return mean, 0.0
    from scipy import stats

    var = sum((v - mean) ** 2 for v in values) / (n - 1)
    return mean, float(stats.t.ppf(0.975, n - 1) * math.sqrt(var / n))


def two_sample_tests(xa: Sequence[float], xb: Sequence[float]) -> tuple[float, float, float]:
    """Welch's t of ``xa`` against ``xb``, its p and the Mann-Whitney U test's p, both two-sided.
    Equal constant samples give t = 0 and p = 1 (scipy gives nan: no difference to test)."""
    import warnings

    from scipy import stats

    with warnings.catch_warnings():  # constant samples: scipy warns; the answer below is the right one
        warnings.simplefilter("ignore", RuntimeWarning)
        t, pw = stats.ttest_ind(xa, xb, equal_var=False)
    pu = float(stats.mannwhitneyu(xa, xb, alternative="two-sided").pvalue)
    return (0.0, 1.0, pu) if math.isnan(t) else (float(t), float(pw), pu)


def format_table(headers: Sequence[str], rows: Iterable[Sequence[object]]) -> str:
    """A plain aligned text table; floats get 3 significant decimals."""

    def cell(v: object) -> str:
        if isinstance(v, float):
            return f"{v:.3f}"
        return str(v)

    body = [[cell(v) for v in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in body)) if body else len(h) for i, h in enumerate(headers)]
    line = lambda cells: "  ".join(c.rjust(w) for c, w in zip(cells, widths))  # noqa: E731
    out = [line(headers), line(["-" * w for w in widths])]
    out.extend(line(r) for r in body)
    return "\n".join(out)


def _umask() -> int:
    """The process's umask, read without setting it (os.umask would change it for every thread)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("Umask:"):
            return int(line.split()[1], 8)
    return 0o022


def shown_path(path: str | os.PathLike) -> str:
    """A path as the user would type it here: relative to the working directory where inside it."""
    p = Path(path).absolute()
    return str(p.relative_to(Path.cwd())) if p.is_relative_to(Path.cwd()) else str(p)


def write_json(path: str | os.PathLike, obj: object) -> None:
    """Write ``obj`` as JSON atomically (a reader never sees half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # what open() would give it: mkstemp makes it private
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=2, sort_keys=False)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


# The per-episode metrics every evaluating command summarises (merge_scenario.metrics
# defines them), in the order tables show them: the ones that count the whole demand first, so that
# no figure is read from the speed of the vehicles inside the network alone.
SUMMARY_KEYS = ("outflow_veh_per_hour", "system_mean_speed", "insertion_backlog", "mean_waiting",
                "mean_delay_s", "total_time_spent_veh_h", "mean_speed", "return")
LABELS = {
    "outflow_veh_per_hour": "outflow veh/h", "system_mean_speed": "system speed m/s",
    "insertion_backlog": "backlog", "mean_waiting": "mean waiting", "mean_delay_s": "delay s",
    "total_time_spent_veh_h": "TTS veh-h", "mean_speed": "mean speed m/s", "return": "return",
}
# The measures that comparisons of settings (loss rates, trained policies) report and test.
COMPARED_KEYS = ("outflow_veh_per_hour", "system_mean_speed", "insertion_backlog", "mean_speed", "return")
# The ratios a result states against IDM on the same seeds ("x IDM"), with their short names.
RATIO_KEYS = {"outflow_veh_per_hour": "outflow", "system_mean_speed": "system speed",
              "insertion_backlog": "backlog", "mean_speed": "mean speed"}


def episodes_result(scenario: str, controller: str, config: dict, episodes: list[dict], **extra) -> dict:
    """The JSON every evaluating command writes (`baseline`, `eval`, `run`): the episodes, their
    means, the 95% CI half-widths (``ci95``) and the total of collisions, plus ``extra``."""
    summary = {k: mean_ci95([e[k] for e in episodes]) for k in SUMMARY_KEYS}
    return {
        "scenario": scenario,
        "controller": controller,
        "config": config,
        "episodes": episodes,
        **{k: summary[k][0] for k in SUMMARY_KEYS},
        "ci95": {k: summary[k][1] for k in SUMMARY_KEYS},
        "collisions": sum(e["collisions"] for e in episodes),
        **extra,
    }


def episode_table(episodes: list[dict], extra: Sequence[tuple[str, str]] = ()) -> str:
    """One row per episode: its seed, every SUMMARY_KEYS metric, collisions, max AVs, and the
    ``extra`` (header, key) columns."""
    headers = ["seed", *(LABELS[k] for k in SUMMARY_KEYS), "collisions", "max AVs", *(h for h, _ in extra)]
    rows = [(e["seed"], *(e[k] for k in SUMMARY_KEYS), e["collisions"], e["max_avs"], *(e[k] for _, k in extra))
            for e in episodes]
    if any("scenario_draw" in e for e in episodes):  # random traffic: what each episode drew
        headers.append("drawn")
        rows = [(*row, draw_text(e.get("scenario_draw"))) for row, e in zip(rows, episodes)]
    return format_table(headers, rows)


def draw_text(draw: dict | None) -> str:
    """An episode's drawn scenario fields, e.g. 'av_share 0.2345, inflow_process poisson'."""
    if not draw:
        return "-"
    return ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in draw.items())


def ratios(result: dict, idm: dict) -> dict:
    """result / IDM for each RATIO_KEYS metric (both results of ``episodes_result`` on the same
    seeds); None where IDM's value is 0 (a backlog of 0 has no ratio)."""
    return {k: result[k] / idm[k] if idm[k] else None for k in RATIO_KEYS}


def ratio_line(result: dict, idm: dict) -> str:
    """'x IDM: outflow 1.12, system speed 1.45, ...' for ``ratios``."""
    r = ratios(result, idm)
    cells = ", ".join(f"{name} " + ("n/a" if r[k] is None else f"{r[k]:.2f}") for k, name in RATIO_KEYS.items())
    return f"x IDM: {cells}"


def ci_line(result: dict) -> str:
    """'mean ± 95% CI over episodes: ...' for a result of ``episodes_result``."""
    def ci(k: str) -> str:
        half = result["ci95"][k]
        return f"{result[k]:.3f}" if math.isnan(half) else f"{result[k]:.3f} ± {half:.3f}"

    return ("mean ± 95% CI over episodes: " + ", ".join(f"{LABELS[k]} {ci(k)}" for k in SUMMARY_KEYS)
            + f", collisions {result['collisions']}")
