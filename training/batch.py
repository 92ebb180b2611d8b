"""The training batch: every control step of an iteration's episodes, padded to one AV width.

A step holds a variable number of AVs; the batch pads them into (steps, AVs, ...) tensors with
masks, and an epoch of SGD cuts it into minibatches. Both the policy's and the value's half of
the PPO update (``value_update``) take their minibatches through ``epoch_minibatches``. With the
centralised critic (``--critic global``) the batch also holds each step's global state, its
vehicle rows padded the same way to the most vehicles of a step, which only the critic reads.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .trajectory import Trajectory

# Compiled code rounds a minibatch's width up to a multiple of these: one compiled variant per
# bucket, not per count. A step holds up to about 60 AVs but 20-130 vehicles.
AV_BUCKET = 4
VEHICLE_BUCKET = 16


def _bucket(n: int, step: int = AV_BUCKET) -> int:
    """The padded width of a minibatch with at most ``n`` rows (AVs, or vehicles with ``step``
    VEHICLE_BUCKET) when the loss is compiled."""
    return max(step, -(-n // step) * step)


def width_of(counts: torch.Tensor, bucketed: bool, step: int = AV_BUCKET) -> int:
    """The width to cut steps with these row ``counts`` to: their largest set, rounded up to
    ``_bucket(.., step)`` for compiled code."""
    n = int(counts.max()) if len(counts) else 0
    return _bucket(n, step) if bucketed else n


@dataclass
class Batch:
    obs: torch.Tensor        # (T, N, D)
    pos: torch.Tensor        # (T, N) float64
    mask: torch.Tensor       # (T, N) AVs present
    ctl: torch.Tensor        # (T, N) AVs controlled
    actions: torch.Tensor    # (T, N)
    old_mean: torch.Tensor   # (T, N) the behaviour policy: the Gaussian each action was sampled from
    old_lv: torch.Tensor     # (T, N)
    edges: torch.Tensor | None  # (T, N, N)
    counts: torch.Tensor     # (T,)
    rewards: np.ndarray      # (T,)
    episode_slices: list[slice]
    pi_graph: tuple | None = None  # the policy's attention graph (with the dropped edges), per step
    vf_graph: tuple | None = None  # the value's (all edges)
    # the global states (merge_scenario.global_state), with --critic global only: the centralised
    # critic's input, which the policy's half never reads (not in ``tensors``)
    global_vehicles: torch.Tensor | None = None  # (T, M, C) vehicle rows, M a multiple of VEHICLE_BUCKET
    global_mask: torch.Tensor | None = None      # (T, M) real rows
    global_scalars: torch.Tensor | None = None   # (T, K)
    global_counts: torch.Tensor | None = None    # (T,) vehicles per step

    def __len__(self) -> int:
        return len(self.counts)

    def add_graphs(self, net) -> None:
        """Edge classes and context masks depend only on positions and masks: computed once."""
        self.pi_graph = net.graph(self.pos, self.mask, self.edges)
        self.vf_graph = self.pi_graph if self.edges is None else net.graph(self.pos, self.mask, None)

    def tensors(self) -> dict[str, Any]:
        """The per-step tensors a loss reads, by the names ``minibatch`` gives them."""
        return {"obs": self.obs, "pos": self.pos, "mask": self.mask, "ctl": self.ctl, "actions": self.actions,
                "old_mean": self.old_mean, "old_lv": self.old_lv, "edges": self.edges, "pi_graph": self.pi_graph,
                "vf_graph": self.vf_graph}

    def minibatch(self, idx: torch.Tensor, width: int | None = None) -> dict[str, Any]:
        """Steps ``idx``, padded to ``width`` AVs (default: the most AVs among those steps)."""
        n = (int(self.counts[idx].max()) if len(idx) else 0) if width is None else width
        return {k: _cut(_take(v, idx), slice(None), n, _agent_axes(k)) for k, v in self.tensors().items()}

    def global_tensors(self) -> dict[str, Any]:
        """The per-step tensors of the global states, what the centralised critic reads."""
        return {"global_vehicles": self.global_vehicles, "global_mask": self.global_mask,
                "global_scalars": self.global_scalars}

    def global_minibatch(self, idx: torch.Tensor, width: int) -> dict[str, Any]:
        """The global states of steps ``idx``, their vehicle rows cut to ``width``."""
        return {k: _cut(_take(v, idx), slice(None), width, _agent_axes(k)) for k, v in self.global_tensors().items()}


def _pad_rows(counts: np.ndarray, rows: np.ndarray, width: int, fill=0) -> np.ndarray:
    """Scatter concatenated per-step rows (S, ...) into a padded (T, width, ...) array."""
    T = len(counts)
    out = np.full((T, width, *rows.shape[1:]), fill, dtype=rows.dtype)
    if len(rows):
        step = np.repeat(np.arange(T), counts)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        slot = np.arange(len(rows)) - np.repeat(starts, counts)
        out[step, slot] = rows
    return out


def make_batch(trajs: Sequence[Trajectory]) -> Batch:
    counts = np.concatenate([t.counts for t in trajs]).astype(np.int64)
    width = int(counts.max()) if len(counts) else 0
    obs = _pad_rows(counts, np.concatenate([t.obs for t in trajs]), width)
    pos = _pad_rows(counts, np.concatenate([t.pos for t in trajs]), width)
    act = _pad_rows(counts, np.concatenate([t.actions for t in trajs]), width)
    old_mean = _pad_rows(counts, np.concatenate([t.means for t in trajs]), width)
    old_lv = _pad_rows(counts, np.concatenate([t.log_vars for t in trajs]), width)
    ctl = _pad_rows(counts, np.concatenate([t.controlled for t in trajs]), width, False)
    mask = np.arange(width)[None, :] < counts[:, None]
    edges = None
    if trajs and trajs[0].edges is not None:
        edges = np.zeros((len(counts), width, width), bool)
        flat = np.concatenate([t.edges for t in trajs])
        off = 0
        for k, n in enumerate(counts):
            if n:
                edges[k, :n, :n] = flat[off:off + n * n].reshape(n, n)
                off += n * n
    slices, start = [], 0
    for t in trajs:
        slices.append(slice(start, start + t.steps))
        start += t.steps
    b = Batch(torch.from_numpy(obs), torch.from_numpy(pos), torch.from_numpy(mask), torch.from_numpy(ctl),
              torch.from_numpy(act), torch.from_numpy(old_mean), torch.from_numpy(old_lv),
              None if edges is None else torch.from_numpy(edges), torch.from_numpy(counts),
              np.concatenate([t.rewards for t in trajs]), slices)
    if trajs and trajs[0].global_counts is not None:
        _add_global_states(b, trajs)
    return b


def _add_global_states(b: Batch, trajs: Sequence[Trajectory]) -> None:
    """The trajectories' global states into ``b``, the vehicle rows padded to the bucket of the most
    vehicles of a step (so that compiled code can cut any bucketed width from them)."""
    counts = np.concatenate([t.global_counts for t in trajs]).astype(np.int64)
    width = _bucket(int(counts.max()) if len(counts) else 0, VEHICLE_BUCKET)
    b.global_vehicles = torch.from_numpy(_pad_rows(counts, np.concatenate([t.global_vehicles for t in trajs]), width))
    b.global_mask = torch.from_numpy(np.arange(width)[None, :] < counts[:, None])
    b.global_scalars = torch.from_numpy(np.concatenate([t.global_scalars for t in trajs]))
    b.global_counts = torch.from_numpy(counts)


def pad_batch(b: Batch, width: int) -> Batch:
    """``b`` with the agent axis padded to ``width`` (fixed shapes for the compiled loss)."""
    extra = width - b.obs.shape[1]
    F = torch.nn.functional
    p2 = lambda x: F.pad(x, (0, extra))  # noqa: E731
    eye = torch.eye(width, dtype=torch.bool)
    pad_graph = lambda g: None if g is None else (F.pad(g[0], (0, extra, 0, extra)),  # noqa: E731
                                                   F.pad(g[1], (0, extra, 0, extra)) | eye)
    nb = Batch(F.pad(b.obs, (0, 0, 0, extra)), p2(b.pos), p2(b.mask), p2(b.ctl), p2(b.actions),
               p2(b.old_mean), p2(b.old_lv), None if b.edges is None else F.pad(b.edges, (0, extra, 0, extra)),
               b.counts, b.rewards, b.episode_slices, global_vehicles=b.global_vehicles, global_mask=b.global_mask,
               global_scalars=b.global_scalars, global_counts=b.global_counts)
    nb.pi_graph = pad_graph(b.pi_graph)
    nb.vf_graph = nb.pi_graph if b.vf_graph is b.pi_graph else pad_graph(b.vf_graph)
    return nb


# per-step tensors with two agent axes (T, N, N), and those with none but more than one dimension (T, K);
# every other one has one, (T, N, ...), or is (T,)
SQUARE = ("edges", "pi_graph", "vf_graph")
PER_STEP = ("global_scalars",)


def _agent_axes(name: str) -> int:
    return 2 if name in SQUARE else 0 if name in PER_STEP else 1


def _take(x, idx: torch.Tensor):
    """Steps ``idx`` of a per-step tensor (or tuple of them)."""
    if x is None:
        return None
    return tuple(g[idx] for g in x) if isinstance(x, tuple) else x[idx]


def _cut(x, rows: slice, n: int, axes: int):
    """Rows ``rows`` of a per-step tensor (or tuple of them), its ``axes`` agent axes cut to ``n``."""
    if x is None:
        return None
    if isinstance(x, tuple):
        return tuple(_cut(g, rows, n, axes) for g in x)
    if x.dim() == 1 or axes == 0:
        return x[rows]
    return x[rows, :n, :n] if axes == 2 else x[rows, :n]


def epoch_minibatches(tensors: dict[str, Any], counts: torch.Tensor, perm: torch.Tensor, steps: int,
                      minibatches: int, bucketed: bool, bucket: int = AV_BUCKET) -> Iterator[dict[str, Any]]:
    """One epoch's minibatches of ``steps`` steps in the order ``perm`` (the remainder sits out).

    ``tensors``: per-step tensors by name (graphs as tuples; the names in ``SQUARE`` have two agent
    axes). Each is gathered once in the epoch's order and the minibatches are slices of that
    (views): one gather per tensor per epoch instead of one per minibatch. Each minibatch is cut
    to its own largest AV set (``counts``: the rows per step, AVs or the global states' vehicles),
    rounded up to a multiple of ``bucket`` if ``bucketed`` (the compiled losses; the tensors must
    then be padded to the bucket of the batch's largest set). Not to the batch's
    largest set: one step with a rare wide set would widen every minibatch, and a step's cost
    grows with the width (docs/training.md).
    """
    order = perm[:minibatches * steps]
    gathered = {k: _take(v, order) for k, v in tensors.items()}
    counts = counts[order]
    for k in range(minibatches):
        rows = slice(k * steps, (k + 1) * steps)
        n = width_of(counts[rows], bucketed, bucket)
        yield {name: _cut(v, rows, n, _agent_axes(name)) for name, v in gathered.items()}
