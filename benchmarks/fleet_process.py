"""One `avfleet run` of a bench section as a child process: its command, the wait for "fleet ready",
and its results, for the sections that act on a running fleet (fault, record, swap)."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time
from pathlib import Path

from fleet_launch import processes


class FleetRunError(RuntimeError):
    """The fleet exited before it was ready, or with an error."""


def avfleet(*args: str) -> list[str]:
    """The `avfleet` console script of this Python with ``args``."""
    return [str(Path(sys.executable).with_name("avfleet")), *args]


def run_command(out: Path, pool: int, domain_id: int | None, *extra: str) -> list[str]:
    """`avfleet run` on merge2 (the bundled policy, lockstep, no loss) writing into ``out``."""
    domain = ["--domain-id", str(domain_id)] if domain_id is not None else []
    return avfleet("run", "--scenario", "merge2", "--pool", str(pool), "--out", str(out), *domain, *extra)


def start(out: Path, pool: int, domain_id: int | None, *extra: str) -> subprocess.Popen:
    (out / "bridge.log").unlink(missing_ok=True)  # an earlier run's "fleet ready" must not count
    return subprocess.Popen(run_command(out, pool, domain_id, *extra), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)


def wait_ready(proc: subprocess.Popen, out: Path) -> None:
    """Until the bridge logs that every controller answered."""
    log = out / "bridge.log"
    while not log.exists() or "fleet ready" not in log.read_text():
        if proc.poll() is not None:
            raise FleetRunError(f"avfleet run exited ({proc.returncode}) before the fleet was ready: "
                                f"{proc.stderr.read().decode()[-2000:]}")
        time.sleep(0.05)


@contextlib.contextmanager
def stopped_on_error(proc: subprocess.Popen):
    """Stop the fleet (and its children) when the block acting on it fails or is interrupted."""
    try:
        yield
    except BaseException:
        if proc.poll() is None:
            processes.stop(proc, grace_s=20)
        raise


def finish(proc: subprocess.Popen, out: Path, timeout_s: float = 600) -> dict:
    """The run's results.json once it exits; a run left running past ``timeout_s`` is stopped."""
    try:
        code = proc.wait(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            processes.stop(proc, grace_s=20)
    if code != 0:
        raise FleetRunError(f"avfleet run failed (exit {code}): {proc.stderr.read().decode()[-2000:]}")
    return json.loads((out / "results.json").read_text())


def bridge_record(out: Path) -> dict:
    """What the bridge wrote of its run: slot events, swaps, every step's timing."""
    return json.loads((out / "bridge" / "bridge.json").read_text())


def read_pids(out: Path) -> dict:
    """The pids of the bridge and of every controller process, as the launcher wrote them."""
    return json.loads((out / "pids.json").read_text())
