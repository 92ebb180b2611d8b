"""A study's figures and tables, regenerated from the study folder alone (the same logs give the
same bytes): learning curves (mean and 95% CI over seeds), the held-out evaluation and training
tables with Welch's t and Mann-Whitney U between groups, the loss figures, and the study's summary."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

from experiments import time_to_quality
from experiments.folder import (
    eval_current,
    eval_path,
    finished_hash,
    headroom_path,
    logged_run,
    reached,
    read_json,
    read_progress,
    sweep_current,
    sweep_path,
    write_if_changed,
)
from experiments.png import png_bytes, pyplot
from experiments.spec import IDM_METRICS, METRIC_LABELS, Evaluation, Figure, Group, LossFigure, Study, Table


def group_logs(study: Study, group: Group) -> dict[int, list[dict]]:
    """seed -> progress rows of the group's finished runs that the study folder holds."""
    out = {}
    for seed in sorted(group.seeds):
        rows = read_progress(study.folder / "logs" / f"{group.name}_s{seed}" / "progress.csv")
        if rows and finished_hash(study, group, f"{group.name}_s{seed}"):
            out[seed] = rows
    return out


def curve(runs: dict[int, list[dict]], metric: str) -> tuple[list[float], list[float], list[float], list[int]]:
    """Seeds aligned on the iteration: mean steps, the mean and its 95% CI half-width over the seeds
    that reached it, and how many did."""
    from fleet_contract.report import mean_ci95

    steps, mean, ci, n = [], [], [], []
    for i in range(max(len(r) for r in runs.values())):
        rows = [r[i] for r in runs.values() if i < len(r)]
        m, c = mean_ci95([float(r[metric]) for r in rows])
        steps.append(sum(int(r["timesteps"]) for r in rows) / len(rows))
        mean.append(m)
        ci.append(0.0 if math.isnan(c) else c)
        n.append(len(rows))
    return steps, mean, ci, n


def render_figure(study: Study, fig: Figure) -> bytes | None:
    """The learning-curve figure as PNG bytes (None: no finished run of its groups yet). The same
    logs give the same bytes: a fixed backend, size and resolution and no software stamp."""
    plt = pyplot()

    logs = {g: group_logs(study, study.group(g)) for g in fig.groups}
    if not any(logs.values()):
        return None
    fig_, axes = plt.subplots(1, len(fig.metrics), figsize=(5.5 * len(fig.metrics), 4.2), squeeze=False)
    for ax, metric in zip(axes[0], fig.metrics):
        for name in fig.groups:
            runs = logs[name]
            if not runs:
                continue
            steps, mean, ci, _ = curve(runs, metric)
            g = study.group(name)
            seeds = f"{len(runs)} seed{'s' if len(runs) > 1 else ''}"
            line, = ax.plot(steps, mean, marker="o", markersize=3, label=f"{g.label} ({seeds})")
            ax.fill_between(steps, [m - c for m, c in zip(mean, ci)], [m + c for m, c in zip(mean, ci)],
                            color=line.get_color(), alpha=0.2, linewidth=0)
        if fig.idm and metric in IDM_METRICS and study.evaluation is not None:
            for scen in sorted({study.group(g).scenario for g in fig.groups}):
                idm = read_json(eval_path(study, scen, "idm"))
                if idm is not None:
                    ax.axhline(idm[metric], color="grey", ls="--", lw=1,
                               label=f"IDM on {scen}, held-out seeds {study.evaluation.seed}-"
                                     f"{study.evaluation.seeds[-1]}")
        ax.set_xlabel("training steps")
        ax.set_ylabel(f"{METRIC_LABELS.get(metric, metric)}, training episodes")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig_.suptitle(f"{fig.title}: mean and 95% CI over training seeds")
    fig_.tight_layout()
    return png_bytes(fig_)


def _fmt(v: float, digits: int) -> str:
    return "n/a" if v is None or math.isnan(v) else f"{v:.{digits}f}"


def _digits(k: str) -> int:
    return 0 if k in ("outflow_veh_per_hour", "insertion_backlog") else 1 if "return" in k else 2


