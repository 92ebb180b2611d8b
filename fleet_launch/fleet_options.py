"""Command-line options shared by `avfleet run`, `avfleet bridge` and `avfleet agent` (and, for
the communication model and the outputs, `avfleet eval`).

The launcher passes the same options on to the bridge and controller processes it starts, so a
fleet started by hand with the same flags behaves exactly like one started by `avfleet run`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_POLICY = REPO_ROOT / "checkpoints" / "merge2_attention"


SEED_MAX = 2**31 - 1  # SUMO's largest seed
DOMAIN_ID_MAX = 232   # the largest ROS_DOMAIN_ID Fast DDS maps to ports


def bounded_int(low: int, high: int | None = None):
    """An argparse type: an integer in [low, high], refused at parse time with the bounds named."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(
                f"must be {'>= ' + str(low) if high is None else f'in [{low}, {high}]'}, got {value}")
        return value

    parse.__name__ = "integer"  # what argparse names in its messages
    return parse


def _finite_float(text: str, low: float, strict: bool) -> float:
    """A finite number above ``low`` (``strict``) or at least ``low``, else argparse's error."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value > low if strict else value >= low) or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number {'>' if strict else '>='} {low:g}, got {text}")
    return value


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    return _finite_float(text, 0.0, strict=True)


def non_negative_float(text: str) -> float:
    """An argparse type: a finite number >= 0."""
    return _finite_float(text, 0.0, strict=False)


def add_scenario(p: argparse.ArgumentParser, *, episodes: int | None = 1,
                 seed_help: str = "traffic seed of the first episode; episode e uses seed+e") -> None:
    """The scenario and its episodes: --scenario, --horizon, --set, --seed and (unless ``episodes``
    is None) --episodes. ``scenario_config`` reads them back."""
    from merge_scenario.config import DEFAULT_SCENARIO, NAMED_SCENARIOS

    p.add_argument("--scenario", default=DEFAULT_SCENARIO,
                   help=f"{', '.join(NAMED_SCENARIOS)} (default {DEFAULT_SCENARIO})")
    add_horizon(p)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override any scenario field, e.g. --set av_share=0.2 --set pre_merge_length=300")
    p.add_argument("--seed", type=bounded_int(0, SEED_MAX), default=0, help=f"{seed_help} (default 0)")
    if episodes is not None:
        p.add_argument("--episodes", type=bounded_int(1), default=episodes,
                       help=f"episodes to run (default {episodes})")


def add_horizon(p: argparse.ArgumentParser) -> None:
    """--horizon, bounded: a mistyped horizon is refused, not run for hours."""
    from merge_scenario.config import HORIZON_MAX

    p.add_argument("--horizon", type=bounded_int(1, HORIZON_MAX), metavar="STEPS",
                   help=f"control steps per episode, at most {HORIZON_MAX} (default: the scenario's)")


def scenario_overrides(args: argparse.Namespace) -> dict:
    """The scenario fields the options of ``add_scenario`` change (--set, --horizon, --seed)."""
    from fleet_launch.commandline import parse_sets

    check_seeds(args)
    overrides = parse_sets(args.set) | {"seed": args.seed}
    if args.horizon is not None:
        overrides["horizon"] = args.horizon
    return overrides


def check_seeds(args: argparse.Namespace) -> None:
    """Episode e runs on seed + e: the last one must still be a SUMO seed."""
    from fleet_launch.commandline import CommandError

    if args.seed + getattr(args, "episodes", 1) - 1 > SEED_MAX:
        raise CommandError(f"--seed + --episodes exceeds the largest SUMO seed ({SEED_MAX})")


def scenario_config(args: argparse.Namespace):
    """The validated ScenarioConfig of the options of ``add_scenario``; a bad value is a CommandError."""
    from fleet_launch.commandline import CommandError
    from merge_scenario import ScenarioError, get_scenario

    try:
        return get_scenario(args.scenario, **scenario_overrides(args))
    except ScenarioError as e:
        raise CommandError(str(e)) from None


# The fleet's DDS participants on one domain: one per controller process (threads mode: one for all),
# the bridge, and room for a few tools (avfleet swap, ros2cli); the loopback profile has 120.
PROCESS_MAX = 110
# Slots: a process may hold many controller nodes (--nodes-per-process), so the pool is bounded by
# what the bridge's per-slot topics and the controllers' subscriptions to every slot can match.
POOL_MAX = 500


def add_fleet(p: argparse.ArgumentParser, namespace_default: str = "the root namespace") -> None:
    p.add_argument("--pool", type=bounded_int(1, POOL_MAX), default=20,
                   help=f"controller slots, at most {POOL_MAX}, in at most {PROCESS_MAX} controller processes (the "
                        "DDS participants the loopback profile has room for, less the bridge's and a few tools'); "
                        "AVs beyond them are driven by IDM and counted (default 20)")
    p.add_argument("--domain-id", type=bounded_int(0, DOMAIN_ID_MAX),
                   help="ROS_DOMAIN_ID (default: the environment's, else 0)")
    add_identity(p, namespace_default)


def add_identity(p: argparse.ArgumentParser, namespace_default: str = "the root namespace") -> None:
    """--namespace and --key-file: which fleet a part belongs to, and the secret that proves it."""
    p.add_argument("--namespace", type=ros_namespace, metavar="NAME",
                   help=f"the fleet's ROS namespace: its nodes, topics and services (default {namespace_default})")
    p.add_argument("--key-file", metavar="PATH",
                   help="the fleet's key (made by `avfleet keygen`, mode 0600); every message is authenticated "
                        "with keys derived from it (docs/SECURITY.md)")


NAMESPACE_RE = r"^(/[A-Za-z][A-Za-z0-9_]*)+$"


def ros_namespace(text: str) -> str:
    """An argparse type: a ROS namespace, absolute ('fleet_a' is taken as '/fleet_a')."""
    import re

    ns = "/" + text.strip("/") if text.strip("/") else "/"
    if ns != "/" and (not re.match(NAMESPACE_RE, ns) or "__" in ns):
        raise argparse.ArgumentTypeError(
            f"not a ROS namespace: {text!r} (letters, digits and single underscores, e.g. fleet_a or lab/fleet_a)")
    return ns


def peer_addresses(text: str) -> tuple[str, ...]:
    """An argparse type: every host's address of a fleet across hosts (``rosenv.parse_peers``)."""
    from fleet_contract import rosenv

    try:
        return rosenv.parse_peers(text)
    except rosenv.RosEnvError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_network(p: argparse.ArgumentParser) -> None:
    """--peers: the parts of one fleet on several hosts of a private network."""
    p.add_argument("--peers", type=peer_addresses, metavar="ADDR,ADDR,...",
                   help="run across hosts: every host's address on their private network, the same list on each "
                        "host (this host's own among them); DDS then talks UDP on this host's address, discovers "
                        "the others by unicast, no multicast, no shared memory (default: this host only, "
                        "loopback; docs/fleet.md, 'Across hosts')")


