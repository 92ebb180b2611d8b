"""What the launcher tells a supervised bridge about its controllers, on a pipe (the bridge's stdin).

One line per event: ``down 3`` (slot 3's controller died: take the slot out of the pool now, so
that its AV rebinds to a free slot or goes to IDM instead of waiting out a deadline every step),
``up 3`` (it was restarted: put the slot back once the new node is discovered). Slots are
comma-separated. The end of the pipe means the launcher is gone: the bridge stops, at the next
step when it reads the end, and within ``lifeline.GRACE_S`` whatever it is doing (``lifeline``).
"""

from __future__ import annotations

import os

from fleet_contract import lifeline


class LauncherGone(Exception):
    """The supervising launcher closed the pipe (it exited or was killed)."""


class Supervision:
    def __init__(self, fd: int):
        self.fd = fd
        os.set_blocking(fd, False)
        lifeline.follow_pipe(fd)
        self._buf = b""

    def poll(self) -> list[tuple[str, list[int]]]:
        """The events that arrived since the last poll, in order; LauncherGone at the end of the pipe."""
        while True:
            try:
                chunk = os.read(self.fd, 4096)
            except BlockingIOError:
                break
            if not chunk:
                raise LauncherGone("the launcher closed the supervision pipe")
            self._buf += chunk
        *lines, self._buf = self._buf.split(b"\n")
        return [parse(line.decode()) for line in lines if line.strip()]


def parse(line: str) -> tuple[str, list[int]]:
    """``'down 3,4'`` -> ``('down', [3, 4])``; ValueError for anything else."""
    verb, _, slots = line.strip().partition(" ")
    if verb not in ("down", "up") or not slots:
        raise ValueError(f"not a supervision line: {line!r}")
    return verb, [int(s) for s in slots.split(",")]