def _eval_reward_note(study: Study, table: Table) -> str:
    """Which reward the held-out returns are in: the evaluated scenario's, whatever a run trained on."""
    rewards = sorted({(read_json(eval_path(study, s, "idm")) or {}).get("config", {}).get("reward") or "?"
                      for s in table.scenarios})
    return (f" The held-out return is under the evaluated scenario's reward ({', '.join(rewards)}) for every "
            "policy, whatever it was trained with; the training returns are each run's own reward.")


def _variants_note(ev: Evaluation, table: Table) -> str:
    """What the table's variants are: each a named scenario with some fields set."""
    used = [s for s in table.scenarios if s in ev.variants]
    return "".join(f" `{s}` is {ev.variants[s][0]} with "
                   + ", ".join(f"{k} = {json.dumps(v)}" for k, v in ev.variants[s][1].items()) + "."
                   for s in used)


def render_table(study: Study, table: Table) -> str:
    """The markdown table: the held-out evaluation of every group against IDM, the training
    measures, and every pair of groups by Welch's t and Mann-Whitney U over the training seeds."""
    from experiments.comparison import HEADERS, MEASURES
    from fleet_contract.report import RATIO_KEYS, mean_ci95, two_sample_tests

    ev = study.evaluation
    groups = [study.group(g) for g in table.groups]
    budgets = sorted({g.budget for g in groups})
    lines = [f"# {table.title}", "",
             f"Generated by `avfleet study {study.spec.name}` from the logs in `{study.folder.name}/logs` and "
             f"`{study.folder.name}/evals`. Budget {', '.join(f'{b:,}' for b in budgets)} steps per run; "
             f"held-out traffic seeds {ev.seed}-{ev.seeds[-1]} ({ev.episodes} episodes"
             + (f", horizon {ev.horizon}" if ev.horizon else "") + "), deterministic policies. Mean ± 95% CI "
             "over training seeds (each the mean of its episodes); in brackets the ratio to IDM on the same "
             "seeds. Only finished runs count: `seeds` says how many of each group's there are."
             + _eval_reward_note(study, table) + _variants_note(ev, table), "",
             "| group | evaluated on | seeds | " + " | ".join(HEADERS[k] for k in MEASURES) + " | collisions |",
             "|---|---|---|" + "---|" * len(MEASURES) + "---|"]
    values: dict[tuple[str, str], dict[str, list[float]]] = {}
    for scen in table.scenarios:
        idm = read_json(eval_path(study, scen, "idm"))
        if idm is not None:
            lines.append(f"| IDM | {scen} | - | " + " | ".join(_fmt(idm[k], _digits(k)) for k in MEASURES)
                         + f" | {idm['collisions']} |")
        for g in groups:
            rows = []
            for name in g.run_names():
                have = finished_hash(study, g, name)
                res = read_json(eval_path(study, scen, name))
                if have is not None and res is not None and res.get("policy_hash") == have:
                    rows.append(res)
            if not rows:
                lines.append(f"| {g.label} | {scen} | 0 |" + " |" * len(MEASURES) + " |")
                continue
            values[(g.name, scen)] = {k: [r[k] for r in rows] for k in MEASURES}
            cells = []
            for k in MEASURES:
                m, c = mean_ci95(values[(g.name, scen)][k])
                text = _fmt(m, _digits(k)) + ("" if len(rows) < 2 else f" ± {_fmt(c, _digits(k))}")
                if k in RATIO_KEYS and idm is not None:
                    text += f" ({m / idm[k]:.2f}x)" if idm[k] else " (n/a)"
                cells.append(text)
            lines.append(f"| {g.label} | {scen} | {len(rows)} | " + " | ".join(cells)
                         + f" | {sum(r['collisions'] for r in rows)} |")
    training: dict[str, dict[str, list[float]]] = {}
    lines += ["", "Training: each run's mean over all its iterations (the area under its learning curve, per "
              "iteration: how fast it learned) and over its last tenth of iterations (where it ended), in the "
              "training episodes; mean ± 95% CI over the seeds, and the seeds' standard deviation.", "",
              "| group | seeds | steps | " + " | ".join(f"{METRIC_LABELS.get(k, k)}: {s}" for k in table.training
                                                       for s in ("whole run", "last tenth")) + " |",
              "|---|---|---|" + "---|" * (2 * len(table.training))]
    for g in groups:
        runs = group_logs(study, g)
        if not runs:
            lines.append(f"| {g.label} | 0 | |" + " |" * (2 * len(table.training)))
            continue
        cells = []
        for k in table.training:
            for stat in ("whole run", "last tenth"):
                per_seed = []
                for r in runs.values():
                    part = r if stat == "whole run" else r[-max(1, len(r) // 10):]
                    per_seed.append(sum(float(x[k]) for x in part) / len(part))
                training.setdefault(g.name, {})[f"{k}:{stat}"] = per_seed
                m, c = mean_ci95(per_seed)
                sd = (sum((v - m) ** 2 for v in per_seed) / (len(per_seed) - 1)) ** 0.5 if len(per_seed) > 1 else 0.0
                d = _digits(k)
                cells.append(_fmt(m, d) + ("" if len(per_seed) < 2 else f" ± {_fmt(c, d)} (sd {_fmt(sd, d)})"))
        steps = sorted({int(r[-1]["timesteps"]) for r in runs.values()})
        span = f"{steps[0]:,}" + (f"-{steps[-1]:,}" if len(steps) > 1 else "")
        lines.append(f"| {g.label} | {len(runs)} | {span} | " + " | ".join(cells) + " |")
    tests = []
    for a, b in itertools.combinations(groups, 2):
        for scen in table.scenarios:
            va, vb = values.get((a.name, scen)), values.get((b.name, scen))
            for k in MEASURES:
                if va and vb and len(va[k]) > 1 and len(vb[k]) > 1:
                    t, pw, pu = two_sample_tests(va[k], vb[k])
                    tests.append(f"| {a.label} | {b.label} | held out on {scen} | {HEADERS[k]} | {len(va[k])} vs "
                                 f"{len(vb[k])} | {t:.2f} | {pw:.3f} | {pu:.3f} |")
        ta, tb = training.get(a.name), training.get(b.name)
        for key in (ta or {}):
            if tb and len(ta[key]) > 1 and len(tb[key]) > 1:
                k, stat = key.split(":")
                t, pw, pu = two_sample_tests(ta[key], tb[key])
                tests.append(f"| {a.label} | {b.label} | training, {stat} | {METRIC_LABELS.get(k, k)} | "
                             f"{len(ta[key])} vs {len(tb[key])} | {t:.2f} | {pw:.3f} | {pu:.3f} |")
    lines += ["", "Every pair of groups, over their training seeds (Welch's t and the Mann-Whitney U test, "
              "two-sided, uncorrected for the several tests; t > 0: the first group's mean is higher; with 3 "
              "seeds against 3 the smallest possible Mann-Whitney p is 0.100):", ""]
    if tests:
        lines += ["| A | B | where | measure | seeds | t | Welch p | Mann-Whitney p |",
                  "|---|---|---|---|---|---|---|---|", *tests]
    else:
        lines.append("(no pair of groups has two finished seeds each yet)")
    return "\n".join(lines) + "\n"


def render_loss_figure(study: Study, lf: LossFigure) -> tuple[bytes, str] | None:
    """The loss figure (PNG bytes) and its table (Markdown) from the study folder's sweeps of the
    groups' finished runs (None: no run of its groups has a current sweep yet)."""
    from experiments import loss_figure

    lines, per_seed = {}, {}
    for name in lf.groups:
        g = study.group(name)
        found = {run: res for run in g.run_names()
                 if (res := sweep_current(study, run, finished_hash(study, g, run))) is not None}
        if found:
            lines[g.label], per_seed[g.label] = loss_figure.combine(found)
    if not lines:
        return None
    sw = study.sweep
    idm = read_json(sweep_path(study, "idm")) if eval_current(study, sweep_path(study, "idm"), None, sw) else None
    found_tests = loss_figure.tests(per_seed)
    text = [f"# {lf.title}", "",
            f"Generated by `avfleet study {study.spec.name}` from the logs in `{study.folder.name}/logs` and the "
            f"sweeps in `{study.folder.name}/sweeps`: each finished run's final policy swept by `avfleet "
            f"sweep-loss {' '.join(sw.argv())}` ({sw.model} loss, via {sw.via}; traffic seeds {sw.seed}-"
            f"{sw.seeds[-1]}, the same at every rate). Mean ± 95% CI over training seeds (each the mean of its "
            "episodes); in brackets the ratio to IDM on the same seeds. Only finished runs count: `seeds` "
            "says how many of each group's there are.", "",
            *loss_figure.markdown(lines, found_tests, idm, "group")]
    png = loss_figure.render_png(lines, idm, f"{lf.title}: mean and 95% CI over training seeds", "group")
    return png, "\n".join(text) + "\n"


def render_headroom(study: Study) -> tuple[bytes, str] | None:
    """The headroom figure (PNG bytes) and table (Markdown) from the study folder's `avfleet headroom`
    JSON (None: none of the spec's seeds yet)."""
    from experiments import headroom

    hr = study.headroom
    res = read_json(headroom_path(study))
    if res is None or res.get("seeds") != hr.seeds:
        return None
    upper = res.get("upper_bound")
    source = (f"its centralised row the final policy of `{study.upper_bound_run()}` ({upper['policy_hash']})"
              if upper else f"no centralised row yet (`{hr.upper_bound}` not trained)" if hr.upper_bound else
              "no centralised row (the spec names no upper_bound)")
    lines = [f"# The headroom: {study.title}", "",
             f"`avfleet headroom --seed {hr.seed} --episodes {hr.episodes}` as the study's [headroom] runs it "
             f"(`{headroom_path(study).relative_to(study.folder)}`), {source}. Every episode's system mean speed, "
             "mean waiting and arrivals agree with SUMO's own summary output (the command fails otherwise).", ""]
    lines += headroom.table(res["results"], headroom.demand(), hr.seeds, upper["policy_hash"] if upper else None)
    lines += ["", f"![the headroom](../figures/{hr.name}.png)"]
    return headroom.render_png(res["results"], hr.seeds), "\n".join(lines) + "\n"


def regenerate(study: Study) -> dict[str, list[str]]:
    """Every figure and table of the study from its folder; returns what was written, unchanged or
    left out (no finished run yet)."""
    out = {"written": [], "unchanged": [], "empty": []}
    for fig in study.figures:
        path = study.folder / "figures" / f"{fig.name}.png"
        data = render_figure(study, fig)
        if data is None:
            out["empty"].append(str(path))
        else:
            out["written" if write_if_changed(path, data) else "unchanged"].append(str(path))
    for table in study.tables:
        path = study.folder / "tables" / f"{table.name}.md"
        changed = write_if_changed(path, render_table(study, table).encode())
        out["written" if changed else "unchanged"].append(str(path))
    made_by = [(lf.name, lambda lf=lf: render_loss_figure(study, lf)) for lf in study.loss_figures]
    made_by += [(study.headroom.name, lambda: render_headroom(study))] if study.headroom is not None else []
    made_by += [(tt.name, lambda tt=tt: time_to_quality.render(study, tt)) for tt in study.time_tos]
    for name, render in made_by:
        paths = (study.folder / "figures" / f"{name}.png", study.folder / "tables" / f"{name}.md")
        made = render()
        if made is None:
            out["empty"] += [str(p) for p in paths]
            continue
        for path, data in zip(paths, (made[0], made[1].encode())):
            out["written" if write_if_changed(path, data) else "unchanged"].append(str(path))
    return out


def summary(study: Study, runs_dir: Path, results: list[dict], made: dict) -> dict:
    states = {r["name"]: r for r in results}
    runs = []
    for group, seed in study.runs():
        name = f"{group.name}_s{seed}"
        have = logged_run(study, name)
        res = states.get(name)
        # an unfinished run's steps: its run folder's, or where it has none here, the logged trainer state's
        steps = have["steps"] if have["policy_hash"] else max(have["steps"], reached(runs_dir / name / "progress.csv"))
        state = res["state"] if res else ("done" if have["policy_hash"] and have["steps"] >= group.budget
                                          else "unfinished" if steps else "not started")
        runs.append({"run": name, "group": group.name, "seed": seed, "budget": group.budget, "steps": steps,
                     "state": state, "policy_hash": have["policy_hash"]})
    failed = [{"task": r["name"], "output": r["tail"]} for r in results if r["state"] == "failed"]
    evals = [r["name"] for r in results if r["kind"] in ("eval", "idm", "sweep", "headroom") and r["state"] == "done"]
    return {"spec": str(study.spec), "folder": str(study.folder), "runs_dir": str(runs_dir), "runs": runs,
            "tasks_run": len(results), "evaluated": evals, "failed": failed, **made}
