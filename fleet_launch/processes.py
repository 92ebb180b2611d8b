"""Starting and stopping the child processes avfleet owns, always by PID, never by name."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Sequence


def batch_scheduling() -> None:
    """Run this process, its threads and every thread it starts from now on under Linux's SCHED_BATCH.

    Each message of a fleet step wakes a thread in every process subscribed to its topic. Under
    the default policy a woken thread preempts the running one (the bridge, mid-publish), and two
    cores shared by twenty-one processes spend the step switching between them. A woken
    SCHED_BATCH thread does not preempt the running one: a process runs until it blocks, and a
    woken one finds several messages waiting when its turn comes. docs/fleet.md has the measurements.
    Needs no privilege; where the policy does not exist or is refused, nothing changes.
    """
    if not hasattr(os, "SCHED_BATCH"):
        return
    # The policy is per thread; threads already running (numpy's BLAS pool) are set one by one.
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setscheduler(int(tid), os.SCHED_BATCH, os.sched_param(0))
        except ProcessLookupError:
            pass  # a thread that ended meanwhile
        except PermissionError:
            return  # a sandbox that forbids it: the fleet is only slower


def start_python(module: str, args: Sequence[str] = (), *, env: dict | None = None,
                 stdout=None, stderr=None, stdin=subprocess.DEVNULL) -> subprocess.Popen:
    """Run ``python -m module args`` from this venv in its own process group."""
    return subprocess.Popen(
        [sys.executable, "-m", module, *args],
        env=env,
        stdout=stdout,
        stderr=stderr,
        stdin=stdin,
        start_new_session=True,  # Ctrl-C in the terminal reaches only us; we stop children ourselves
    )


def stop(proc: subprocess.Popen, grace_s: float = 5.0) -> int:
    """SIGINT, then SIGTERM, then SIGKILL, each after ``grace_s``; returns the exit code.

    The ROS wheels' bootstrapper re-execs python, which keeps the PID, so the PID we started is
    the process that runs rclpy.
    """
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        if proc.poll() is not None:
            break
        try:
            proc.send_signal(sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            continue
    proc.wait()
    return proc.returncode


def stop_all(procs: Sequence, grace_s: float = 3.0) -> None:
    """``stop`` for many children at once: SIGINT to all, then SIGTERM to those left after
    ``grace_s``, then SIGKILL, so that the whole takes at most about 2 * ``grace_s``."""
    import time

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        alive = [p for p in procs if p.poll() is None]
        for p in alive:
            try:
                p.send_signal(sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + grace_s
        while alive and time.monotonic() < deadline:
            time.sleep(0.02)
            alive = [p for p in alive if p.poll() is None]
        if not alive:
            break
    for p in procs:
        p.wait()


class ForkedChild:
    """A ``multiprocessing`` child with the slice of the Popen interface that ``stop`` uses."""

    def __init__(self, process):
        self._p = process

    @property
    def pid(self) -> int:
        return self._p.pid

    @property
    def sentinel(self) -> int:
        """A file descriptor that becomes readable when the child ends (for select)."""
        return self._p.sentinel

    @property
    def returncode(self) -> int | None:
        return self._p.exitcode

    def poll(self) -> int | None:
        return self._p.exitcode

    def send_signal(self, sig: int) -> None:
        os.kill(self._p.pid, sig)

    def wait(self, timeout: float | None = None) -> int:
        self._p.join(timeout)
        if self._p.exitcode is None:
            raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout)
        return self._p.exitcode


# The console script's entry point (pyproject.toml), which every forked child runs.
CLI_ENTRY = "avfleet.cli:main"


def _run_cli_child(argv: list[str], log_path: str, launcher: int) -> None:
    # Own session, so a Ctrl-C in the launcher's terminal reaches only the launcher, which then
    # stops its children in order; output goes to the child's own log file. It ends with the
    # launcher, however the launcher ends (its parent is the fork server, not the launcher).
    os.setsid()
    from fleet_contract import lifeline

    lifeline.follow_process(launcher)
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    sys.stdout = open(1, "w", buffering=1, closefd=False)
    sys.stderr = open(2, "w", buffering=1, closefd=False)
    import importlib

    module, function = CLI_ENTRY.split(":")
    code = getattr(importlib.import_module(module), function)(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


class CliForkServer:
    """Starts ``avfleet`` subcommands as separate OS processes forked from a preloaded server.

    Importing torch costs about 2 s of CPU per process; twenty controller processes on two cores
    would take most of a minute to start. The fork server imports everything a controller loads
    once (and runs nothing in it, so forking stays safe); every child is forked from it ready to go.
    The server inherits ``os.environ`` as it is when the first child starts.
    """

    PRELOAD = ["avfleet.fork_preload"]  # torch, rclpy and all else a controller loads

    def __init__(self):
        import multiprocessing

        self._ctx = multiprocessing.get_context("forkserver")
        self._ctx.set_forkserver_preload(self.PRELOAD)

    def start(self, argv: list[str], log_path: str) -> ForkedChild:
        p = self._ctx.Process(target=_run_cli_child, args=(list(argv), str(log_path), os.getpid()), daemon=False)
        p.start()
        return ForkedChild(p)
