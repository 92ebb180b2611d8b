"""`avfleet agent`: controller nodes for one or more vehicle slots, in this process.

    avfleet agent --slot 3 --pool 20            # one node (what `avfleet run` starts per slot)
    avfleet agent --slot 0-19 --pool 20         # twenty nodes on one executor (threads mode)
    avfleet agent --slot 3 --controller follower-stopper:v_des=12 --scenario merge2   # a rule-based controller

Runs until interrupted (Ctrl-C / SIGINT / SIGTERM), then shuts down cleanly.
"""

from __future__ import annotations

import argparse

from avfleet import fleet_options, processes
from fleet_contract import rosenv, topics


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


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("agent", help="run controller node(s) for vehicle slot(s)")
    add_arguments(p)
    p.set_defaults(func=run)


def add_controller(p: argparse._ActionsContainer) -> None:
    """--controller, wherever a policy can drive (run, agent, eval, swap, sweep-loss, compare's entries)."""
    p.add_argument("--controller", metavar="SPEC",
                   help="drive with a rule-based controller instead of a policy: follower-stopper[:v_des=12,...], "
                        "pi-saturation[:...] or a .toml/.json spec file, e.g. "
                        "checkpoints/classical/merge2_follower_stopper.toml (docs/controllers.md)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--slot", type=parse_slots, required=True, metavar="SLOTS",
                   help="slot, range or list of slots to control (e.g. 3, 0-19)")
    fleet_options.add_fleet(p)
    fleet_options.add_agent(p)
    add_controller(p)
    # A rule-based controller reads gaps in metres and acts per control step: it needs the
    # bridge's scenario (network length, step length). A policy ignores these.
    fleet_options.add_scenario(p, episodes=None, seed_help="the bridge's; a controller does not use it")
    p.add_argument("--bridge-gone-timeout", type=fleet_options.non_negative_float, default=10.0, metavar="S",
                   help="exit (code 3) when the bridge has been gone this long; 0 waits for a new bridge "
                        "(default 10 s; a killed bridge stays visible for its 20 s DDS lease first)")
    p.add_argument("--log-dir", help="ROS_LOG_DIR for this process")
    p.add_argument("--rejoin", action="store_true",
                   help="this process replaces a controller that died: wait for the fleet's signed state (up to the "
                        "gather timeout) before the first command, so as to drive the policy the fleet drives now, "
                        "a swapped one included (avfleet run restarts controllers with it)")
    fleet_options.add_network(p)
    p.add_argument("--stats", metavar="PATH", help="on exit, write the delivered-message counts as JSON")


def load_for_node(path: str):
    """The validated policy at ``path`` for this scenario's observation and action (CheckpointError)."""
    from fleet_control.policy_loading import load_for_controller
    from merge_scenario import ACCEL_BOUNDS, FEATURE_NAMES

    return load_for_controller(path, FEATURE_NAMES, ACCEL_BOUNDS)


def load_policy(path: str):
    """Load and validate a checkpoint; a refusal becomes a one-line CommandError."""
    from avfleet.commandline import CommandError
    from fleet_policy import CheckpointError

    try:
        return load_for_node(path)
    except (CheckpointError, OSError) as e:
        raise CommandError(f"cannot use policy {path}: {e}") from None


def driver_source(args: argparse.Namespace) -> str:
    """What drives: ``--controller`` when given, else ``--policy`` (not both)."""
    from avfleet.commandline import CommandError

    if args.controller is None:
        return args.policy
    if args.policy != str(fleet_options.DEFAULT_POLICY):
        raise CommandError("give --policy or --controller, not both")
    if not args.controller.strip():
        raise CommandError("--controller: empty; e.g. follower-stopper:v_des=12 or pi-saturation")
    return args.controller


def parse_controller(text: str):
    """A validated ControllerSpec; a refusal becomes a one-line CommandError."""
    from avfleet.commandline import CommandError
    from fleet_control.classical import ControllerSpecError, parse_spec

    try:
        return parse_spec(text)
    except ControllerSpecError as e:
        raise CommandError(f"cannot use controller {text}: {e}") from None


