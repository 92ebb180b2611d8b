"""A fleet run as a Python object (`Fleet`): the options of `avfleet run` as keywords, the bridge and
controller processes started and supervised, the bridge's progress followed, and the results
collected (``out``/results.json). `avfleet run` is this class with a progress bar and signal handling.

Processes mode starts every controller node as its own OS process; threads mode puts all of them
in one process on one executor. Logs and results stay in ``out``: ``bridge.log``,
``agent_<slot>.log``, ``bridge/bridge.json``, ``results.json``.
"""

from __future__ import annotations

import argparse
import os
import secrets
import select
import subprocess
import sys
import time
from pathlib import Path

from fleet_contract import auth, report, rosenv
from fleet_launch import drivers, fleet_options, process_options, processes
from fleet_launch.children import Children


def _summary(args, cfg, policy_hash: str, bridge: dict) -> dict:
    """The results in `avfleet eval`'s keys, plus the fleet's own."""
    eps = bridge["episodes"]
    return report.episodes_result(
        bridge["scenario"], "fleet", cfg.to_dict(), eps,
        policy_hash=policy_hash, mode=args.mode, nodes_per_process=nodes_per_process(args), sync=args.sync,
        pool=args.pool, loss=args.loss or 0.0,
        commands_applied=sum(e["commands_applied"] for e in eps),
        commands_missing=sum(e["commands_missing"] for e in eps),
        commands_rejected=bridge["commands_rejected"],
        load_policy_refused=bridge["load_policy_refused"],
        record=bridge.get("record"),
        control_latency_ms=bridge["control_latency_ms"],
        avs_uncontrolled=sum(e["avs_uncontrolled"] for e in eps),
        clock_slips=sum(e["clock_slips"] for e in eps),
        wall_s=bridge["wall_s"],
    )


def _controller_stats(out: Path) -> tuple[float | None, dict[str, int], int]:
    """What the controllers wrote on exit: the fraction of neighbour messages their communication
    models let through, the messages they dropped as not the bridge's, by kind and reason, and the
    steps they decided after the gather timeout without every neighbour the roster listed."""
    import json

    offered = delivered = timeouts = 0
    dropped: dict[str, int] = {}
    for f in out.glob("agent_*_links.json"):
        for slot in json.loads(f.read_text()).values():
            offered += slot["offered"]
            delivered += slot["delivered"]
            timeouts += slot["gather_timeouts"]
            for k, n in slot.get("dropped", {}).items():
                dropped[k] = dropped.get(k, 0) + n
    return (delivered / offered if offered else None), {"total": sum(dropped.values()), **dropped}, timeouts


def _roadside(out: Path, published: dict | None) -> dict | None:
    """The roadside unit's counts (None: the fleet ran without it): what the bridge published, and the
    views the controller processes accepted, summed (each process keeps its newest; refusals are in
    messages_dropped as roadside_<reason>), and the steps a policy that hears the unit decided without
    the view of that step (on the AVs alone)."""
    import json

    if published is None:
        return None
    slots = [slot for f in out.glob("agent_*_links.json") for slot in json.loads(f.read_text()).values()]
    return {**published, "views_accepted": sum(s.get("roadside_accepted", 0) for s in slots),
            "vehicles_accepted": sum(s.get("roadside_vehicles", 0) for s in slots),
            "steps_without_view": sum(s.get("roadside_missed", 0) for s in slots)}


def nodes_per_process(args: argparse.Namespace) -> int:
    return args.pool if args.mode == "threads" else (args.nodes_per_process or 1)


