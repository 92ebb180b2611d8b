"""Receiver-side communication models: which neighbour observations a vehicle hears each step.

A directed link is (receiver vehicle, sender vehicle). Each link draws from its own random stream,
seeded from the communication seed, the episode and the two vehicle ids (SUMO reuses ids from
one episode to the next), and consumes exactly one draw per
control step whatever happens to the messages. So the losses are a function of (seed, link,
step) alone: the ROS fleet and the in-process evaluator drop the same observations, and changing
the communication model changes nothing in the traffic's own random streams.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np


class CommError(ValueError):
    """An invalid communication setting."""


@dataclass(frozen=True)
class CommConfig:
    loss: float = 0.0                 # Bernoulli loss probability per link and step
    range_m: float | None = None      # links longer than this (m, along the road) never deliver
    seed: int = 0                     # communication seed, independent of the traffic seed

    def __post_init__(self):
        if not (isinstance(self.loss, (int, float)) and 0.0 <= self.loss <= 1.0):
            raise CommError(f"loss must be a probability in [0, 1], got {self.loss!r}")
        if self.range_m is not None and not (math.isfinite(self.range_m) and self.range_m >= 0):
            raise CommError(f"range_m must be a distance >= 0 m, got {self.range_m!r}")
        if not (isinstance(self.seed, int) and 0 <= self.seed < 2**63):
            raise CommError(f"seed must be a non-negative integer, got {self.seed!r}")


def _id_key(vehicle_id: str) -> int:
    # Python's hash() is salted per process; the ROS nodes and the evaluator must agree.
    return int.from_bytes(hashlib.blake2b(vehicle_id.encode(), digest_size=8).digest(), "little")


class BernoulliLink:
    """One directed link losing each step's message independently with probability p."""

    def __init__(self, p: float, seed: int, receiver: str, sender: str, episode: int = 0):
        self.p = p
        self._rng = np.random.default_rng([seed, episode, _id_key(receiver), _id_key(sender)])
        self._next_step = 0  # the stream starts at step 0 however late the link is first used

    def delivered(self, step: int) -> bool:
        """Whether the message of ``step`` gets through. Steps must not go backwards."""
        if step < self._next_step:
            raise ValueError(f"link asked for step {step} after step {self._next_step - 1}")
        draws = self._rng.random(step - self._next_step + 1)  # one draw per step, skipped ones too
        self._next_step = step + 1
        return bool(draws[-1] >= self.p)


class Receiver:
    """What one vehicle hears: applies range and loss to each neighbour's observation."""

    def __init__(self, config: CommConfig, vehicle_id: str, episode: int = 0):
        self.config = config
        self.vehicle_id = vehicle_id
        self.episode = episode
        self._links: dict[str, BernoulliLink] = {}
        self.offered_count = 0  # neighbour messages that reached the receiver's radio
        self.heard_count = 0    # ... and survived range and loss

    def hears(self, sender: str, step: int, distance_m: float) -> bool:
        link = self._links.get(sender)
        if link is None:
            link = self._links[sender] = BernoulliLink(self.config.loss, self.config.seed,
                                                        self.vehicle_id, sender, self.episode)
        got = link.delivered(step)  # drawn before the range test: range never shifts the stream
        self.offered_count += 1
        if self.config.range_m is not None and abs(distance_m) > self.config.range_m:
            return False
        self.heard_count += got
        return got
