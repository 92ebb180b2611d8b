"""The ``avfleet`` command line: one entry point, one subcommand per job.

Each subcommand lives in a module of this package that exposes ``register(subparsers)``; heavy
imports (torch, libsumo, rclpy) happen inside the command, so ``avfleet --help`` is fast.
"""

from __future__ import annotations

import argparse
import sys

from avfleet import (
    agent_cmd,
    bag_cmd,
    bench,
    bridge_cmd,
    check,
    compare,
    doctor,
    headroom,
    keygen,
    launch,
    replay,
    scenario_cmds,
    study,
    swap,
    sweep,
    train_cmds,
    tune,
    tune_alinea,
)
from fleet_contract.rosenv import RosEnvError
from fleet_launch.commandline import CommandError

# Modules that contribute subcommands, in the order `avfleet --help` lists them.
COMMAND_MODULES = [doctor, launch, bridge_cmd, scenario_cmds, agent_cmd, swap, keygen, bag_cmd, replay, sweep,
                   train_cmds, compare, check, headroom, study, tune, tune_alinea, bench]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="avfleet",
        description="Decentralised attention-policy control of AVs on the merge benchmark.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMAND_MODULES:
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CommandError, RosEnvError) as e:
        print(f"avfleet {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"avfleet {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
