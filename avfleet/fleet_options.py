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


def add_scenario(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="merge2", help="merge0, merge1 or merge2 (default merge2)")
    p.add_argument("--horizon", type=int, help="control steps per episode (default: the scenario's)")
    p.add_argument("--episodes", type=int, default=1, help="episodes to run (default 1)")
    p.add_argument("--seed", type=int, default=0, help="traffic seed of the first episode; episode e uses seed+e")


def add_fleet(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pool", type=int, default=20,
                   help="controller slots; AVs beyond them are driven by IDM and counted (default 20)")
    p.add_argument("--domain-id", type=int, help="ROS_DOMAIN_ID (default: the environment's, else 0)")


def add_bridge(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sync", choices=["lockstep", "free-run"], default="lockstep")
    p.add_argument("--deadline", type=float, default=0.5, metavar="S",
                   help="lockstep: longest wait for one step's commands (default 0.5 s)")
    p.add_argument("--real-time-factor", type=float, default=1.0, metavar="X",
                   help="free-run: simulated seconds per wall-clock second (default 1)")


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
    from av_agent_node.comms import CommError, parse_comm
    from avfleet.cli import CommandError

    try:
        return parse_comm(args.comm, loss=args.loss, range_m=args.comm_range, seed=args.comm_seed)
    except CommError as e:
        raise CommandError(str(e)) from None


def add_agent(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", default=str(DEFAULT_POLICY), metavar="CKPT",
                   help=f"policy checkpoint directory (default: the bundled {DEFAULT_POLICY.name})")
    add_comm(p)
    p.add_argument("--gather-timeout", type=float, default=0.2, metavar="S",
                   help="longest wait for neighbour observations before acting (default 0.2 s)")


def add_outputs(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sumo-output", metavar="DIR",
                   help="write SUMO's summary, tripinfo and fcd outputs of each episode under DIR")
    p.add_argument("--vs-idm", action="store_true",
                   help="also run the IDM baseline on the same seeds and give every metric's ratio to it")


def output_dir(path: str | None, flag: str) -> Path | None:
    """``path`` as a folder created now, so that an unwritable one fails before any run."""
    import os

    from avfleet.cli import CommandError

    if path is None:
        return None
    out = Path(path).absolute()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CommandError(f"{flag} {path}: {e.strerror}") from None
    if not os.access(out, os.W_OK):
        raise CommandError(f"{flag} {path}: not writable")
    return out


def compare_with_idm(result: dict, cfg, seeds: list[int], progress: bool) -> None:
    """Add the IDM baseline on ``seeds`` to ``result`` (an ``episodes_result``): its summary as
    ``idm`` and the ratios to it as ``x_idm``."""
    from tqdm import tqdm

    from avfleet import report
    from sumo_bridge_node.scenario import run_idm

    with tqdm(total=len(seeds) * cfg.horizon, unit="step", desc="IDM baseline", disable=not progress,
              leave=False) as bar:
        idm = report.episodes_result(cfg.name, "idm", cfg.to_dict(), run_idm(cfg, seeds, progress=bar))
    result["idm"] = {k: idm[k] for k in (*report.SUMMARY_KEYS, "ci95", "collisions")}
    result["x_idm"] = report.ratios(result, idm)
