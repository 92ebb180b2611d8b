"""`avfleet compare`: trained checkpoints against the IDM baseline and each other, on held-out seeds.

    avfleet compare --runs checkpoints/flow/merge2_2700k --groups merge2_attention,merge2_mlp \\
        --scenarios merge0,merge1,merge2 --seed 1000 --episodes 5 --out docs/figures/eval_table

Every ``<group>_s<seed>/policy`` under --runs whose group is named in --groups is evaluated
(deterministic: the Gaussian mean) on each of --scenarios, on traffic seeds seed..seed+episodes-1,
which no training run used (training seeds start at 10^8); the IDM baseline runs on the same
seeds. Attention policies decide per vehicle, as the ROS fleet does; the MLP is centralised, as is
a global-view policy (the centralised upper bound, ``avfleet train --view global``). Where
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
        --entry "attention default=checkpoints/demand/merge2_attention_s0/policy" \
        --entry "attention default@merge0=checkpoints/merge0_attention" \
        --default "attention default" --out docs/figures/classical_table

WHAT is a checkpoint or a controller spec; ``{scenario}`` in it is the scenario evaluated, and
``LABEL@SCENARIO=WHAT`` gives that scenario its own. On each scenario, Welch's t and the
Mann-Whitney U test compare ``--default`` with the best controller on each measure (the highest
mean; the lowest backlog), over the episodes.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from experiments.comparison import (
    ENTRY_MEASURES,
    MEASURES,
    default_tests,
    earlier_policies,
    entry_table_lines,
    table_lines,
)
from fleet_contract import report
from fleet_launch import fleet_options
from fleet_launch.commandline import CommandError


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
    from fleet_control.classical import is_spec
    from fleet_launch.drivers import parse_controller
    from fleet_policy import ActionSpec, CheckpointError
    from training.envs import EnvSpec
    from training.global_view import load_policy

    if is_spec(what):
        return parse_controller(what)
    spec = EnvSpec("merge2")  # every merge scenario has the same features and bounds
    try:
        return load_policy(what, expected_spec=spec.feature_names(), expected_action=ActionSpec(*spec.accel_bounds()))
    except CheckpointError as e:
        raise CommandError(str(e)) from None


def decides_alone(policy) -> bool:
    """Whether each AV decides from what it hears, as the fleet runs it: a local-view attention policy
    (the MLP and a global-view policy, the centralised upper bound, decide for all AVs at once)."""
    return policy.arch == "attention" and policy.config.view == "local"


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
                fleet = (20, CommConfig()) if rule or decides_alone(driver) else None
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
    from fleet_policy import ActionSpec, CheckpointError
    from merge_scenario import get_scenario, run_idm
    from training.envs import EnvSpec
    from training.evaluate import evaluate
    from training.global_view import load_policy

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
                policy = load_policy(policy_dir, expected_spec=spec.feature_names(),
                                     expected_action=ActionSpec(*spec.accel_bounds()))
            except CheckpointError as e:
                raise CommandError(str(e)) from None
            fleet = (20, CommConfig()) if decides_alone(policy) else None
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
