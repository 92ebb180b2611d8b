"""`avfleet run`: a full decentralised fleet — the bridge plus one controller node per slot.

    avfleet run --scenario merge2 --pool 20 --mode processes --episodes 1 --seed 0 --out runs/fleet

The fleet is ``fleet_launch.Fleet``; this command adds the progress bar, the signal handling and
the printed summary. On exit or Ctrl-C it stops every child by its PID. Logs and results stay in
``--out``: ``bridge.log``, ``agent_<slot>.log``, ``bridge/bridge.json``, ``results.json``.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from fleet_contract import report
from fleet_launch import Fleet, FleetError, process_options


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run a decentralised fleet episode (bridge + controller nodes)")
    process_options.add_run_arguments(p)
    p.set_defaults(func=run)


def _print_summary(res: dict, out: Path) -> None:
    print(report.episode_table(res["episodes"], [("cmds applied", "commands_applied"),
                                                 ("cmds missing", "commands_missing"),
                                                 ("AVs on IDM", "avs_uncontrolled")]))
    for e in res["episodes"]:
        spans = "; ".join(f"{p['policy_hash']} steps {p['first_step']}-{p['last_step']}" for p in e["policies"])
        print(f"episode {e['episode']}: policies used: {spans or 'none (no AV was controlled)'}")
    lat = res["control_latency_ms"]
    fmt = lambda v: "n/a" if v is None else f"{v:.2f}"  # noqa: E731
    ratio = res["delivered_ratio"]
    slips = f" (clock slipped {res['clock_slips']} times)" if res["clock_slips"] else ""
    hybrid = res["mode"] == "processes" and res["nodes_per_process"] > 1
    per = f" ({res['nodes_per_process']} nodes per process)" if hybrid else ""
    print(f"mode {res['mode']}{per}, {res['sync']}{slips}, pool {res['pool']}, policy {res['policy_hash']}; "
          f"comms: {res['comm']}, delivered {'n/a' if ratio is None else f'{ratio:.3f}'}")
    print(f"outflow {res['outflow_veh_per_hour']:.0f} veh/h, system speed {res['system_mean_speed']:.2f} m/s, "
          f"backlog {res['insertion_backlog']:.1f}, mean speed {res['mean_speed']:.2f} m/s, "
          f"return {res['return']:.1f}; control latency p50 {fmt(lat['p50'])} ms, p99 {fmt(lat['p99'])} ms; "
          f"commands rejected {res['commands_rejected']['total']}; fleet ready in {res['fleet_ready_s']:.1f} s")
    if res["commands_rejected"]["total"] or res["messages_dropped"]["total"] or res["load_policy_refused"]["total"]:
        print("refused: " + ", ".join(f"{what} {k} {n}" for what in ("commands_rejected", "messages_dropped",
                                                                          "load_policy_refused")
                                       for k, n in res[what].items() if k != "total" and n))
    if res["gather_timeouts"]:
        print(f"{res['gather_timeouts']} AV-steps were decided after the gather timeout without every neighbour "
              "the roster listed (a loaded machine): the same seeds may give other figures; see the agent logs")
    if "x_idm" in res:
        print(report.ratio_line(res, res["idm"]))
    print(f"results and logs in {report.shown_path(out)}")


class Stopped(Exception):
    """SIGTERM or SIGHUP reached the launcher."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _stop_on_signal(signum, frame):
    raise Stopped(signum)


def run(args: argparse.Namespace) -> int:
    fleet = Fleet(args, progress=True)
    for sig in (signal.SIGTERM, signal.SIGHUP):  # what timeout, systemd and a closed terminal send
        signal.signal(sig, _stop_on_signal)
    try:
        fleet.start()
        print(f"avfleet run: fleet namespace {args.namespace}", file=sys.stderr)
        res = fleet.results()
    except FleetError as e:
        print(f"avfleet run: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("avfleet run: interrupted; stopping the fleet", file=sys.stderr)
        return 130
    except Stopped as e:
        print(f"avfleet run: got {signal.Signals(e.signum).name}; stopping the fleet", file=sys.stderr)
        return 128 + e.signum
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, signal.SIG_IGN)  # the stop is bounded; a second signal must not cut it short
        fleet.stop()
        for sig in (signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
    _print_summary(res, fleet.out)
    return 0
