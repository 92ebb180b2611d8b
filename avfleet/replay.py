"""`avfleet replay DIR`: republish a recorded bag with its timing, so that a controller can be tested
against recorded traffic.

    avfleet replay runs/bag [--rate 2] [--topics fleet/roster,av/slot_0/observation,...] [--wait-for-subscribers]

Publishes each message's recorded bytes on its recorded topic (the recorded namespace included),
spaced as recorded (``--rate`` 2 plays twice as fast). By default it plays the bridge's side
(roster, observations, the fleet's clock), not the commands: start `avfleet agent --slot K
--namespace NS --key-file KEY` (the recorded run's key, since the messages carry its MACs) and it
answers the recorded traffic as it did in the run. Plays at once, as ``ros2 bag play`` does; with
``--wait-for-subscribers``, only once every topic it plays but the clock has a subscriber (the
topics are volatile: what is published before a reader is matched never reaches it).
"""

from __future__ import annotations

import argparse
import time

from fleet_contract import report, rosenv
from fleet_contract import topics as fleet_topics
from fleet_launch import fleet_options

CLOCK_TYPE = "rosgraph_msgs/msg/Clock"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="republish a recorded bag with its timing")
    p.add_argument("path", metavar="DIR", help="a bag from --record")
    p.add_argument("--rate", type=fleet_options.positive_float, default=1.0, metavar="X",
                   help="playback speed: 2 plays twice as fast (default 1)")
    p.add_argument("--topics", metavar="T1,T2", help="the topics to play, relative to the recorded namespace or "
                                                      "absolute (default: all but the commands)")
    p.add_argument("--wait-for-subscribers", action="store_true",
                   help="start playing once every played topic but the clock has a subscriber")
    p.add_argument("--wait", type=fleet_options.positive_float, default=30.0, metavar="S",
                   help="with --wait-for-subscribers, the longest wait (default 30 s)")
    p.add_argument("--domain-id", type=fleet_options.bounded_int(0, fleet_options.DOMAIN_ID_MAX),
                   help="ROS_DOMAIN_ID to play on")
    p.add_argument("--json", metavar="PATH", help="also write what was played as JSON")
    p.set_defaults(func=run)


def _chosen(args: argparse.Namespace, info: dict) -> list[str]:
    from fleet_launch.commandline import CommandError

    ns = info["run"]["namespace"].rstrip("/")
    recorded = info["topics"]
    if not args.topics:
        return [t for t, v in recorded.items() if v["type"] != "av_msgs/msg/AccelCmd"]
    chosen = [t if t.startswith("/") else f"{ns}/{t}" for t in args.topics.split(",")]
    unknown = [t for t in chosen if t not in recorded]
    if unknown:
        raise CommandError(f"--topics: not in the bag: {', '.join(unknown)} (recorded: {', '.join(sorted(recorded))})")
    return chosen


def run(args: argparse.Namespace) -> int:
    import importlib

    import rclpy

    from fleet_bags import raw_messages

    fleet_options.json_path(args.json)
    info = fleet_options.open_bag(args.path)
    topics = _chosen(args, info)
    fleet_options.apply_domain_id(args)
    context = rosenv.init()
    node = rclpy.create_node("avfleet_replay", context=context)
    try:
        pubs = {}
        for t in topics:
            pkg, _, name = info["topics"][t]["type"].split("/")
            msg_type = getattr(importlib.import_module(f"{pkg}.msg"), name)
            # The fleet's QoS on every topic, the clock's included (rclpy's TimeSource matches it).
            pubs[t] = node.create_publisher(msg_type, t, fleet_topics.reliable())
        if args.wait_for_subscribers:
            # The clock may have no listener at all (no node on sim time)
            _wait_for_subscribers({t: p for t, p in pubs.items() if info["topics"][t]["type"] != CLOCK_TYPE},
                                  args.wait)
        played = 0
        first = t0 = None
        for topic, stamp, raw in raw_messages(args.path, set(topics)):
            if first is None:
                first, t0 = stamp, time.monotonic()
            wait = t0 + (stamp - first) / 1e9 / args.rate - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            pubs[topic].publish(raw)
            played += 1
        time.sleep(0.5)  # reliable delivery of the last messages before the writers go
    finally:
        node.destroy_node()
        context.try_shutdown()
    print(f"replayed {played} messages on {len(topics)} topics from {args.path} at {args.rate:g}x")
    if args.json:
        report.write_json(args.json, {"bag": args.path, "messages": played, "topics": topics, "rate": args.rate})
    return 0


def _wait_for_subscribers(pubs: dict, wait_s: float) -> None:
    from fleet_launch.commandline import CommandError

    deadline = time.monotonic() + wait_s
    while not all(p.get_subscription_count() for p in pubs.values()):
        if time.monotonic() > deadline:
            idle = [t for t, p in pubs.items() if not p.get_subscription_count()]
            raise CommandError(f"no subscriber within {wait_s:g} s on {', '.join(idle[:5])}")
        time.sleep(0.05)
