"""Scenario fields drawn per episode from the episode's traffic seed (docs/scenario.md, "Random traffic").

A field of ``config.SAMPLED_FIELDS`` may hold a distribution spec instead of a value:

    uniform:LO:HI      a number drawn uniformly from [LO, HI] (rounded to 6 decimals)
    choice:A|B|...     one of the options, each as likely (numbers, or the names of inflow_process)

The config keeps the spec; ``ScenarioConfig.for_episode(seed)`` is the concrete config of the
episode with that traffic seed. Each field's value is a function of the seed and the field's name
alone (a SHA-256 of both), so the same seed gives the same traffic wherever an episode runs
(``MergeSimulation.reset`` draws it: ``avfleet eval``, training rollouts, the ROS bridge, the
PettingZoo env), a field's draw does not change when another field is sampled too, and nothing
depends on numpy's or Python's generator versions. No other module of the package is imported
here: config.py wraps a ``SpecError`` into a ``ScenarioError`` naming the field.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass

DISTRIBUTIONS = ("uniform", "choice")
FORMS = "uniform:LO:HI or choice:A|B|..."
DECIMALS = 6  # a drawn number is rounded to this many decimals: the value recorded is the value used

_SPEC_RE = re.compile(r"([A-Za-z_]+):(.*)", re.DOTALL)


class SpecError(ValueError):
    """A distribution spec that cannot be drawn from; the message says why."""


def is_spec(value: object) -> bool:
    """Whether ``value`` is written as a distribution spec (``NAME:...``), valid or not."""
    return isinstance(value, str) and _SPEC_RE.fullmatch(value.strip()) is not None


def _number(text: str, spec: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise SpecError(f"{spec!r}: {text.strip()!r} is not a number") from None
    if not math.isfinite(x):
        raise SpecError(f"{spec!r}: {text.strip()!r} is not finite")
    return x


def _text(x: float | str) -> str:
    return x if isinstance(x, str) else repr(float(x))


@dataclass(frozen=True)
class Spec:
    """A parsed spec: ``kind`` "uniform" (``values`` = (lo, hi)) or "choice" (``values`` = the options)."""

    kind: str
    values: tuple

    @property
    def text(self) -> str:
        """The canonical spec: what the config holds."""
        sep = ":" if self.kind == "uniform" else "|"
        return f"{self.kind}:" + sep.join(_text(v) for v in self.values)

    def candidates(self) -> tuple:
        """The values that bound every draw (a field's valid range is an interval: its ends suffice)."""
        return self.values

    def draw(self, u: float) -> float | str:
        """The value at ``u`` in [0, 1)."""
        if self.kind == "uniform":
            lo, hi = self.values
            return min(max(round(lo + u * (hi - lo), DECIMALS), lo), hi)
        return self.values[min(int(u * len(self.values)), len(self.values) - 1)]


def parse(value: str, *, numeric: bool, options: tuple[str, ...] = ()) -> Spec:
    """The spec ``value`` of a numeric field, or of a field whose values are ``options``."""
    m = _SPEC_RE.fullmatch(value.strip())
    if m is None:
        raise SpecError(f"{value!r} is not a distribution spec; give {FORMS}")
    kind, rest = m.group(1), m.group(2)
    if kind not in DISTRIBUTIONS:
        raise SpecError(f"unknown distribution {kind!r} in {value!r}; known: {FORMS}")
    if kind == "uniform":
        if not numeric:
            raise SpecError(f"{value!r}: uniform draws numbers; this field takes one of "
                            f"{', '.join(options)}: give choice:{'|'.join(options)}")
        parts = rest.split(":")
        if len(parts) != 2:
            raise SpecError(f"{value!r}: uniform takes two numbers, uniform:LO:HI")
        lo, hi = (_number(p, value) for p in parts)
        if lo > hi:
            raise SpecError(f"{value!r}: LO {lo!r} is above HI {hi!r}")
        return Spec("uniform", (lo, hi))
    items = [p.strip() for p in rest.split("|")]
    if not rest.strip() or any(not p for p in items):
        raise SpecError(f"{value!r}: choice takes one or more options, choice:A|B|...")
    if numeric:
        return Spec("choice", tuple(_number(p, value) for p in items))
    unknown = [p for p in items if p not in options]
    if unknown:
        raise SpecError(f"{value!r}: {', '.join(map(repr, unknown))} not among {', '.join(options)}")
    return Spec("choice", tuple(items))


def unit(seed: int, field: str) -> float:
    """A number in [0, 1) that depends on the traffic seed and the field's name alone."""
    digest = hashlib.sha256(f"avfleet scenario draw:{int(seed)}:{field}".encode()).digest()
    return (int.from_bytes(digest[:8], "big") >> 11) / float(1 << 53)
