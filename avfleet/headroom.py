"""`avfleet headroom`: what flow control can get at merge2's merge under Poisson arrivals.

    avfleet headroom --sumo-output runs/headroom [--seed 5000] [--episodes 10] \\
        [--out runs/headroom/table.md] [--json runs/headroom/headroom.json] \\
        [--upper-bound runs/merge2_global_view_s0/policy]

For each AV share of merge2's road (0.1, 0.2, 0.333, 0.4), on held-out seeds: IDM alone, IDM under
the ALINEA ramp meter (the scenario's tuned defaults), the road without the ramp's demand (its
entrance and the road without the merge's disturbance: the ceiling), every AV on the bounded IDM
(`--controller bounded-idm`: IDM's model within the AV's action bounds) and the demand, mean ± 95% CI
over the episodes and each as a ratio to IDM alone (experiments/headroom.py). Every episode's
system mean speed, mean waiting and arrivals are checked against SUMO's own summary output, which
is written under --sumo-output; a disagreement above 0.5% fails the command.

The centralised upper bound's row is a global-view policy's (``avfleet train --view global``: the
attention policy with the whole road in view), given with --upper-bound and evaluated in-process
(deterministic) on the same seeds and shares, its episodes checked against SUMO's summary alike;
without it, the row says "not yet trained". A study's [headroom] runs this command and makes its
table (docs/RESULTS.md's is studies/ablation.toml's).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fleet_launch import fleet_options


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("headroom", help="the headroom at merge2's merge under Poisson arrivals: IDM, IDM + "
                                        "ALINEA, the road without the ramp, the bounded IDM, the demand",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=fleet_options.bounded_int(0, fleet_options.SEED_MAX), default=5000,
                   help="first held-out traffic seed (default 5000)")
    p.add_argument("--episodes", type=fleet_options.bounded_int(1), default=10, help="episodes per row (default 10)")
    p.add_argument("--sumo-output", required=True, metavar="DIR",
                   help="where SUMO's outputs of every episode are written (and checked against)")
    p.add_argument("--out", metavar="MD", help="write the table as Markdown")
    p.add_argument("--json", metavar="PATH", help="also write every row's figures as JSON")
    p.add_argument("--upper-bound", metavar="CHECKPOINT",
                   help="a global-view policy (avfleet train --view global) whose in-process evaluation fills the "
                        "centralised upper bound's row (default: the row says 'not yet trained')")
    p.set_defaults(func=cmd_headroom)


def cmd_headroom(args: argparse.Namespace) -> int:
    from experiments import headroom
    from fleet_contract import report

    fleet_options.check_seeds(args)
    folder = fleet_options.output_dir(args.sumo_output, "--sumo-output")
    if args.out:
        fleet_options.output_dir(str(Path(args.out).absolute().parent), "--out")
    fleet_options.json_path(args.json)
    seeds = [args.seed + i for i in range(args.episodes)]
    upper = None if args.upper_bound is None else _upper_bound(args.upper_bound)  # refused before any episode
    results: dict = {}
    for share, label, cfg, sub in headroom.row_configs():
        _put(results, share, label, headroom.measure, cfg, seeds, folder / sub)
    for share in headroom.SHARES:
        _put(results, share, headroom.BOUNDED_IDM, headroom.measure_bounded_idm, share, seeds,
             folder / headroom.folder_of(share, headroom.BOUNDED_IDM))
    if upper is not None:
        for share in headroom.SHARES:
            _put(results, share, headroom.UPPER_BOUND, headroom.measure_policy, upper, share, seeds,
                 folder / headroom.folder_of(share, headroom.UPPER_BOUND))
    lines = headroom.table(results, headroom.demand(), seeds, None if upper is None else upper.policy_hash)
    print("\n".join(lines))
    if args.out:
        Path(args.out).write_text("\n".join(lines) + "\n")
    if args.json:
        report.write_json(args.json, {"seeds": seeds, "alinea": headroom.alinea_settings(),
                                      "results": {str(s): r for s, r in results.items()},
                                      **({} if upper is None else {"upper_bound": {
                                          "checkpoint": args.upper_bound, "policy_hash": upper.policy_hash,
                                          "trained_on": upper.training.get("scenario"),
                                          "steps": upper.training.get("steps")}}),
                                      "command": " ".join(["avfleet", *sys.argv[1:]])})
    return 0


def _put(results: dict, share: float, label: str, measure, *args) -> None:
    """One row, ``measure(*args)``, into ``results``; a figure SUMO's summary disagrees with fails the command."""
    from experiments import headroom
    from fleet_launch.commandline import CommandError

    try:
        row = measure(*args)
    except headroom.SummaryMismatch as e:
        raise CommandError(str(e)) from None
    results.setdefault(share, {})[label] = row
    print(f"share {share} {label}: {row['outflow_veh_per_hour']:.0f} veh/h", file=sys.stderr, flush=True)


def _upper_bound(path: str):
    """The global-view policy at ``path``, or a CommandError naming --upper-bound."""
    from fleet_launch.commandline import CommandError
    from fleet_policy import ActionSpec, CheckpointError
    from merge_scenario import ACCEL_BOUNDS, FEATURE_NAMES
    from training.global_view import load_policy

    try:
        policy = load_policy(path, expected_spec=FEATURE_NAMES, expected_action=ActionSpec(*ACCEL_BOUNDS))
    except CheckpointError as e:
        raise CommandError(f"--upper-bound: {e}") from None
    if policy.config.view != "global":
        raise CommandError(f"--upper-bound {path}: a {policy.config.view}-view policy; the centralised upper bound "
                           "is a global-view one (avfleet train --view global)")
    return policy
