"""`avfleet swap`: load a checkpoint or a rule-based controller into every controller of a running
fleet at one step.

    avfleet swap --policy checkpoints/merge2_attention --namespace NS --key-file KEY [--at-step K]
    avfleet swap --controller checkpoints/classical/merge2_follower_stopper.toml --namespace NS --key-file KEY

Calls the bridge's ``fleet/load_policy`` service in the fleet's namespace (``avfleet run`` prints
it), with a request authenticated by the fleet's key. Every controller validates and loads the
checkpoint; if all accept, all of them drive with it from the same step (the next one, or K),
so no step mixes two policies; if any refuses, none swaps. Prints each controller's answer.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from avfleet import agent_cmd, fleet_options
from fleet_contract import auth, report, rosenv, topics


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("swap", help="swap the policy (or rule-based controller) of every controller of a running fleet")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--policy", metavar="CKPT", help="checkpoint directory to load")
    agent_cmd.add_controller(what)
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


def run(args: argparse.Namespace) -> int:
    import rclpy
    from av_msgs.srv import LoadPolicy

    from avfleet.commandline import CommandError

    if args.controller is not None:
        from avfleet.agent_cmd import parse_controller
        from fleet_control.classical import SPEC_SUFFIXES

        spec = parse_controller(args.controller)  # refused here, before the fleet is asked
        # A spec file is read by each controller (its [tuned] table with it): give them an absolute path.
        text = args.controller.strip()
        path = str(Path(text).resolve()) if text.endswith(SPEC_SUFFIXES) else spec.describe()
    elif not args.policy.strip():
        raise CommandError("--policy: empty; name the checkpoint to load")
    else:
        # Controllers resolve the path themselves; give them an absolute one.
        path = str(Path(args.policy).resolve())
    fleet_options.apply_domain_id(args)
    keys = fleet_options.fleet_keys(args)
    context = rosenv.init(peers=args.peers)
    node = rclpy.create_node("avfleet_swap", namespace=args.namespace or "/", context=context)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        client = node.create_client(LoadPolicy, topics.LOAD_POLICY)
        deadline = time.monotonic() + args.timeout
        while not client.service_is_ready():
            if time.monotonic() > deadline:
                raise CommandError(f"no fleet answers on {client.service_name} (domain "
                                   f"{os.environ.get('ROS_DOMAIN_ID')}) within {args.timeout:.0f} s")
            executor.spin_once(timeout_sec=0.1)
        t0 = time.perf_counter()
        request = LoadPolicy.Request(path=path, at_step=args.at_step)
        future = client.call_async(auth.sign_request(keys, client.service_name, request))
        while not future.done():
            if time.monotonic() > deadline:
                raise CommandError(f"the fleet did not answer within {args.timeout:.0f} s")
            executor.spin_once(timeout_sec=0.1)
        answer = future.result()
        elapsed = time.perf_counter() - t0
    finally:
        executor.shutdown()
        node.destroy_node()
        context.try_shutdown()
    print(answer.message)
    print(f"swap {'accepted' if answer.success else 'REFUSED'} in {elapsed * 1e3:.0f} ms")
    if args.json:
        report.write_json(args.json, {"success": answer.success, "policy_hash": answer.policy_hash,
                                      "message": answer.message, "elapsed_ms": elapsed * 1e3})
    return 0 if answer.success else 1
