"""Receiver-side communication models: which neighbour observations a vehicle hears each step.

A directed link is (receiver vehicle, sender vehicle). Each link draws from its own random stream,
seeded from the communication seed, the episode and the two vehicle ids (SUMO reuses ids from
one episode to the next), and consumes the same draws per control step whatever happens to the
messages. So the losses are a function of (seed, episode, link, step) alone: the ROS fleet and
the in-process evaluator drop the same observations, and changing the communication model
changes nothing in the traffic's own random streams.

Models, per link: Bernoulli loss with probability ``loss``; or Gilbert-Elliott burst loss, a
two-state Markov chain (good -> bad with ``p_gb``, bad -> good with ``p_bg``, loss rates
``loss_good``/``loss_bad``). On top of either: ``delay`` (a message sent at step s arrives at step
s + delay), ``range_m`` (a link longer than that, along the road, delivers nothing), and
``max_age``: what a receiver does between receptions (``stale="mask"``: the neighbour is masked
out unless this step's message arrived; ``stale="reuse"``: its last copy is used while it is at
most ``max_age`` steps old).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

MODELS = ("bernoulli", "gilbert-elliott")
STALE_POLICIES = ("mask", "reuse")


class CommError(ValueError):
    """An invalid communication setting."""


def _prob(name: str, v: object) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
        raise CommError(f"{name} must be a probability in [0, 1], got {v!r}")


@dataclass(frozen=True)
class CommConfig:
    model: str = "bernoulli"
    loss: float = 0.0                 # bernoulli: loss probability per link and step
    p_gb: float = 0.0                 # gilbert-elliott: P(good -> bad) per step
    p_bg: float = 1.0                 # gilbert-elliott: P(bad -> good) per step
    loss_good: float = 0.0            # gilbert-elliott: loss rate in the good state
    loss_bad: float = 1.0             # gilbert-elliott: loss rate in the bad state
    delay: int = 0                    # steps between sending and arrival
    range_m: float | None = None      # links longer than this (m, along the road) never deliver
    max_age: int | None = None        # oldest copy (steps) a receiver may use; None: delay
    stale: str = "mask"               # between receptions: "mask" the neighbour or "reuse" its last copy
    seed: int = 0                     # communication seed, independent of the traffic seed

    def __post_init__(self):
        if self.model not in MODELS:
            raise CommError(f"model must be one of {', '.join(MODELS)}, got {self.model!r}")
        for name in ("loss", "p_gb", "p_bg", "loss_good", "loss_bad"):
            _prob(name, getattr(self, name))
        if self.model == "gilbert-elliott" and self.p_gb + self.p_bg == 0:
            raise CommError("p_gb and p_bg cannot both be 0 (the chain never moves)")
        if not (isinstance(self.delay, int) and self.delay >= 0):
            raise CommError(f"delay must be a whole number of steps >= 0, got {self.delay!r}")
        if self.range_m is not None and not (math.isfinite(self.range_m) and self.range_m >= 0):
            raise CommError(f"range_m must be a distance >= 0 m, got {self.range_m!r}")
        if self.max_age is not None and not (isinstance(self.max_age, int) and self.max_age >= self.delay):
            raise CommError(f"max_age must be a whole number of steps >= delay ({self.delay}), got {self.max_age!r}")
        if self.stale not in STALE_POLICIES:
            raise CommError(f"stale must be one of {', '.join(STALE_POLICIES)}, got {self.stale!r}")
        if not (isinstance(self.seed, int) and 0 <= self.seed < 2**63):
            raise CommError(f"seed must be a non-negative integer, got {self.seed!r}")

    @property
    def oldest_usable(self) -> int:
        return self.delay if self.max_age is None else self.max_age

    @property
    def mean_loss(self) -> float:
        """Long-run fraction of messages lost (before range)."""
        if self.model == "bernoulli":
            return self.loss
        pi_bad = self.p_gb / (self.p_gb + self.p_bg)
        return (1 - pi_bad) * self.loss_good + pi_bad * self.loss_bad

    @property
    def mean_burst_length(self) -> float:
        """Mean number of consecutive steps lost, as implied by the model."""
        if self.model == "bernoulli":
            return math.inf if self.loss == 1 else 1.0 / (1.0 - self.loss)
        return mean_burst_length_ge(self.p_gb, self.p_bg, self.loss_good, self.loss_bad)

    def describe(self) -> str:
        if self.model == "bernoulli":
            text = f"Bernoulli loss {self.loss:g}"
        else:
            text = (f"Gilbert-Elliott p_gb={self.p_gb:g} p_bg={self.p_bg:g} loss_good={self.loss_good:g} "
                    f"loss_bad={self.loss_bad:g}: mean loss {self.mean_loss:.3f}, "
                    f"mean burst {self.mean_burst_length:.2f} steps")
        if self.delay:
            text += f", delay {self.delay} step(s)"
        if self.range_m is not None:
            text += f", range {self.range_m:g} m"
        if self.stale == "reuse":
            text += f", reuse copies up to {self.oldest_usable} step(s) old"
        return text


def mean_burst_length_ge(p_gb: float, p_bg: float, loss_good: float, loss_bad: float) -> float:
    """Mean length of a run of consecutive losses of a Gilbert-Elliott link in steady state.

    The loss process is a hidden Markov chain; with state x_t and loss L_t, a burst continues from
    a lost step in state s with P(next lost | s) = sum_s' P(s'|s) loss(s'). Solving the run length
    from the distribution of the state at a burst's first step gives the closed form below.
    """
    P = np.array([[1 - p_gb, p_gb], [p_bg, 1 - p_bg]])
    ell = np.array([loss_good, loss_bad])
    pi = np.array([p_bg, p_gb]) / (p_gb + p_bg)
    lost_matrix = P * ell[None, :]        # move to s' and lose there
    # State distribution at the first lost step of a burst: a delivered step followed by a loss.
    start = (pi * (1 - ell)) @ lost_matrix
    if start.sum() == 0:
        return math.inf
    start = start / start.sum()
    # Expected run length from state s (already lost): E = 1 + lost_matrix @ E.
    try:
        expected = np.linalg.solve(np.eye(2) - lost_matrix, np.ones(2))
    except np.linalg.LinAlgError:
        return math.inf
    return float(start @ expected)


def _id_key(vehicle_id: str) -> int:
    # Python's hash() is salted per process; the ROS nodes and the evaluator must agree.
    return int.from_bytes(hashlib.blake2b(vehicle_id.encode(), digest_size=8).digest(), "little")


class Link:
    """One directed link's loss process; exactly two draws per step, skipped steps included."""

    def __init__(self, config: CommConfig, receiver: str, sender: str, episode: int = 0):
        self.config = config
        self._rng = np.random.default_rng([config.seed, episode, _id_key(receiver), _id_key(sender)])
        self._next_step = 0  # the stream starts at step 0 however late the link is first used
        self._bad = False

    def delivered(self, step: int) -> bool:
        """Whether the message sent at ``step`` gets through. Steps must not go backwards."""
        if step < self._next_step:
            raise ValueError(f"link asked for step {step} after step {self._next_step - 1}")
        c = self.config
        if c.model == "bernoulli" and c.loss == 0:
            self._next_step = step + 1  # every message gets through whatever the draws: none are made
            return True
        draws = self._rng.random((step - self._next_step + 1, 2))
        self._next_step = step + 1
        if c.model == "bernoulli":
            return bool(draws[-1, 1] >= c.loss)
        for move, lose in draws:
            # First the state moves, then the message of that step is lost at the state's rate.
            self._bad = (move >= c.p_bg) if self._bad else (move < c.p_gb)
            got = lose >= (c.loss_bad if self._bad else c.loss_good)
        return bool(got)


@dataclass
class LinkStats:
    offered: int = 0    # messages sent to this receiver
    delivered: int = 0  # ... that survived loss and range

    @property
    def ratio(self) -> float | None:
        return self.delivered / self.offered if self.offered else None

    def add(self, other: LinkStats) -> None:
        self.offered += other.offered
        self.delivered += other.delivered


@dataclass
class _Copy:
    sent_step: int
    item: object


@dataclass
class Receiver:
    """What one vehicle hears: loss, range, delay and staleness applied to each neighbour."""

    config: CommConfig
    vehicle_id: str
    episode: int = 0
    stats: dict[str, LinkStats] = field(default_factory=dict)
    _links: dict[str, Link] = field(default_factory=dict)
    _inflight: dict[str, list[_Copy]] = field(default_factory=dict)  # delivered, not yet arrived
    _latest: dict[str, _Copy] = field(default_factory=dict)          # newest arrived copy

    def offer(self, sender: str, step: int, item: object, distance_m: float) -> None:
        """A neighbour's message sent at ``step``; ``distance_m`` between the two vehicles then."""
        link = self._links.get(sender)
        if link is None:
            link = self._links[sender] = Link(self.config, self.vehicle_id, sender, self.episode)
        got = link.delivered(step)  # drawn before the range test: range never shifts the stream
        if self.config.range_m is not None and abs(distance_m) > self.config.range_m:
            got = False
        s = self.stats.setdefault(sender, LinkStats())
        s.offered += 1
        s.delivered += got
        if got:
            self._inflight.setdefault(sender, []).append(_Copy(step, item))

    def heard(self, step: int) -> dict[str, object]:
        """Sender -> the copy this receiver uses at ``step`` (arrived, and young enough)."""
        out = {}
        oldest = self.config.oldest_usable
        for sender in list(self._inflight.keys() | self._latest.keys()):
            pending = self._inflight.get(sender, [])
            arrived = [c for c in pending if c.sent_step + self.config.delay <= step]
            if arrived:
                self._latest[sender] = arrived[-1]
                self._inflight[sender] = [c for c in pending if c.sent_step + self.config.delay > step]
            copy = self._latest.get(sender)
            if copy is None:
                continue
            age = step - copy.sent_step
            if age > oldest:
                del self._latest[sender]
                continue
            if self.config.stale == "reuse" or age == self.config.delay:
                out[sender] = copy.item
        return out

    def totals(self) -> LinkStats:
        """All links of this receiver together."""
        total = LinkStats()
        for s in self.stats.values():
            total.add(s)
        return total


def parse_comm(spec: str | None, **overrides) -> CommConfig:
    """``"model=gilbert-elliott,p_gb=0.05,p_bg=0.25,delay=1"`` (any CommConfig fields) -> CommConfig.

    ``overrides`` (e.g. from --loss / --comm-range) apply on top, when not None."""
    fields = {f: t for f, t in CommConfig.__annotations__.items()}
    values: dict = {}
    for part in filter(None, (p.strip() for p in (spec or "").split(","))):
        key, eq, raw = part.partition("=")
        key = key.strip().replace("-", "_")
        if not eq or key not in fields:
            raise CommError(f"bad --comm entry {part!r}: expected NAME=VALUE with NAME one of "
                            f"{', '.join(fields)}")
        raw = raw.strip()
        kind = fields[key]
        try:
            if key in ("model", "stale"):
                values[key] = raw
            elif "int" in kind:
                values[key] = None if raw.lower() == "none" else int(raw)
            else:
                values[key] = None if raw.lower() == "none" else float(raw)
        except ValueError:
            raise CommError(f"bad --comm entry {part!r}: {raw!r} is not a number") from None
    values.update({k: v for k, v in overrides.items() if v is not None})
    return CommConfig(**values)


def training_mask(config: CommConfig, links: dict, ids: list[str], positions: np.ndarray | Sequence[float],
                  step: int, episode: int) -> np.ndarray:
    """The (N, N) kept-edge mask of one step, as the trainer's batched forward needs it.

    ``keep[i, j]``: receiver i hears sender j this step, from the same per-link streams a
    Receiver uses (``links`` carries them across the steps of an episode). Delays and stale copies
    have no place in a one-step mask; ``check_trainable`` refuses them.
    """
    n = len(ids)
    keep = np.eye(n, dtype=bool)
    for i, rx in enumerate(ids):
        for j, tx in enumerate(ids):
            if i == j:
                continue
            link = links.get((rx, tx))
            if link is None:
                link = links[(rx, tx)] = Link(config, rx, tx, episode)
            got = link.delivered(step)
            if config.range_m is not None and abs(positions[j] - positions[i]) > config.range_m:
                got = False
            keep[i, j] = got
    return keep


def check_trainable(config: CommConfig) -> None:
    if config.delay or config.stale != "mask" or config.max_age is not None:
        raise CommError("training supports loss models and range only (no delay, max_age or stale=reuse): "
                        "the trainer's batched step sees this step's observations")
