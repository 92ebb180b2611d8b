"""The messages one slot's controller gathers for each step, and when a step may be answered.

A step is complete when the slot's own observation, the roster and the observation of every other
slot the roster lists are in; it is answered then, or at the gather timeout after its own
observation with what it has. Until then the step waits, and the subscriptions are polled every
``REPOLL_S`` (a message DDS holds may not have been announced). Once a step is answered, what
arrives for it or an older step is dropped.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

# How long a bound step may wait for its roster or neighbours before the subscriptions are polled.
REPOLL_S = 0.02

Key = tuple[int, int]  # (episode, step)


@dataclass
class StepBuffer:
    own: object | None = None              # this slot's Observation
    others: dict[int, object] = field(default_factory=dict)  # slot -> Observation
    heard: dict[int, object] = field(default_factory=dict)   # slot -> its Observation as a Heard
    expected: set[int] | None = None       # bound slots from the roster, without this one
    deadline: float | None = None          # perf_counter time to act regardless
    next_poll: float | None = None         # perf_counter time to poll the subscriptions

    def missing(self) -> str | None:
        """What the step still waits for, or None when it is complete."""
        if self.expected is None:
            return "the roster"
        absent = self.expected - self.others.keys()
        return f"slots {sorted(absent)}" if absent else None


class StepGather:
    """The unanswered steps of one slot, each with its buffer."""

    def __init__(self, timeout_s: float):
        self.timeout_s = timeout_s
        self.buffers: dict[Key, StepBuffer] = {}
        self.last_acted: Key = (-1, -1)

    def buffer(self, key: Key) -> StepBuffer | None:
        """The buffer of step ``key``, or None once that step is answered (late traffic is dropped)."""
        if key <= self.last_acted:
            return None
        buf = self.buffers.get(key)
        if buf is None:
            buf = self.buffers[key] = StepBuffer()
        return buf

    def answered(self, key: Key) -> None:
        """Step ``key`` needs nothing more: neither it nor an older step is kept."""
        self.last_acted = key
        self.buffers = {k: b for k, b in self.buffers.items() if k > key}

    def start(self, buf: StepBuffer, own: Any, now: float) -> None:
        """The slot's own observation is in: the step's gather timeout and first poll run from ``now``."""
        buf.own = own
        buf.deadline, buf.next_poll = now + self.timeout_s, now + REPOLL_S

    def waiting(self) -> Iterator[tuple[Key, StepBuffer]]:
        """The unanswered steps whose own observation is in, in the order they were first heard of;
        answering one while iterating is allowed."""
        for key, buf in list(self.buffers.items()):
            if buf.deadline is not None and key > self.last_acted:
                yield key, buf