def check_driver(args: argparse.Namespace):
    """Refuse a bad --policy or --controller before anything starts; returns the Policy or the
    ControllerSpec (both have ``policy_hash``)."""
    text = driver_source(args)
    return parse_controller(text) if args.controller is not None else load_policy(text)


class DriverLoader:
    """What a controller node loads, at start-up and for every swap: a checkpoint, or a rule-based
    controller spec on the scenario's road (computed on first use). Raises CheckpointError,
    ControllerSpecError or OSError with the reason."""

    def __init__(self, cfg):
        self.cfg = cfg
        self._road = None

    def __call__(self, text: str):
        from fleet_control.classical import RuleController, is_spec, parse_spec, road_for

        if not is_spec(text):
            return load_for_node(text)
        spec = parse_spec(text)
        if self._road is None:
            self._road = road_for(self.cfg)
        return RuleController(spec, self._road)

    def load(self, text: str):
        """The same, with a refusal as a one-line CommandError."""
        from avfleet.commandline import CommandError
        from fleet_control.classical import ControllerSpecError
        from fleet_policy import CheckpointError

        try:
            return self(text)
        except (CheckpointError, ControllerSpecError, OSError) as e:
            raise CommandError(f"cannot use {text}: {e}") from None


def _merged(a: dict[str, int], b: dict[str, int]) -> dict[str, int]:
    return {k: a.get(k, 0) + b.get(k, 0) for k in sorted(a.keys() | b.keys())}


def run(args: argparse.Namespace) -> int:
    import rclpy
    import torch
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental.events_executor import EventsExecutor

    from av_agent_node.node import BridgeWatch, ControllerNode, Neighbourhood, spin
    from avfleet.commandline import CommandError
    from fleet_control.message_bounds import scenario_bounds

    processes.batch_scheduling()  # before rclpy starts its threads, so they inherit it
    # Many controller processes share two cores: one intra-op thread each.
    torch.set_num_threads(1)
    fleet_options.apply_domain_id(args)
    if max(args.slot) >= args.pool:
        raise CommandError(f"slot {max(args.slot)} is outside a pool of {args.pool}")
    comm = fleet_options.comm_config(args)
    keys = fleet_options.fleet_keys(args)
    source = driver_source(args)
    loader = DriverLoader(fleet_options.scenario_config(args))
    policy = loader.load(source)

    context = rosenv.init(log_dir=args.log_dir, peers=args.peers)
    executor = EventsExecutor(context=context)
    rosenv.defer_stop_signals()
    namespace = args.namespace or "/"
    bounds = scenario_bounds(fleet_options.scenario_config(args), args.pool)
    hub = Neighbourhood(namespace, context, executor, args.slot, args.pool, keys, bounds)
    nodes, controllers = [], []
    for slot in args.slot:
        node = rclpy.create_node(f"av_controller_{slot}", namespace=namespace, context=context,
                                 parameter_overrides=topics.sim_time(), cli_args=topics.sim_time_args())
        controllers.append(ControllerNode(node, executor, slot, args.pool, policy, comm, keys, args.gather_timeout,
                                          policy_path=source, loader=loader, hub=hub, rejoin=args.rejoin))
        executor.add_node(node)
        nodes.append(node)
    nodes[0].get_logger().info(
        f"controlling slot(s) {args.slot} with {source} ({policy.arch} {policy.policy_hash}); comms: {comm.describe()}")
    code = 0
    try:
        def heard():
            times = [t for t in [hub.heard_bridge, *(c.heard_bridge for c in controllers)] if t is not None]
            return max(times, default=None)

        if not spin(executor, controllers, context, BridgeWatch(nodes[0], args.bridge_gone_timeout, heard)):
            code = 3
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for c in controllers:
            c.release()
        if args.stats:
            from fleet_contract.report import write_json

            # What the process's Neighbourhood dropped is counted once, on its first slot.
            first = hub.dropped()
            write_json(args.stats, {str(c.slot): {"offered": c.link_totals.offered,
                                                      "delivered": c.link_totals.delivered,
                                                      "gather_timeouts": c.gather_timeouts,
                                                      "dropped": _merged(c.dropped(), first if i == 0 else {})}
                                    for i, c in enumerate(controllers)})
        executor.shutdown()
        for node in [*nodes, hub.listen.node]:
            node.destroy_node()
        context.try_shutdown()
    return code
