"""The options of a fleet's processes: the launcher's (`avfleet run`, the `Fleet` API's keywords), the
bridge's and the controllers'. The launcher passes each child the options its own schema declares
(``fleet_options.forward``), so a fleet started by hand with the same flags behaves as one the
launcher starts."""

from __future__ import annotations

import argparse

from fleet_launch import drivers, fleet_options


def parse_slots(text: str) -> list[int]:
    """'3' -> [3]; '0-3' -> [0, 1, 2, 3]; '1,4,6-7' -> [1, 4, 6, 7]."""
    slots: list[int] = []
    try:
        for part in text.split(","):
            lo, _, hi = part.partition("-")
            slots.extend(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a slot list: {text!r} (e.g. 3, 0-19, 1,4,6-7)") from None
    if not slots or min(slots) < 0 or len(set(slots)) != len(slots):
        raise argparse.ArgumentTypeError(f"not a slot list: {text!r}")
    return slots


def add_agent_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--slot", type=parse_slots, required=True, metavar="SLOTS",
                   help="slot, range or list of slots to control (e.g. 3, 0-19)")
    fleet_options.add_fleet(p)
    fleet_options.add_agent(p)
    drivers.add_controller(p)
    # A rule-based controller reads gaps in metres and acts per control step: it needs the
    # bridge's scenario (network length, step length). A policy ignores these.
    fleet_options.add_scenario(p, episodes=None, seed_help="the bridge's; a controller does not use it")
    p.add_argument("--bridge-gone-timeout", type=fleet_options.non_negative_float, default=10.0, metavar="S",
                   help="exit (code 3) when the bridge has been gone this long; 0 waits for a new bridge "
                        "(default 10 s; a killed bridge stays visible for its 20 s DDS lease first)")
    p.add_argument("--log-dir", help="ROS_LOG_DIR for this process")
    p.add_argument("--rejoin", action="store_true",
                   help="this process replaces a controller that died: send no command before the fleet's signed state "
                        "is heard (IDM drives its vehicle meanwhile), so as to drive the policy the fleet drives now, "
                        "a swapped one included (avfleet run restarts controllers with it)")
    fleet_options.add_network(p)
    fleet_options.add_roadside(p, unit=False)
    p.add_argument("--stats", metavar="PATH", help="on exit, write the delivered-message counts as JSON")


def add_bridge_arguments(p: argparse.ArgumentParser) -> None:
    fleet_options.add_scenario(p)
    fleet_options.add_fleet(p)
    fleet_options.add_bridge(p)
    p.add_argument("--no-wait", action="store_true", help="start stepping without waiting for controllers")
    p.add_argument("--out", default="runs/bridge", help="directory for bridge.json (default runs/bridge)")
    p.add_argument("--progress", action="store_true",
                   help="print machine-readable 'progress EPISODE STEP' lines on stdout (for the launcher)")
    p.add_argument("--supervised", action="store_true",
                   help="read the launcher's news of dead and restarted controllers on stdin (for avfleet run)")
    p.add_argument("--json", metavar="PATH", help="also write the results to PATH")
    p.add_argument("--sumo-output", metavar="DIR",
                   help="write SUMO's summary, tripinfo and fcd outputs of each episode under DIR")
    fleet_options.add_record(p)
    fleet_options.add_network(p)
    fleet_options.add_roadside(p, unit=True)


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    fleet_options.add_scenario(p)
    fleet_options.add_fleet(p, namespace_default="a new /fleet_<8 hex digits> for each run")
    fleet_options.add_bridge(p)
    fleet_options.add_agent(p)
    drivers.add_controller(p)
    p.add_argument("--mode", choices=["processes", "threads"], default="processes",
                   help="controller nodes in OS processes of their own (default), or all nodes in one process")
    p.add_argument("--nodes-per-process", type=fleet_options.bounded_int(1), metavar="K",
                   help="processes mode: K controller nodes in each of ceil(pool/K) processes, so a large "
                        f"fleet uses every core within the {fleet_options.PROCESS_MAX} processes a domain has "
                        "room for (default 1)")
    p.add_argument("--out", help="directory for logs and results (default runs/run-<time>)")
    p.add_argument("--json", metavar="PATH", help="also write the results to PATH")
    fleet_options.add_outputs(p)
    fleet_options.add_record(p)
    fleet_options.add_roadside(p, unit=True)