def fleet_keys(args: argparse.Namespace):
    """The FleetKeys of --key-file; a missing or unusable key file is a CommandError."""
    from fleet_contract import auth
    from fleet_launch.commandline import CommandError

    if not args.key_file:
        raise CommandError("--key-file is required: the fleet authenticates every message "
                           "(`avfleet keygen KEY` writes one; `avfleet run` makes its own)")
    try:
        return auth.FleetKeys.from_file(args.key_file)
    except auth.AuthError as e:
        raise CommandError(str(e)) from None


def apply_domain_id(args: argparse.Namespace) -> None:
    """--domain-id, when given, is this process's (and its children's) ROS_DOMAIN_ID."""
    import os

    if args.domain_id is not None:
        os.environ["ROS_DOMAIN_ID"] = str(args.domain_id)


def forward(args: argparse.Namespace, add_arguments, exclude: tuple[str, ...] = ()) -> list[str]:
    """The command line that gives a child process the options of ``args`` that the child's parser
    (built by ``add_arguments``) also declares and that differ from its defaults, so that the
    launcher needs no list of option names of its own. ``exclude``: destinations not to pass."""
    child = argparse.ArgumentParser(add_help=False)
    add_arguments(child)
    argv: list[str] = []
    for action in child._actions:
        if not action.option_strings or action.dest in exclude or not hasattr(args, action.dest):
            continue
        value = getattr(args, action.dest)
        if value is None or value == action.default:
            continue
        flag = action.option_strings[0]
        if isinstance(action, argparse._StoreTrueAction):
            argv.append(flag)
        elif isinstance(action, argparse._AppendAction):
            for v in value:
                argv += [flag, str(v)]
        else:
            argv += [flag, str(value)]
    return argv


