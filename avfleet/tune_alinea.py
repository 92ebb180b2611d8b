"""`avfleet tune-alinea`: grid-search ALINEA's set point and gain on training seeds.

    avfleet tune-alinea --scenario merge2 --set inflow_process=poisson --seed 100000000 --episodes 10 \\
        [--setpoints 6,8,10,12,14,16] [--gains 35,70,140] [--json docs/figures/alinea_tuning.json]

Every (set point, gain) of the grid meters the ramp on the same training traffic seeds with the AVs
on IDM; the score is the mean of the outflow's and the system mean speed's ratios to IDM without
metering on the same seeds, as `avfleet tune` scores (experiments/alinea_grid.py). Prints the table,
best first; the scenario's defaults (`alinea_setpoint`, `alinea_gain`) are the best found.
"""

from __future__ import annotations

import argparse
import sys

from fleet_launch import fleet_options

TRAINING_SEED = 100_000_000  # training seeds start at 10^8: no held-out evaluation uses them


def values(text: str) -> tuple[float, ...]:
    """A comma list of positive numbers."""
    try:
        out = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give numbers separated by commas") from None
    if not all(v > 0 for v in out):
        raise argparse.ArgumentTypeError(f"{text!r}: every value must be positive")
    return out


def register(sub: argparse._SubParsersAction) -> None:
    from experiments.alinea_grid import GAINS, SETPOINTS

    p = sub.add_parser("tune-alinea", help="grid-search the ALINEA ramp meter's set point and gain on training seeds",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    fleet_options.add_scenario(p, episodes=10, seed_help="first training traffic seed")
    p.set_defaults(seed=TRAINING_SEED)
    next(a for a in p._actions if a.dest == "seed").help = f"first training traffic seed (default {TRAINING_SEED})"
    p.add_argument("--setpoints", type=values, default=SETPOINTS, metavar="O1,O2,...",
                   help=f"set points, %% occupancy (default {','.join(f'{v:g}' for v in SETPOINTS)})")
    p.add_argument("--gains", type=values, default=GAINS, metavar="K1,K2,...",
                   help=f"gains, veh/h per %% (default {','.join(f'{v:g}' for v in GAINS)})")
    p.add_argument("--json", metavar="PATH", help="also write every grid point as JSON")
    p.set_defaults(func=cmd_tune_alinea)


def cmd_tune_alinea(args: argparse.Namespace) -> int:
    from experiments import alinea_grid
    from fleet_contract import report

    base = fleet_options.scenario_config(args)
    fleet_options.json_path(args.json)
    seeds = [args.seed + i for i in range(args.episodes)]

    def said(row: dict) -> None:
        print(f"set point {row['alinea_setpoint']:5.1f}  gain {row['alinea_gain']:5.0f}  score {row['score']:.4f}",
              file=sys.stderr, flush=True)

    idm, rows = alinea_grid.grid(base, seeds, args.setpoints, args.gains, said)
    print(alinea_grid.table(rows))
    print(f"IDM without metering: {idm}")
    if args.json:
        report.write_json(args.json, {"scenario": base.to_dict(), "seeds": seeds, "idm": idm, "grid": rows,
                                      "command": " ".join(["avfleet", *sys.argv[1:]])})
    return 0
