"""The order of an epoch's steps, which decides which steps share a minibatch. No torch import
here (PPOConfig reads MINIBATCH_ORDERS, and building the CLI stays fast); ``by_width`` takes and
gives torch tensors."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

MINIBATCH_ORDERS = ("by-width", "random")


def by_width(perm: torch.Tensor, counts: torch.Tensor, steps: int, minibatches: int,
             gen: torch.Generator) -> torch.Tensor:
    """``perm`` reordered so that each of an epoch's minibatches holds steps of about one AV count.

    The steps that sit out the epoch stay the ones ``perm`` leaves out (a random remainder, not
    the widest); the others are sorted by their AV count (ties keep ``perm``'s random order), cut
    into ``minibatches`` of ``steps``, and the minibatches shuffled. A minibatch of random steps
    is padded to its widest step: about 1.6x the real AV tokens and 2.3x the real attention pairs
    of an untrained policy's batch, sorted about 1.01x of each (`avfleet bench --sections update`,
    docs/BENCHMARKS.md)."""
    import torch

    used = min(minibatches * steps, len(perm))  # a batch shorter than a minibatch is one minibatch
    kept = perm[:used]
    kept = kept[torch.sort(counts[kept], stable=True).indices]
    order = torch.randperm(minibatches, generator=gen)
    return torch.cat([kept.view(minibatches, -1)[order].reshape(-1), perm[used:]])
