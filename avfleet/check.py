"""`avfleet check`: the bundled default policies against their targets, on held-out traffic.

    avfleet check [--seed 5000] [--episodes 10] [--via eval,run] [--merge2 CKPT] [--merge0 CKPT] \\
        [--set FIELD=VALUE ...] [--horizon STEPS] [--out docs/figures/targets] [--json PATH]
    avfleet check --traffic random [--merge2 CKPT] [--reference CKPT] [--headroom JSON] \\
        [--seed 5000] [--episodes 10] [--via eval,run] [--out docs/figures/traffic_targets] [--json PATH]

The periodic check (the default) holds the policies trained on Flow's periodic inflows to their own
targets: the periodic merge2 default (checkpoints/demand/merge2_attention_s0/policy, the bundled
default before random traffic) and the merge0 default. Each runs on its own scenario with `avfleet
eval` (in-process, each AV deciding alone as the fleet does) and `avfleet run` (the ROS fleet,
lockstep, no loss), and on the other scenarios (cross-context) with `avfleet eval`; every result
carries `--vs-idm`, the IDM baseline on the same seeds. `--set` changes a field of every scenario,
policy and IDM alike (`--set inflow_process=poisson`: Poisson arrivals instead of Flow's periodic
inflows). Prints every target with its measured value and PASS or FAIL (the targets:
experiments/targets.py); `--out PREFIX` writes PREFIX.md and PREFIX.json. Exits 0 when every target
is met, 1 when one is missed.

`--traffic random` checks the bundled default (or --merge2) against the targets on random traffic instead
(experiments/traffic_targets.py): Poisson arrivals at AV shares 0.1, 0.2, 0.333 and 0.4 against IDM,
with at least half of the centralised upper bound's gain over IDM at each share (its row of the
`avfleet headroom` JSON given with --headroom, measured on the same seeds), and Flow's periodic
merge2 no worse than --reference (the default before it). A target that no AV control of that JSON
meets (the upper bound, the bounded IDM) is marked above the headroom and aimed at the headroom
instead: the policy's ratio against the best of them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from experiments import targets
from fleet_launch import fleet_options

BUNDLED = fleet_options.DEFAULT_POLICY
CHECKPOINTS = BUNDLED.parent
# The merge2 default until random traffic: Flow's periodic targets are its own, and the bundled default
# must match it on Flow's periodic merge2.
PERIODIC = CHECKPOINTS / "demand" / "merge2_attention_s0" / "policy"
HEADROOM = CHECKPOINTS.parent / "studies" / "ablation" / "headroom" / "headroom.json"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("check", help="the bundled defaults against their targets on held-out seeds (exit 1 "
                                     "when one is missed)", description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=fleet_options.bounded_int(0, fleet_options.SEED_MAX), default=5000,
                   help="first held-out traffic seed (default 5000)")
    p.add_argument("--episodes", type=fleet_options.bounded_int(1), default=10, help="episodes (default 10)")
    fleet_options.add_horizon(p)
    p.add_argument("--via", default=",".join(targets.VIAS),
                   help="how each default runs on its own scenario: eval, run or both (default eval,run)")
    p.add_argument("--merge2", metavar="CKPT",
                   help="the merge2 policy (default: with --traffic periodic the periodic default "
                        f"{PERIODIC.relative_to(CHECKPOINTS.parent)}, trained on Flow's periodic merge2; with "
                        f"--traffic random the bundled default {BUNDLED.relative_to(CHECKPOINTS.parent)})")
    p.add_argument("--merge0", default=str(CHECKPOINTS / "merge0_attention"), metavar="CKPT",
                   help="the merge0 default (default checkpoints/merge0_attention)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="a scenario field of every run, e.g. inflow_process=poisson")
    p.add_argument("--traffic", choices=("periodic", "random"), default="periodic",
                   help="periodic: every default against its own targets (default); random: the merge2 policy "
                        "against the targets on random traffic")
    p.add_argument("--reference", default=str(PERIODIC), metavar="CKPT",
                   help="with --traffic random: the policy the merge2 policy must match on Flow's periodic merge2 "
                        f"(default {PERIODIC.relative_to(CHECKPOINTS.parent)}, the default before it)")
    p.add_argument("--headroom", default=str(HEADROOM), metavar="JSON",
                   help="with --traffic random: the avfleet headroom JSON whose upper-bound rows the gains are "
                        "measured against, and whose AV-control rows (upper bound, bounded IDM) say which "
                        f"targets are above the headroom (default {HEADROOM.relative_to(CHECKPOINTS.parent)})")
    p.add_argument("--out", metavar="PREFIX", help="write PREFIX.md (the table) and PREFIX.json")
    p.add_argument("--json", metavar="PATH", help="also write every check as JSON")
    p.set_defaults(func=cmd_check)


def checked_options(args: argparse.Namespace) -> tuple[list[str], targets.Traffic, Path | None]:
    """The options refused before anything runs: --via, --set, the checkpoints, the outputs."""
    from fleet_launch.commandline import CommandError, parse_sets
    from fleet_launch.drivers import load_policy
    from merge_scenario import ScenarioError, get_scenario

    via = _vias(args.via)
    fleet_options.check_seeds(args)
    try:
        get_scenario("merge2", **parse_sets(args.set))
    except ScenarioError as e:
        raise CommandError(f"--set: {e}") from None
    load_policy(args.merge2), load_policy(args.merge0)
    if args.out:
        fleet_options.output_dir(str(Path(args.out).absolute().parent), "--out")
    fleet_options.json_path(args.json)
    traffic = targets.Traffic(args.seed, args.episodes, tuple(args.set), args.horizon)
    return via, traffic, Path(args.out) if args.out else None


def cmd_check(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from fleet_contract import report
    from fleet_launch.commandline import CommandError

    if args.traffic == "random":
        args.merge2 = args.merge2 or str(BUNDLED)
        return cmd_check_random(args)
    args.merge2 = args.merge2 or str(PERIODIC)
    via, traffic, out = checked_options(args)
    runs = targets.runs({"merge2": args.merge2, "merge0": args.merge0}, via)
    checks = []
    for trained, policy, scenario, how in tqdm(runs, desc="check", unit="run", file=sys.stderr):
        try:
            checks.append(targets.run_check(trained, policy, scenario, how, traffic, report.shown_path(policy)))
        except targets.CheckError as e:
            raise CommandError(str(e)) from None
    _report(targets.markdown(checks, traffic), targets.result_json(checks, traffic), out, args.json)
    return 1 if targets.missed(checks) else 0


def cmd_check_random(args: argparse.Namespace) -> int:
    """`--traffic random`: the merge2 policy against the targets on random traffic."""
    import json

    from tqdm import tqdm

    from experiments import traffic_targets
    from experiments.targets import CheckError
    from fleet_contract import report
    from fleet_launch.commandline import CommandError
    from fleet_launch.drivers import load_policy

    if args.set:
        raise CommandError("--set: --traffic random sets the arrivals and AV shares itself")
    if args.merge0 != str(CHECKPOINTS / "merge0_attention"):
        raise CommandError("--merge0: --traffic random checks the merge2 policy only")
    via = _vias(args.via)
    fleet_options.check_seeds(args)
    load_policy(args.merge2), load_policy(args.reference)
    held = traffic_targets.Held(args.seed, args.episodes, args.horizon)
    try:
        res = json.loads(Path(args.headroom).read_text())
    except FileNotFoundError:
        res = None  # no upper bound measured: its gain rows are missed
    except (OSError, ValueError) as e:
        raise CommandError(f"--headroom {args.headroom}: {e}") from None
    out = Path(args.out) if args.out else None
    if out:
        fleet_options.output_dir(str(out.absolute().parent), "--out")
    fleet_options.json_path(args.json)
    try:
        measured = traffic_targets.headroom_rows(res, held)
        with tqdm(total=len(traffic_targets.runs(via)), desc="check", unit="run", file=sys.stderr) as bar:
            result = traffic_targets.check(args.merge2, args.reference, via, held, measured, bar.update)
    except CheckError as e:
        raise CommandError(str(e)) from None
    result["headroom"] = report.shown_path(args.headroom) if res is not None else None
    _report(traffic_targets.markdown(result), result, out, args.json)
    return 1 if traffic_targets.missed(result) else 0


def _vias(text: str) -> list[str]:
    """--via: eval, run or both, or a CommandError."""
    from fleet_launch.commandline import CommandError

    via = [v.strip() for v in text.split(",") if v.strip()]
    if not via or set(via) - set(targets.VIAS):
        raise CommandError(f"--via {text}: give eval, run or eval,run")
    return via


def _report(lines: list[str], result: dict, out: Path | None, json_path: str | None) -> None:
    """Print the table; write it and the JSON to --out's PREFIX.md and PREFIX.json, the JSON to --json."""
    from fleet_contract import report

    print("\n".join(lines))
    if out:
        out.with_suffix(".md").write_text("\n".join(lines) + "\n")
        report.write_json(out.with_suffix(".json"), result)
    if json_path:
        report.write_json(json_path, result)
