"""What a killed `avfleet run` leaves, removed: the run's key folder and its fleet's shared memory.

    python -m fleet_launch.reaper     (stdin: a pipe that only the launcher writes)

The launcher starts it first. It makes the run's private folder (mode 0700) and prints its path, so
that the folder never exists without someone to remove it; the launcher then writes ``pid N`` for
every child it starts and ``done`` once it has stopped them, and the reaper removes the folder. If
the pipe ends without ``done`` (the launcher was killed, SIGKILL included), it removes the folder at
once too (every child read the key at its start, and no restart can come now), then waits up to ``WAIT_S`` for the
children to end (each ends itself within about a second: ``fleet_contract.lifeline``), removes the
Fast DDS shared-memory files they left and exits. It runs in a session of its own, so a Ctrl-C in the
launcher's terminal does not reach it.
"""

from __future__ import annotations

import os
import select
import shutil
import sys
import tempfile
import time

WAIT_S = 5.0  # the children's lifeline GRACE_S, with room for a busy machine


def _pidfd(pid: int) -> int | None:
    try:
        return os.pidfd_open(pid)
    except ProcessLookupError:
        return None  # it has ended already


def _wait_for(fds: list[int], timeout_s: float) -> None:
    """Until every pidfd is readable (its process has ended) or ``timeout_s`` passed."""
    deadline = time.monotonic() + timeout_s
    while fds and (left := deadline - time.monotonic()) > 0:
        ended, _, _ = select.select(fds, [], [], left)
        fds = [fd for fd in fds if fd not in ended]


def main() -> int:
    folder = tempfile.mkdtemp(prefix="avfleet-")
    print(folder, flush=True)
    children: list[int] = []
    for line in sys.stdin:
        verb, _, arg = line.strip().partition(" ")
        if verb == "done":
            shutil.rmtree(folder, ignore_errors=True)
            return 0
        if verb == "pid" and (fd := _pidfd(int(arg))) is not None:
            children.append(fd)
    shutil.rmtree(folder, ignore_errors=True)
    _wait_for(children, WAIT_S)
    from fleet_contract import rosenv

    rosenv.clean_shm(settle=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
