"""The machine's load around a benchmark section, so that a figure taken on a busy machine says so.

The load average alone cannot tell: the bench's own sections load the machine (the fleet's
controllers, the rollout workers), and a figure is distorted by *other* work competing for the
cores. So each section first waits (up to ``SETTLE_S``) for the 1-minute load average to fall to the
cores' count, which the previous section's own processes leave above it for a minute or so; then it
records the load average before and after it, and samples, twice a second, how many threads outside
the bench's own process tree (and its Ray actors) are runnable. A section is flagged when the load
average before it (after that wait), or the mean of those runnable others, is above the cores' count.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

SAMPLE_EVERY_S = 0.5
SETTLE_S = 120.0  # at most this long for the load average to fall to the cores' count before a section


def _stat_fields(path: Path) -> list[str] | None:
    """The fields of a /proc stat file after the command name (which may hold spaces)."""
    try:
        text = path.read_text()
    except OSError:
        return None
    return text[text.rindex(")") + 2:].split()


def descendants(root: int) -> set[int]:
    """``root`` and every live process below it."""
    parent_of = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (fields := _stat_fields(entry / "stat")) is not None:
            parent_of[int(entry.name)] = int(fields[1])
    tree, grew = {root}, True
    while grew:
        below = {pid for pid, ppid in parent_of.items() if ppid in tree} - tree
        tree |= below
        grew = bool(below)
    return tree


# Ray actors (``ray::<class>`` processes) run the ray section's rollouts in the cluster's process tree,
# not the bench's: on a cluster on this machine they are the bench's own work.
OURS_BY_NAME = (b"ray::",)


def _named_ours(entry: Path) -> bool:
    try:
        return (entry / "cmdline").read_bytes().startswith(OURS_BY_NAME)
    except OSError:
        return False


def runnable_others(root: int) -> int:
    """Runnable threads (state R) of processes outside ``root``'s tree (and not Ray actors), this
    sampler's own excluded."""
    ours = descendants(root)
    count = 0
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) in ours or _named_ours(entry):
            continue
        try:
            tasks = list((entry / "task").iterdir())
        except OSError:
            continue
        count += sum(1 for t in tasks if (f := _stat_fields(t / "stat")) is not None and f[0] == "R")
    return count


@dataclass
class SectionLoad:
    """What the machine was doing around one section."""

    cores: int
    loadavg_before: float
    loadavg_after: float | None = None
    settled_s: float = 0.0  # how long the section waited for the load average to fall first
    others_runnable: list[int] = field(default_factory=list)

    @property
    def others_mean(self) -> float:
        return sum(self.others_runnable) / len(self.others_runnable) if self.others_runnable else 0.0

    @property
    def loaded(self) -> bool:
        """Whether the section's figures were measured while other work loaded the machine past its cores."""
        return self.loadavg_before > self.cores or self.others_mean > self.cores

    def to_dict(self) -> dict:
        return {"cores": self.cores, "loadavg_before": self.loadavg_before, "loadavg_after": self.loadavg_after,
                "settled_s": self.settled_s,
                "others_runnable_mean": self.others_mean,
                "others_runnable_max": max(self.others_runnable, default=0), "loaded": self.loaded}


def settle(cores: int, max_s: float, poll_s: float = 2.0) -> float:
    """Wait until the 1-minute load average is at most ``cores`` or ``max_s`` has passed; the seconds waited."""
    t0 = time.monotonic()
    while os.getloadavg()[0] > cores and time.monotonic() - t0 < max_s:
        time.sleep(poll_s)
    return time.monotonic() - t0


class LoadWatch:
    """``with LoadWatch() as load:`` around a section; ``load`` is its SectionLoad once the block ends."""

    def __init__(self, every_s: float = SAMPLE_EVERY_S, root: int | None = None, settle_s: float = 0.0):
        self.every_s = every_s
        self.root = os.getpid() if root is None else root
        self._stop = threading.Event()
        cores = os.cpu_count() or 1
        waited = settle(cores, settle_s)
        self.load = SectionLoad(cores, os.getloadavg()[0], settled_s=waited)
        self._thread = threading.Thread(target=self._sample, daemon=True)

    def _sample(self) -> None:
        while True:
            self.load.others_runnable.append(runnable_others(self.root))
            if self._stop.wait(self.every_s):
                return

    def __enter__(self) -> SectionLoad:
        self._thread.start()
        return self.load

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.load.loadavg_after = os.getloadavg()[0]
