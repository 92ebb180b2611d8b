"""Whether a controller's bridge is there: what a controller waits for until one appears, and when
it has been gone for ``gone_after_s`` (0: wait for a new one forever).

The newest authentic message heard from the bridge says it is there; when none is that recent, the
ROS graph is asked (a costlier look-up). A bridge that exits leaves the graph at once; one that was
killed stays on it until its DDS lease runs out (20 s).
"""

from __future__ import annotations

from collections.abc import Callable

WAITING = "waiting"  # no bridge seen yet: time to say so again
GONE = "gone"        # seen, and gone for longer than gone_after_s


class BridgePresence:
    """The rule, on the monotonic clock: checked at most every ``CHECK_EVERY_S``, waiting said at
    most every ``SAY_EVERY_S``."""

    CHECK_EVERY_S = 1.0
    SAY_EVERY_S = 10.0

    def __init__(self, gone_after_s: float, now: float):
        self.gone_after_s = gone_after_s
        self.seen_at: float | None = None
        self._checked = now
        self._said = -float("inf")  # the first check without a bridge says so

    def due(self, now: float) -> bool:
        """Whether it is time to check again (a check is then expected)."""
        if now - self._checked < self.CHECK_EVERY_S:
            return False
        self._checked = now
        return True

    def check(self, now: float, heard: float | None, on_graph: Callable[[], bool]) -> str | None:
        """WAITING, GONE or None (there, or nothing to say), given the time the bridge was last
        ``heard`` (None: never) and ``on_graph()``, whether the graph holds it now."""
        if heard is not None and now - heard < self.gone_after_s:
            self.seen_at = max(self.seen_at or heard, heard)
            return None
        if on_graph():
            self.seen_at = now
            return None
        if heard is not None:
            self.seen_at = max(self.seen_at or heard, heard)
        if self.seen_at is None:
            if now - self._said >= self.SAY_EVERY_S:
                self._said = now
                return WAITING
            return None
        return GONE if self.gone_after_s and now - self.seen_at > self.gone_after_s else None
