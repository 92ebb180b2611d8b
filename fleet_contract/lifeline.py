"""A child of `avfleet run` ends with its launcher, however the launcher ends (SIGKILL included).

Each child watches its launcher from a thread of its own: the bridge watches the hang-up of its
supervision pipe (its stdin, whose write end only the launcher holds), a controller process a
pidfd of the launcher (it is forked from the fork server, not from the launcher, so no pipe of the
launcher's reaches it). When the launcher is gone the thread sends the process SIGTERM, the clean
stop every avfleet process has (its DDS participant leaves the graph, a bag is closed), and ends
it with ``os._exit`` if it is still running ``GRACE_S`` later.

Neither depends on which thread of the launcher started the child, as PR_SET_PDEATHSIG would (it
fires when the forking *thread* ends, and the launcher restarts controllers from its follower
thread, through a fork server whose own children they are).
"""

from __future__ import annotations

import os
import select
import signal
import threading
import time

GRACE_S = 1.0  # from the launcher's end to SIGTERM's clean stop, before the process is ended outright


def follow_pipe(fd: int) -> None:
    """End this process once the write end of pipe ``fd`` is closed everywhere (data on it is left unread)."""
    _watch(fd, 0)  # an empty mask: poll reports only the hang-up


def follow_process(pid: int) -> None:
    """End this process once process ``pid`` ends; at once if it has already ended."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        _stop()
        return
    _watch(fd, select.POLLIN)  # a pidfd is readable once its process has exited


def _watch(fd: int, events: int) -> None:
    def wait() -> None:
        poller = select.poll()
        poller.register(fd, events)
        while not poller.poll():
            pass
        _stop()

    threading.Thread(target=wait, name="lifeline", daemon=True).start()


def _stop() -> None:
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(GRACE_S)
    os._exit(1)
