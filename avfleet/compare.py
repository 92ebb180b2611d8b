"""`avfleet compare`: trained checkpoints against the IDM baseline and each other, on held-out seeds.

    avfleet compare --runs checkpoints/flow/merge2_2700k --groups merge2_attention,merge2_mlp \\
        --scenarios merge0,merge1,merge2 --seed 1000 --episodes 5 --out docs/figures/eval_table

Every ``<group>_s<seed>/policy`` under --runs whose group is named in --groups is evaluated
(deterministic: the Gaussian mean) on each of --scenarios, on traffic seeds seed..seed+episodes-1,
which no training run used (training seeds start at 10^8); the IDM baseline runs on the same
seeds. Attention policies decide per vehicle, as the ROS fleet does; the MLP is centralised. Where
both architectures were trained on a scenario, Welch's t and the Mann-Whitney U test (on ranks:
one bad seed cannot carry it) compare them over their training seeds, on every measure. Writes
OUT.md (the table and the tests) and OUT.json (every policy's row).

``--with EARLIER.json`` adds the policies of an earlier comparison (whose run folders may be gone).
It is refused unless it used the same held-out seeds and episodes and its IDM baseline reproduces
exactly, so both measured the same thing; a run folder evaluated now replaces the earlier row of the
same group and training seed.

With ``--entry LABEL=WHAT`` instead of ``--runs``, single policies and rule-based controllers are
compared with IDM and each other over the episodes (one row each, mean ± 95% CI over the seeds):

    avfleet compare --scenarios merge0,merge1,merge2 --seed 5000 --episodes 10 \
        --entry "FollowerStopper=checkpoints/classical/{scenario}_follower_stopper.toml" \
        --entry "attention default=checkpoints/merge2_attention" \
        --entry "attention default@merge0=checkpoints/merge0_attention" \
        --default "attention default" --out docs/figures/classical_table

WHAT is a checkpoint or a controller spec; ``{scenario}`` in it is the scenario evaluated, and
``LABEL@SCENARIO=WHAT`` gives that scenario its own. On each scenario, Welch's t and the
Mann-Whitney U test compare ``--default`` with the best controller on each measure (the highest
mean; the lowest backlog), over the episodes.
"""

from __future__ import annotations

import argparse
import json
import re
from collections import defaultdict
from pathlib import Path

from avfleet import fleet_options
from avfleet.commandline import CommandError
from fleet_contract import report

