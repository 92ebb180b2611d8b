"""`avfleet bag info|metrics DIR`: what a recorded fleet bag holds, and its episodes re-simulated.

    avfleet run --record runs/bag ...            # or avfleet bridge --record
    avfleet bag info runs/bag
    avfleet bag metrics runs/bag [--key-file KEY] [--results runs/x/results.json]

`metrics` replays each recorded episode's commands into a fresh simulation of the recorded
scenario and seed: the commands the bridge's rules accept (the first valid one per slot and step,
for the vehicle the roster binds; with --key-file, only authentic ones) drive their AVs, IDM the
rest. In lockstep without loss that is the episode the fleet drove, so its metrics equal the run's.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict

from fleet_contract import report
from fleet_launch import fleet_options


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bag", help="inspect a recorded fleet bag, or re-simulate its episodes")
    bag_sub = p.add_subparsers(dest="bag_command", metavar="WHAT", required=True)
    info = bag_sub.add_parser("info", help="topics, types, counts, rates, episodes and policies of a bag")
    info.add_argument("path", metavar="DIR")
    info.add_argument("--json", metavar="PATH", help="also write the answer as JSON")
    info.set_defaults(func=run_info)
    metrics = bag_sub.add_parser("metrics", help="the episode metrics recomputed from the recorded commands")
    metrics.add_argument("path", metavar="DIR")
    metrics.add_argument("--key-file", metavar="PATH", help="count only commands authentic under this fleet key")
    metrics.add_argument("--results", metavar="PATH", help="a run's results.json (or bridge.json) to compare with")
    metrics.add_argument("--json", metavar="PATH", help="also write the answer as JSON")
    metrics.set_defaults(func=run_metrics)


def run_info(args: argparse.Namespace) -> int:
    fleet_options.json_path(args.json)
    info = fleet_options.open_bag(args.path)
    run = info["run"]
    print(f"{info['path']}: {info['messages']} messages over {info['duration_s']:.1f} s; scenario "
          f"{run['scenario']['name']}, namespace {run['namespace']}, episodes {info['episodes']} "
          f"(seeds {[e['seed'] for e in run['episodes']]})")
    width = max(len(t) for t in info["topics"])
    for topic, t in sorted(info["topics"].items()):
        rate = "" if t["rate_hz"] is None else f"{t['rate_hz']:8.1f} Hz"
        print(f"  {topic:<{width}}  {t['type']:<26} {t['count']:7d}  {rate}")
    print("policies that sent commands: " + ", ".join(f"{h} ({n})" for h, n in info["policies"].items()))
    if args.json:
        report.write_json(args.json, info)
    return 0


def replayed_episode(run: dict, episode: dict, messages: dict, keys) -> dict:
    """One recorded episode re-simulated with its accepted commands; its metrics."""
    from merge_scenario import ACCEL_BOUNDS, MergeSimulation, get_scenario
    from sumo_bridge_node.inbox import CommandGate, CommandInbox

    cfg = get_scenario(run["scenario"]["name"], **{k: v for k, v in run["scenario"].items() if k != "name"})
    rosters, commands = messages["rosters"], messages["commands"]
    gate = CommandGate(keys) if keys is not None else None
    sim = MergeSimulation(cfg)
    try:
        sim.reset(episode["seed"])
        done, applied = False, 0
        while not done:
            step = sim.step_index
            bindings = rosters.get((episode["episode"], step), {})
            inbox = CommandInbox(ACCEL_BOUNDS)
            inbox.open(episode["episode"], step, bindings, 0.0)
            for slot, c in commands.get((episode["episode"], step), []):
                if gate is None or gate.check(slot, c) is None:
                    inbox.offer(slot, c.episode, c.step, c.vehicle_id, c.accel, c.policy_hash, c.neighbours_used, 0.0)
            applied += len(inbox.accepted)
            done = sim.step(inbox.actions()).done
        return {"episode": episode["episode"], "seed": episode["seed"], **sim.metrics().to_dict(),
                "commands_applied": applied}
    finally:
        sim.close()


def run_metrics(args: argparse.Namespace) -> int:
    import json

    from fleet_bags import read_messages
    from fleet_launch.commandline import CommandError
    from merge_scenario.metrics import METRIC_KEYS

    fleet_options.json_path(args.json)
    info = fleet_options.open_bag(args.path)
    run = info["run"]
    keys = fleet_options.fleet_keys(args) if args.key_file else None
    messages = {"rosters": {}, "commands": defaultdict(list)}
    for topic, _, msg in read_messages(args.path):
        kind = info["topics"][topic]["type"]
        if kind == "av_msgs/msg/FleetRoster":
            messages["rosters"][(int(msg.episode), int(msg.step))] = {int(e.slot): e.vehicle_id for e in msg.entries}
        elif kind == "av_msgs/msg/AccelCmd":
            slot = int(topic.rsplit("/slot_", 1)[1].split("/")[0])
            messages["commands"][(int(msg.episode), int(msg.step))].append((slot, msg))
    episodes = [replayed_episode(run, e, messages, keys) for e in run["episodes"]]
    out = {"bag": args.path, "episodes": episodes}
    if args.results:
        try:
            ref = {e["episode"]: e for e in json.loads(open(args.results).read())["episodes"]}
        except (OSError, ValueError, KeyError) as e:
            raise CommandError(f"--results {args.results}: {e}") from None
        diffs = {e["episode"]: {k: (e[k], ref[e["episode"]][k]) for k in METRIC_KEYS
                                if e[k] != ref.get(e["episode"], {}).get(k)} for e in episodes}
        out["differences"] = diffs
        out["equal"] = not any(diffs.values())
    print(report.episode_table(episodes, [("cmds applied", "commands_applied")]))
    if "equal" in out:
        print("the recorded episodes reproduce the run's metrics exactly" if out["equal"] else
              "differences from the run's results: " + json.dumps(out["differences"]), file=sys.stdout)
    if args.json:
        report.write_json(args.json, out)
    return 0 if out.get("equal", True) else 1
