"""`avfleet keygen`: write a new fleet key, for fleets whose parts are started by hand.

    avfleet keygen fleet.key
    avfleet bridge --key-file fleet.key ...; avfleet agent --key-file fleet.key ...

The file holds 32 random bytes in hex, mode 0600; it is never overwritten. Everyone who can read
it can drive the fleet: give it only to the fleet's own processes (docs/SECURITY.md).
"""

from __future__ import annotations

import argparse

from fleet_contract import auth, report


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keygen", help="write a new fleet key file (mode 0600) for hand-started fleets")
    p.add_argument("path", metavar="PATH", help="the key file to create (refused if it exists)")
    p.add_argument("--json", metavar="PATH", help="also write where the key went (never the key) as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from fleet_launch.commandline import CommandError

    try:
        path = auth.write_key_file(args.path)
    except auth.AuthError as e:
        raise CommandError(str(e)) from None
    print(f"fleet key written to {path} (mode 0600); pass it to every part with --key-file {path}")
    if args.json:
        report.write_json(args.json, {"key_file": str(path.absolute()), "mode": "0600"})
    return 0