# The measures of the table and of the tests: the ones that count the whole demand first.
MEASURES = report.COMPARED_KEYS
HEADERS = {"outflow_veh_per_hour": "outflow (veh/h)", "system_mean_speed": "system speed (m/s)",
           "insertion_backlog": "backlog (veh)", "mean_speed": "mean speed (m/s)", "return": "return"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("compare", help="trained checkpoints against IDM and each other on held-out seeds")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--runs", metavar="DIR", help="folder of run folders <group>_s<seed>/policy")
    what.add_argument("--entry", action="append", metavar="LABEL[@SCENARIO]=WHAT",
                      help="a checkpoint or a controller spec to compare ({scenario} in it: the scenario "
                           "evaluated); repeatable")
    p.add_argument("--default", metavar="LABEL",
                   help="with --entry: the entry tested against the best controller on each measure")
    p.add_argument("--groups", default="merge0_attention,merge0_mlp,merge2_attention,merge2_mlp",
                   help="comma-separated run groups to evaluate (default: attention and MLP on merge0 and merge2)")
    p.add_argument("--scenarios", default="merge0,merge2", help="where to evaluate (default merge0,merge2)")
    p.add_argument("--seed", type=fleet_options.bounded_int(0, fleet_options.SEED_MAX), default=1000,
                   help="traffic seed of the first episode (default 1000)")
    p.add_argument("--episodes", type=fleet_options.bounded_int(1), default=5,
                   help="episodes per policy and scenario (default 5)")
    fleet_options.add_horizon(p)
    p.add_argument("--out", required=True, metavar="PATH", help="writes PATH.md and PATH.json")
    p.add_argument("--with", dest="earlier", type=Path, metavar="JSON",
                   help="also count the policies of an earlier comparison (same seeds and episodes)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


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


def run_folders(runs: Path, groups: list[str]) -> list[tuple[str, int, Path]]:
    """(group, training seed, policy folder) of every run under ``runs`` in one of ``groups``."""
    if not runs.is_dir():
        raise CommandError(f"--runs {runs}: no such folder")
    found = []
    for d in sorted(runs.iterdir()):
        m = re.fullmatch(r"(.+)_s(\d+)", d.name)
        if m and m.group(1) in groups and (d / "policy" / "policy.json").exists():
            found.append((m.group(1), int(m.group(2)), d / "policy"))
    return found


# -- single policies and controllers (--entry) ----------------------------------------------------

# The measures of the entries' table, as the comparison with the classical controllers asks.
ENTRY_MEASURES = ("outflow_veh_per_hour", "system_mean_speed", "insertion_backlog", "mean_speed")
LOWER_IS_BETTER = {"insertion_backlog"}


def parse_entries(texts: list[str], scenarios: list[str]) -> dict[str, dict[str, str]]:
    """LABEL -> {scenario: what}, in the order the labels first appear; refuses what is malformed."""
    entries: dict[str, dict[str, str]] = {}
    scoped = []
    for text in texts:
        left, eq, what = text.partition("=")
        label, at, scen = left.rpartition("@") if "@" in left else (left, "", "")
        label, what = label.strip(), what.strip()
        if not (eq and label and what):
            raise CommandError(f"--entry {text!r}: not LABEL=WHAT or LABEL@SCENARIO=WHAT")
        if at:
            if scen not in scenarios:
                raise CommandError(f"--entry {text!r}: {scen!r} is not one of --scenarios ({', '.join(scenarios)})")
            scoped.append((label, scen, what))
            entries.setdefault(label, {})
        else:
            if label in entries and entries[label]:
                raise CommandError(f"--entry {text!r}: {label!r} is given twice")
            entries[label] = {sc: what.replace("{scenario}", sc) for sc in scenarios}
    for label, scen, what in scoped:
        entries[label][scen] = what.replace("{scenario}", scen)
    return entries


def load_entry(what: str):
    """A ControllerSpec or a validated Policy (CommandError with the reason)."""
    from avfleet.agent_cmd import parse_controller
    from fleet_control.classical import is_spec
    from fleet_policy import ActionSpec, CheckpointError, load_checkpoint
    from training.envs import EnvSpec

    if is_spec(what):
        return parse_controller(what)
    spec = EnvSpec("merge2")  # every merge scenario has the same features and bounds
    try:
        return load_checkpoint(what, expected_spec=spec.feature_names(),
                               expected_action=ActionSpec(*spec.accel_bounds()))
    except CheckpointError as e:
        raise CommandError(str(e)) from None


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


def run_entries(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from fleet_control.classical import ControllerSpec
    from fleet_control.comms import CommConfig
    from merge_scenario import get_scenario, run_idm
    from training.envs import EnvSpec
    from training.evaluate import evaluate

    scenarios = args.scenarios.split(",")
    fleet_options.check_seeds(args)
    entries = parse_entries(args.entry, scenarios)
    if args.default is not None and args.default not in entries:
        raise CommandError(f"--default {args.default!r} is not an --entry label ({', '.join(entries)})")
    loaded = {what: load_entry(what) for per in entries.values() for what in per.values()}  # refused before any run
    out = Path(args.out)
    seeds = [args.seed + i for i in range(args.episodes)]
    results: dict = {"seed": args.seed, "episodes": args.episodes, "horizon": args.horizon, "idm": {}, "entries": []}
    runs = sum(len(per) for per in entries.values())
    with tqdm(total=len(scenarios) + runs, unit="evaluation", desc="compare", disable=args.no_progress) as bar:
        for scen in scenarios:
            try:
                cfg = get_scenario(scen, **_horizon(args))
            except ValueError as e:
                raise CommandError(str(e)) from None
            idm = report.episodes_result(scen, "idm", cfg.to_dict(), run_idm(cfg, seeds))
            results["idm"][scen] = {k: idm[k] for k in (*ENTRY_MEASURES, "ci95", "collisions")}
            bar.update(1)
            for label, per in entries.items():
                if scen not in per:
                    continue
                driver = loaded[per[scen]]
                rule = isinstance(driver, ControllerSpec)
                fleet = (20, CommConfig()) if rule or driver.arch == "attention" else None
                bar.set_postfix_str(f"{label} on {scen}")
                r = evaluate(driver, EnvSpec(scen, _horizon(args)), args.episodes, args.seed, fleet=fleet)
                results["entries"].append({
                    "label": label, "scenario": scen, "what": per[scen], "kind": driver.kind if rule else "policy",
                    "arch": r["controller"], "policy_hash": r["policy_hash"], "evaluation": r["evaluation"],
                    **{k: r[k] for k in ENTRY_MEASURES}, "ci95": {k: r["ci95"][k] for k in ENTRY_MEASURES},
                    "collisions": r["collisions"],
                    "values": {k: [e[k] for e in r["episodes"]] for k in ENTRY_MEASURES}})
                bar.update(1)
    lines = entry_table_lines(results, list(entries), scenarios)
    if args.default is not None:
        lines += default_tests(results, args.default, scenarios)
    report.write_json(out.with_suffix(".json"), results)
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {out.with_suffix('.md')} and {out.with_suffix('.json')}")
    return 0


def _horizon(args: argparse.Namespace) -> dict:
    return {} if args.horizon is None else {"horizon": args.horizon}


def run(args: argparse.Namespace) -> int:
    if args.entry:
        return run_entries(args)
    if args.default is not None:
        raise CommandError("--default needs --entry")
    return run_groups(args)


def run_groups(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from fleet_control.comms import CommConfig
    from fleet_policy import ActionSpec, CheckpointError, load_checkpoint
    from merge_scenario import get_scenario, run_idm
    from training.envs import EnvSpec
    from training.evaluate import evaluate

    groups, scenarios = args.groups.split(","), args.scenarios.split(",")
    fleet_options.check_seeds(args)
    folders = run_folders(Path(args.runs), groups)
    if not folders and not args.earlier:
        raise CommandError(f"no run folder <group>_s<seed>/policy of {', '.join(groups)} under {args.runs}")
    out = Path(args.out)
    seeds = [args.seed + i for i in range(args.episodes)]
    results: dict = {"seed": args.seed, "episodes": args.episodes, "idm": {}, "policies": []}
    with tqdm(total=len(scenarios) * (1 + len(folders)), unit="evaluation", desc="compare",
              disable=args.no_progress) as bar:
        for scen in scenarios:
            try:
                cfg = get_scenario(scen, **_horizon(args))
            except ValueError as e:
                raise CommandError(str(e)) from None
            idm = report.episodes_result(scen, "idm", cfg.to_dict(), run_idm(cfg, seeds))
            results["idm"][scen] = {k: idm[k] for k in (*MEASURES, "collisions")}
            bar.update(1)
        earlier = earlier_policies(args.earlier, results) if args.earlier else []
        for group, train_seed, policy_dir in folders:
            spec = EnvSpec(scenarios[0])  # every merge scenario has the same features and bounds
            try:
                policy = load_checkpoint(policy_dir, expected_spec=spec.feature_names(),
                                         expected_action=ActionSpec(*spec.accel_bounds()))
            except CheckpointError as e:
                raise CommandError(str(e)) from None
            fleet = (20, CommConfig()) if policy.arch == "attention" else None
            for scen in scenarios:
                r = evaluate(policy, EnvSpec(scen, _horizon(args)), args.episodes, args.seed, fleet=fleet)
                results["policies"].append({"group": group, "train_seed": train_seed, "scenario": scen,
                                            "policy_hash": r["policy_hash"], "evaluation": r["evaluation"],
                                            **{k: r[k] for k in (*MEASURES, "collisions")}})
                bar.set_postfix_str(f"{group}_s{train_seed} on {scen}")
                bar.update(1)
    now = {(p["group"], p["train_seed"]) for p in results["policies"]}
    kept = [p for p in earlier if p["group"] in groups and (p["group"], p["train_seed"]) not in now]
    results["policies"] += kept
    if args.earlier:
        results["with"] = {"path": str(args.earlier), "policies": len(kept)}
    lines = table_lines(results, groups, scenarios)
    report.write_json(out.with_suffix(".json"), results)
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {out.with_suffix('.md')} and {out.with_suffix('.json')}")
    return 0
