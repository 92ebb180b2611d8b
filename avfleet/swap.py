"""`avfleet swap`: load a checkpoint or a rule-based controller into every controller of a running
fleet at one step.

    avfleet swap --policy checkpoints/merge2_attention --namespace NS --key-file KEY [--at-step K]
    avfleet swap --controller checkpoints/classical/merge2_follower_stopper.toml --namespace NS --key-file KEY

Calls the bridge's ``fleet/load_policy`` service in the fleet's namespace (``avfleet run`` prints
it), with a request authenticated by the fleet's key. Every controller validates and loads the
checkpoint; if all accept, all of them drive with it from the same step (the next one, or K),
so no step mixes two policies; if any refuses, none swaps. Prints each controller's answer.

The request names the fleet's run (read from the bridge's signed ``fleet/state``) and a deadline
(``--timeout``), so it cannot be replayed into another run or later; only an answer signed with
the fleet's key, for this request, counts: one from a stranger's server is reported and ignored.
A stop signal (INT, TERM, HUP) ends the wait cleanly (exit 130).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from fleet_contract import auth, report, rosenv, topics
from fleet_launch import drivers, fleet_options


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("swap", help="swap the policy (or rule-based controller) of every controller of a running fleet")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--policy", metavar="CKPT", help="checkpoint directory to load")
    drivers.add_controller(what)
    p.add_argument("--at-step", type=int, default=-1, metavar="K",
                   help="first step driven by the new policy (default: the next step)")
    p.add_argument("--domain-id", type=fleet_options.bounded_int(0, fleet_options.DOMAIN_ID_MAX),
                   help="ROS_DOMAIN_ID of the fleet")
    fleet_options.add_identity(p)
    fleet_options.add_network(p)
    p.add_argument("--timeout", type=fleet_options.positive_float, default=60.0,
                   help="seconds to wait for the fleet (default 60)")
    p.add_argument("--json", metavar="PATH", help="also write the answer as JSON")
    p.set_defaults(func=run)


# How long `avfleet swap` waits for an authentic answer before sending the same request again.
RESEND_S = 2.0
STRANGER = "an answer not signed by the fleet was ignored: a stranger's server on {}"


def run(args: argparse.Namespace) -> int:
    from rclpy.executors import ExternalShutdownException

    path = _checkpoint(args)
    fleet_options.apply_domain_id(args)
    keys = fleet_options.fleet_keys(args)
    context = rosenv.init(peers=args.peers)
    try:
        answer, elapsed = _ask_fleet(args, keys, path, context)
    except ExternalShutdownException:
        raise KeyboardInterrupt from None  # a stop signal before ours were in place: the same clean stop
    print(answer.message)
    print(f"swap {'accepted' if answer.success else 'REFUSED'} in {elapsed * 1e3:.0f} ms")
    if args.json:
        report.write_json(args.json, {"success": answer.success, "policy_hash": answer.policy_hash,
                                      "message": answer.message, "elapsed_ms": elapsed * 1e3})
    return 0 if answer.success else 1


def _checkpoint(args: argparse.Namespace) -> str:
    """What every controller is to load, as they resolve it (an absolute path, or a controller spec)."""
    from fleet_launch.commandline import CommandError

    if args.controller is not None:
        from fleet_control.classical import SPEC_SUFFIXES
        from fleet_launch.drivers import parse_controller

        spec = parse_controller(args.controller)  # refused here, before the fleet is asked
        # A spec file is read by each controller (its [tuned] table with it): give them an absolute path.
        text = args.controller.strip()
        return str(Path(text).resolve()) if text.endswith(SPEC_SUFFIXES) else spec.describe()
    if not args.policy.strip():
        raise CommandError("--policy: empty; name the checkpoint to load")
    return str(Path(args.policy).resolve())  # controllers resolve the path themselves: an absolute one


def _ask_fleet(args: argparse.Namespace, keys: auth.FleetKeys, path: str, context):
    """The fleet's authentic answer to a signed request for ``path``, and how long it took."""
    import rclpy
    from av_msgs.srv import LoadPolicy

    node = rclpy.create_node("avfleet_swap", namespace=args.namespace or "/", context=context)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    rosenv.defer_stop_signals()  # a stop signal ends the wait between callbacks: no traceback
    executor.add_node(node)
    try:
        deadline = time.monotonic() + args.timeout
        run_id = _fleet_run(node, executor, keys, deadline, args.timeout)
        client = node.create_client(LoadPolicy, topics.LOAD_POLICY)
        request = auth.sign_request(keys, client.service_name, LoadPolicy.Request(path=path, at_step=args.at_step),
                                    run_id, auth.deadline_ns(args.timeout))
        t0 = time.perf_counter()
        answer = _call(client, executor, keys, request, deadline, args.timeout)
        return answer, time.perf_counter() - t0
    finally:
        executor.shutdown()
        node.destroy_node()
        context.try_shutdown()


def _fleet_run(node, executor, keys: auth.FleetKeys, deadline: float, timeout: float) -> str:
    """The run id of the fleet in the node's namespace, from the newest state its bridge signed."""
    from av_msgs.msg import FleetState

    from fleet_launch.commandline import CommandError

    gate = auth.RequestGate(keys)
    strangers = []

    def heard(state) -> None:
        if not auth.state_is_authentic(keys, state):
            strangers.append(state)
        gate.observe(state)

    sub = node.create_subscription(FleetState, topics.STATE, heard, topics.state())
    while gate.run_id is None:
        if time.monotonic() > deadline:
            seen = (f"; {len(strangers)} state(s) not signed with this key were heard (another fleet's key?)"
                    if strangers else "")
            raise CommandError(f"no fleet answers on {sub.topic_name} (domain {os.environ.get('ROS_DOMAIN_ID')}): "
                               f"no state signed with this key within {timeout:.0f} s{seen}")
        rosenv.spin_once(executor, 0.1)
    return gate.run_id


def _call(client, executor, keys: auth.FleetKeys, request, deadline: float, timeout: float):
    """Send ``request`` until an answer signed by the fleet comes back: the same request again every
    RESEND_S (a server discovered may still lose its answer; the bridge answers a re-sent request
    from its cache). Answers without a valid MAC are a stranger's: said once, ignored."""
    from fleet_launch.commandline import CommandError

    futures, sent, strangers = [], -float("inf"), 0
    while time.monotonic() < deadline:
        if time.monotonic() - sent >= RESEND_S:
            futures.append(client.call_async(request))
            sent = time.monotonic()
        rosenv.spin_once(executor, 0.1)
        for future in [f for f in futures if f.done()]:
            futures.remove(future)
            answer = future.result()
            if auth.reply_is_authentic(keys, client.service_name, request, answer):
                return answer
            strangers += 1
            if strangers == 1:
                print(f"avfleet swap: {STRANGER.format(client.service_name)}", file=sys.stderr)
    why = f"; {STRANGER.format(client.service_name)} ({strangers} such answers)" if strangers else ""
    raise CommandError(f"the fleet did not answer within {timeout:.0f} s{why}")
