"""Starting and stopping the child processes avfleet owns, always by PID, never by name."""

from __future__ import annotations

import signal
import subprocess
import sys
from typing import Sequence


def start_python(module: str, args: Sequence[str] = (), *, env: dict | None = None,
                 stdout=None, stderr=None) -> subprocess.Popen:
    """Run ``python -m module args`` from this venv in its own process group."""
    return subprocess.Popen(
        [sys.executable, "-m", module, *args],
        env=env,
        stdout=stdout,
        stderr=stderr,
        stdin=subprocess.DEVNULL,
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
