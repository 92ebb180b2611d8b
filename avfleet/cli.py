"""The ``avfleet`` command line: one entry point, one subcommand per job.

Each subcommand lives in the module that owns its job and exposes ``register(subparsers)``;
heavy imports (torch, libsumo, rclpy) happen inside the command, so ``avfleet --help`` is fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Modules that contribute subcommands, in the order `avfleet --help` lists them.
COMMAND_MODULES = [
    "avfleet.doctor",
    "avfleet.launch",
    "sumo_bridge_node.bridge_main",
    "sumo_bridge_node.commands",
    "av_agent_node.agent_main",
    "avfleet.swap",
    "avfleet.sweep",
    "training.cli",
]


class CommandError(Exception):
    """A user-facing failure: printed as one line, exit code 2."""


def parse_sets(items: list[str]) -> dict:
    """``--set FIELD=VALUE`` options to a dict; VALUE is JSON when it parses as JSON, else a string."""
    import json

    out = {}
    for item in items:
        if "=" not in item:
            raise CommandError(f"--set expects FIELD=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="avfleet",
        description="Decentralised attention-policy control of AVs on the merge benchmark.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CommandError as e:
        print(f"avfleet {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"avfleet {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    # Run the imported module's main, not this __main__ copy: the commands raise (and this must
    # catch) avfleet.cli.CommandError, a different class from __main__.CommandError.
    from avfleet.cli import main as _main

    sys.exit(_main())
