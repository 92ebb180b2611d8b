"""The machine's load around a benchmark section, so that a figure taken on a busy machine says so.

The load average alone cannot tell: the bench's own sections load the machine (the fleet's
controllers, the rollout workers), and a figure is distorted by *other* work competing for the
cores. So each section first waits (up to ``SETTLE_S``) for the 1-minute load average to fall to the
cores' count, which the previous section's own processes leave above it for a minute or so; then it
records the load average before and after it, and samples, twice a second, how many threads inside
and outside the bench's own process tree (and its Ray actors) are runnable. A section is flagged when
the load average before it (after that wait) is above the cores' count, or when, on average over the
section, its own runnable threads and the others' together were above the cores' count while the others
held at least ``CONTENDING`` of them: a program starting beside a section that uses every core (a Ray
head settling, say) takes a core from it without ever pushing the others alone past the cores' count,
and the bench's own threads beyond the cores (the fleet's controllers) are its work, not a distortion.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

SAMPLE_EVERY_S = 0.5
SETTLE_S = 120.0  # at most this long for the load average to fall to the cores' count before a section
CONTENDING = 0.5  # others' mean runnable threads that count as taking cores from a section that wants them all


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


def runnable(root: int) -> tuple[int, int]:
    """Runnable threads (state R) inside ``root``'s tree (with the Ray actors) and outside it, this
    sampler's own excluded."""
    tree, me = descendants(root), threading.get_native_id()
    ours = others = 0
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            tasks = list((entry / "task").iterdir())
        except OSError:
            continue
        count = sum(1 for t in tasks if int(t.name) != me and (f := _stat_fields(t / "stat")) is not None
                    and f[0] == "R")
        if int(entry.name) in tree or _named_ours(entry):
            ours += count
        else:
            others += count
    return ours, others


@dataclass
class SectionLoad:
    """What the machine was doing around one section."""

    cores: int
    loadavg_before: float
    loadavg_after: float | None = None
    settled_s: float = 0.0  # how long the section waited for the load average to fall first
    ours_runnable: list[int] = field(default_factory=list)
    others_runnable: list[int] = field(default_factory=list)

    @property
    def ours_mean(self) -> float:
        return _mean(self.ours_runnable)

    @property
    def others_mean(self) -> float:
        return _mean(self.others_runnable)

    @property
    def loaded(self) -> bool:
        """Whether the section's figures were measured while other work loaded the machine past its cores."""
        contended = self.others_mean >= CONTENDING and self.ours_mean + self.others_mean > self.cores
        return self.loadavg_before > self.cores or self.others_mean > self.cores or contended

    def to_dict(self) -> dict:
        return {"cores": self.cores, "loadavg_before": self.loadavg_before, "loadavg_after": self.loadavg_after,
                "settled_s": self.settled_s, "ours_runnable_mean": self.ours_mean,
                "others_runnable_mean": self.others_mean,
                "others_runnable_max": max(self.others_runnable, default=0), "loaded": self.loaded}


def _mean(xs: list[int]) -> float:
    return sum(xs) / len(xs) if xs else 0.0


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
            ours, others = runnable(self.root)
            self.load.ours_runnable.append(ours)
            self.load.others_runnable.append(others)
            if self._stop.wait(self.every_s):
                return

    def __enter__(self) -> SectionLoad:
        self._thread.start()
        return self.load

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.load.loadavg_after = os.getloadavg()[0]