def add_bridge(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sync", choices=["lockstep", "free-run"], default="lockstep")
    p.add_argument("--deadline", type=positive_float, default=0.5, metavar="S",
                   help="lockstep: longest wait for one step's commands (default 0.5 s)")
    p.add_argument("--real-time-factor", type=positive_float, metavar="X",
                   help="simulated seconds per wall-clock second: free-run's clock (default 1); in lockstep "
                        "at most X, so that an episode lasts at least horizon x control step / X wall seconds "
                        "(default: as fast as the controllers answer)")
    p.add_argument("--ready-timeout", type=positive_float, default=60.0, metavar="S",
                   help="longest wait for the controllers to be discovered (default 60 s); past it the run "
                        "fails unless --allow-partial")
    p.add_argument("--allow-partial", action="store_true",
                   help="after the ready timeout, start without the controllers that are missing (IDM drives "
                        "their vehicles)")


def add_roadside(p: argparse.ArgumentParser, *, unit: bool) -> None:
    """--roadside: the fleet runs with the roadside unit at the merges (docs/fleet.md, "The roadside
    unit"); ``unit``: this part runs the unit, so it also takes its range."""
    from merge_scenario.roadside import DEFAULT_RANGE_M

    p.add_argument("--roadside", action="store_true",
                   help="run with the roadside unit at the merges: it publishes the ramps' vehicles each step on "
                        "roadside/view, signed, and every controller process keeps the newest view it accepts, "
                        "which a policy trained with --hears avs+roadside attends to (default off)")
    if unit:
        p.add_argument("--roadside-range", type=positive_float, metavar="M",
                       help=f"with --roadside: the ramp vehicles the unit sees are at most M metres from their "
                            f"merge point (default: the range a policy that hears the unit trained with, else "
                            f"{DEFAULT_RANGE_M:g})")


def roadside_range(args: argparse.Namespace) -> float | None:
    """The roadside unit's range (m) with --roadside, None without; --roadside-range alone is a CommandError."""
    from fleet_launch.commandline import CommandError
    from merge_scenario.roadside import DEFAULT_RANGE_M

    if not args.roadside:
        if args.roadside_range is not None:
            raise CommandError("--roadside-range is the roadside unit's: give --roadside as well")
        return None
    return DEFAULT_RANGE_M if args.roadside_range is None else args.roadside_range


def add_comm(p: argparse.ArgumentParser) -> None:
    p.add_argument("--loss", type=float, metavar="P",
                   help="Bernoulli loss probability per directed link and step (default 0)")
    p.add_argument("--comm-range", type=float, metavar="M",
                   help="hear only neighbours within M metres along the road (default: all)")
    p.add_argument("--comm-seed", type=int, default=0, help="seed of the loss streams (default 0)")
    p.add_argument("--comm", metavar="SPEC",
                   help="full communication model as NAME=VALUE,... e.g. "
                        "'model=gilbert-elliott,p_gb=0.05,p_bg=0.25,delay=1,max_age=3,stale=reuse' "
                        "(see docs/comms.md); --loss/--comm-range/--comm-seed override it")


def comm_config(args: argparse.Namespace):
    """The CommConfig the comm options describe; a bad value is a CommandError."""
    from fleet_control.comms import CommError, parse_comm
    from fleet_launch.commandline import CommandError

    try:
        return parse_comm(args.comm, loss=args.loss, range_m=args.comm_range, seed=args.comm_seed)
    except CommError as e:
        raise CommandError(str(e)) from None


def add_agent(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", default=str(DEFAULT_POLICY), metavar="CKPT",
                   help=f"policy checkpoint directory (default: the bundled {DEFAULT_POLICY.name})")
    add_comm(p)
    p.add_argument("--gather-timeout", type=positive_float, default=0.2, metavar="S",
                   help="longest wait for neighbour observations before acting (default 0.2 s)")


def add_outputs(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sumo-output", metavar="DIR",
                   help="write SUMO's summary, tripinfo and fcd outputs of each episode under DIR")
    p.add_argument("--vs-idm", action="store_true",
                   help="also run the IDM baseline on the same seeds and give every metric's ratio to it")


def output_dir(path: str | None, flag: str) -> Path | None:
    """``path`` as a folder created now, so that an unwritable one fails before any run."""
    import os
    import tempfile

    from fleet_launch.commandline import CommandError

    if path is None:
        return None
    out = Path(path).absolute()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CommandError(f"{flag} {path}: cannot create the folder {out} ({e.strerror})") from None
    try:
        # A file written and removed: permission bits alone do not tell (root, read-only mounts).
        fd, probe = tempfile.mkstemp(dir=out, prefix=".avfleet-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise CommandError(f"{flag} {path}: cannot write in the folder {out} ({e.strerror})") from None
    return out


def add_record(p: argparse.ArgumentParser) -> None:
    p.add_argument("--record", metavar="DIR",
                   help="record the fleet's topics into a rosbag2 bag (MCAP) in DIR, a new folder "
                        "(avfleet bag info / metrics DIR; docs/ros.md)")


def record_dir(path: str | None) -> Path | None:
    """``--record DIR``, checked now: a new folder whose parent can be written."""
    from fleet_launch.commandline import CommandError

    if path is None:
        return None
    target = Path(path).absolute()
    if target.exists():
        raise CommandError(f"--record {path}: exists; a bag is never overwritten")
    output_dir(str(target.parent), "--record")
    return target


def open_bag(path: str) -> dict:
    """A recorded bag's summary (`avfleet bag`, `avfleet replay`); a bad bag is a CommandError."""
    from fleet_bags import BagError, bag_info
    from fleet_launch.commandline import CommandError

    try:
        return bag_info(path)
    except (BagError, OSError) as e:
        raise CommandError(str(e)) from None


def json_path(path: str | None) -> Path | None:
    """``--json PATH``, checked now: a file that could not be written after the run is refused
    before it (its folder is created)."""
    import os

    from fleet_launch.commandline import CommandError

    if path is None:
        return None
    target = Path(path).absolute()
    if target.is_dir():
        raise CommandError(f"--json {path}: is a folder")
    output_dir(str(target.parent), "--json")
    if target.exists() and not os.access(target, os.W_OK):
        raise CommandError(f"--json {path}: not writable")
    return target


def compare_with_idm(result: dict, cfg, seeds: list[int], progress: bool) -> None:
    """Add the IDM baseline on ``seeds`` to ``result`` (an ``episodes_result``): its summary as
    ``idm`` and the ratios to it as ``x_idm``."""
    from tqdm import tqdm

    from fleet_contract import report
    from merge_scenario import run_idm

    with tqdm(total=len(seeds) * cfg.horizon, unit="step", desc="IDM baseline", disable=not progress,
              leave=False) as bar:
        idm = report.episodes_result(cfg.name, "idm", cfg.to_dict(), run_idm(cfg, seeds, progress=bar))
    result["idm"] = {k: idm[k] for k in (*report.SUMMARY_KEYS, "ci95", "collisions")}
    result["x_idm"] = report.ratios(result, idm)