def check_processes(args: argparse.Namespace) -> None:
    """Refuse, before anything starts, a fleet that needs more DDS participants than a domain has."""
    from fleet_launch.commandline import CommandError

    if args.mode == "threads" and args.nodes_per_process:
        raise CommandError("--nodes-per-process is for processes mode (threads mode runs every node in one process)")
    k = nodes_per_process(args)
    n = -(-args.pool // k)
    if n > fleet_options.PROCESS_MAX:
        least = -(-args.pool // fleet_options.PROCESS_MAX)
        raise CommandError(f"--pool {args.pool} with {k} node(s) per process needs {n} controller processes; a "
                           f"domain has room for {fleet_options.PROCESS_MAX}: give --nodes-per-process {least} "
                           "or more (or --mode threads)")


def slot_groups(pool: int, k: int) -> list[str]:
    """The slots of each controller process: pool 5, k 2 -> ['0-1', '2-3', '4']."""
    return [str(lo) if min(lo + k, pool) - 1 == lo else f"{lo}-{min(lo + k, pool) - 1}" for lo in range(0, pool, k)]


def start_fleet(args: argparse.Namespace, out: Path, sumo_output: Path | None, fleet: Children) -> None:
    """Start the bridge, then the controller processes (one per slot group: `slot_groups`),
    each given the launcher's options that its own command declares; their PIDs go to pids.json."""
    env = dict(os.environ)
    mine = ("out", "json", "sumo_output")  # the launcher's own outputs stay the launcher's
    agent_args = fleet_options.forward(args, process_options.add_agent_arguments, exclude=mine + ("slot", "stats"))
    groups = slot_groups(args.pool, nodes_per_process(args))
    # The bridge first: its start-up (SUMO) overlaps the fork server's imports (torch).
    bridge_log = open(out / "bridge.log", "w")
    fleet.logs.append(bridge_log)
    fleet.bridge = processes.start_python(
        "avfleet.cli",
        ["bridge", *fleet_options.forward(args, process_options.add_bridge_arguments, exclude=mine),
         "--out", str(out / "bridge"), "--progress", "--supervised",
         *(["--sumo-output", str(sumo_output)] if sumo_output else [])],
        env=env, stdout=subprocess.PIPE, stderr=bridge_log, stdin=subprocess.PIPE)
    fleet.started(fleet.bridge)
    for slots in groups:
        argv = ["agent", "--slot", slots, *agent_args, "--stats", str(out / f"agent_{slots}_links.json")]
        fleet.start_agent(slots, argv, out / f"agent_{slots}.log")
    report.write_json(out / "pids.json", {"agents": {k: p.pid for k, p in fleet.agents.items()},
                                          "bridge": fleet.bridge.pid, "reaper": fleet.reaper_pid(),
                                          "namespace": args.namespace})


def follow(run: Fleet, bar) -> None:
    """Read the bridge's progress until it closes its output, tending the controllers meanwhile
    (a death wakes this loop at once); ``run.progress`` and ``run.first_step_s`` follow it."""
    children, bridge = run.children, run.children.bridge
    buf = b""
    while True:
        ready, _, _ = select.select([bridge.stdout, *children.sentinels()], [], [], 0.2)
        children.tend(lambda text: bar.write(text, file=sys.stderr))
        if bridge.stdout not in ready:
            continue
        chunk = os.read(bridge.stdout.fileno(), 65536)
        if not chunk:
            return
        buf += chunk
        *lines, buf = buf.split(b"\n")
        for line in lines:
            parts = line.split()
            if parts[:1] != [b"progress"]:
                continue
            episode, step = int(parts[1]), int(parts[2])
            if run.first_step_s is None:
                run.first_step_s = time.perf_counter() - run.t_launch
                bar.reset(total=run.total_steps)  # rate from the first step
            if run.progress is None or episode != run.progress[0]:
                bar.set_description(f"episode {episode + 1}/{run.args.episodes}", refresh=False)
            run.progress = (episode, step)
            bar.update(episode * run.cfg.horizon + step + 1 - bar.n)


class FleetError(RuntimeError):
    """The fleet could not run to its end (the bridge failed); the message says why."""


class Fleet:
    """One fleet run, from a script or from `avfleet run` (which is this class with a progress bar
    and signal handling): the same options as `avfleet run`, as keyword arguments.

        from fleet_launch import Fleet
        with Fleet(scenario="merge2", pool=8, horizon=200, loss=0.2, out="runs/x") as fleet:
            fleet.wait_ready()
            fleet.swap("checkpoints/other", at_step=100)
            results = fleet.results()          # what results.json holds

    ``start`` checks every option and starts the processes; ``results`` waits for the end;
    leaving the ``with`` block (or ``stop``) stops every process. Bad options raise CommandError.
    """

    def __init__(self, args: argparse.Namespace | None = None, *, progress: bool = False, **options):
        self.args = args if args is not None else parse_options(options)
        self.show_progress = progress
        self.children = Children()
        self.progress: tuple[int, int] | None = None  # (episode, step) the bridge last reported
        self.first_step_s: float | None = None
        self._thread = None
        self._results: dict | None = None

    # -- life cycle ------------------------------------------------------------------------------
    def start(self) -> Fleet:
        import threading

        from tqdm import tqdm

        args = self.args
        check_processes(args)
        self.cfg = fleet_options.scenario_config(args)
        self.policy = drivers.check_driver(args)  # refuse a bad checkpoint or controller before starting anything
        drivers.refuse_unheard(args, self.policy)
        self.comm = fleet_options.comm_config(args)
        fleet_options.roadside_range(args)  # --roadside-range without --roadside is refused before anything starts
        self.out = fleet_options.output_dir(args.out or f"runs/run-{time.strftime('%Y%m%d-%H%M%S')}", "--out")
        fleet_options.json_path(args.json)
        self.sumo_output = fleet_options.output_dir(args.sumo_output, "--sumo-output")
        if args.record:
            args.record = str(fleet_options.record_dir(args.record))
        fleet_options.apply_domain_id(args)
        os.environ["ROS_LOG_DIR"] = str(self.out / "ros_log")
        rosenv.prepare()
        args.namespace = args.namespace or f"/fleet_{secrets.token_hex(4)}"
        if args.key_file:
            fleet_options.fleet_keys(args)  # refuse an unusable key file before starting anything
        self.children.start_reaper()  # first: what it cleans up after a kill must not exist before it
        if not args.key_file:  # a key of this run's own, in a folder only this user can enter
            args.key_file = str(auth.write_key_file(Path(self.children.private_dir()) / "fleet.key"))
        self.total_steps = self.cfg.horizon * args.episodes
        self.t_launch = time.perf_counter()
        start_fleet(args, self.out, self.sumo_output, self.children)
        bar = tqdm(total=self.total_steps, unit="step", desc="starting fleet", file=sys.stderr, dynamic_ncols=True,
                   mininterval=0.5, disable=not self.show_progress)
        self._thread = threading.Thread(target=self._follow, args=(bar,), daemon=True)
        self._thread.start()
        return self

    def _follow(self, bar) -> None:
        with bar:
            follow(self, bar)

    def wait_ready(self, timeout: float = 120.0) -> float:
        """Wait for the first step (every controller ready); returns the seconds since launch."""
        deadline = time.monotonic() + timeout
        while self.first_step_s is None:
            if not self._thread.is_alive():
                raise FleetError(f"the fleet ended before its first step: {self._bridge_failure()}")
            if time.monotonic() > deadline:
                raise FleetError(f"the fleet was not ready within {timeout:g} s")
            time.sleep(0.05)
        return self.first_step_s

    def swap(self, policy: str, at_step: int = -1, timeout: float = 60.0) -> dict:
        """Swap every controller to ``policy`` from ``at_step`` (-1: the next step), as `avfleet swap`;
        returns its answer (success, policy_hash, message)."""
        import json
        import tempfile

        with tempfile.TemporaryDirectory() as d:
            argv = ["swap", "--policy", str(policy), "--at-step", str(at_step), "--key-file", self.args.key_file,
                    "--namespace", self.args.namespace, "--timeout", str(timeout), "--json", f"{d}/swap.json"]
            proc = subprocess.run([sys.executable, "-m", "avfleet.cli", *argv], capture_output=True, text=True,
                                  stdin=subprocess.DEVNULL)
            if not Path(d, "swap.json").exists():
                raise FleetError(f"avfleet swap failed: {proc.stderr.strip()}")
            return json.loads(Path(d, "swap.json").read_text())

    def counters(self) -> dict:
        """Live: the step reached, the controllers that died and were restarted, the namespace."""
        return {"progress": self.progress, "fleet_ready_s": self.first_step_s, "namespace": self.args.namespace,
                "controller_restarts": list(self.children.restarts)}

    def results(self) -> dict:
        """Wait for the run's end; the results (also in ``out``/results.json), or FleetError."""
        if self._results is not None:
            return self._results
        while self._thread.is_alive():
            self._thread.join(timeout=0.2)  # a short wait, so that a signal reaches the caller at once
        if self.children.bridge.wait() != 0:
            raise FleetError(self._bridge_failure())
        self.children.stop()  # the episodes are over; the controllers write their counts as they exit
        self._results = self._collect()
        return self._results

    def stop(self) -> None:
        """Stop every process (again, harmlessly, after ``results``)."""
        self.children.stop()

    def __enter__(self) -> Fleet:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- results ---------------------------------------------------------------------------------
    def _bridge_failure(self) -> str:
        code = self.children.bridge.poll()
        log = self.out / "bridge.log"
        return f"the bridge failed with exit code {code}: {_last_error(log)} (see {log})"

    def _collect(self) -> dict:
        import json

        args, out = self.args, self.out
        bridge = json.loads((out / "bridge" / "bridge.json").read_text())
        res = _summary(args, self.cfg, self.policy.policy_hash, bridge)
        res["controller_restarts"] = self.children.restarts
        res["controllers_failed"] = sorted({r["slots"] for r in self.children.restarts})
        res["comm"] = self.comm.describe()
        res["delivered_ratio"], res["messages_dropped"], res["gather_timeouts"] = _controller_stats(out)
        res["roadside"] = _roadside(out, bridge.get("roadside"))
        res["namespace"] = args.namespace
        res["fleet_ready_s"] = self.first_step_s  # from launch to the first step, as a user waits
        if args.vs_idm:
            fleet_options.compare_with_idm(res, self.cfg, [e["seed"] for e in res["episodes"]],
                                           progress=self.show_progress)
        report.write_json(out / "results.json", res)
        if args.json:
            report.write_json(args.json, res)
        return res


def parse_options(options: dict) -> argparse.Namespace:
    """`avfleet run`'s options from keyword arguments (``vs_idm=True``, ``loss=0.2``, ``set=[...]``)."""
    from fleet_launch.commandline import CommandError

    parser = argparse.ArgumentParser(prog="Fleet", add_help=False, exit_on_error=False)
    process_options.add_run_arguments(parser)
    known = {a.dest: a for a in parser._actions if a.option_strings}
    argv: list[str] = []
    for key, value in options.items():
        action = known.get(key)
        if action is None:
            raise CommandError(f"unknown option {key!r}; `avfleet run --help` lists them")
        flag = action.option_strings[0]
        if isinstance(action, argparse._StoreTrueAction):
            argv += [flag] if value else []
        elif isinstance(action, argparse._AppendAction):
            for v in value:
                argv += [flag, str(v)]
        elif value is not None:
            argv += [flag, str(value)]
    try:
        return parser.parse_args(argv)
    except (argparse.ArgumentError, SystemExit) as e:
        raise CommandError(str(e)) from None


def _last_error(log: Path) -> str:
    """The last line of a child's log that says what went wrong."""
    lines = [line for line in log.read_text(errors="replace").splitlines() if line.strip()] if log.exists() else []
    for line in reversed(lines):
        if "rror" in line or "ERROR" in line or line.startswith("bridge:"):
            return line.strip()
    return lines[-1].strip() if lines else "no output"
