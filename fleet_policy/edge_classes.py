"""Edge classes of the attention graph: relative rank along the road (Shaw et al. 2018).

The AVs are ordered by their distance to the network exit, smallest first (rank 0 is the AV
furthest ahead). For a query AV ``i`` and a neighbour ``j``, the rank offset is
``rank(j) - rank(i)``: negative when ``j`` is ahead of ``i``, positive when behind. With
``max_rel_pos = k`` the offset is clipped to ``[-k, k]`` and shifted by ``k`` to give a class
index in ``0 .. 2k`` (``C = 2k + 1`` classes; class ``k`` is "same rank", i.e. ``i`` itself).

Ranks are counted *within the query's own context*: the set of AVs that ``i`` attends to
(itself plus the neighbours whose edges are present). With every edge present this is the usual
fleet-wide rank. With deleted edges (edge dropout, lost messages) it is exactly what a vehicle
can compute from the neighbours it heard, so the batched call and the single-agent call agree.

Ties (equal positions) share a rank: ``rank(j)`` counts the context members strictly ahead of
``j``. This keeps the classes independent of the order in which agents are listed.
"""

from __future__ import annotations

import torch


def context_mask(agent_mask: torch.Tensor, edge_mask: torch.Tensor | None = None) -> torch.Tensor:
    """``ctx[b, i, j]``: does agent ``i`` attend to agent ``j``?

    ``agent_mask`` (B, N) marks real agents (False = padding); ``edge_mask`` (B, N, N), when
    given, marks kept edges (False = deleted). Every agent, padded or not, always attends to
    itself, so no row is empty; a padded agent attends to nothing else and nobody attends to it.
    """
    b, n = agent_mask.shape
    ctx = agent_mask[:, :, None] & agent_mask[:, None, :]
    if edge_mask is not None:
        ctx = ctx & edge_mask.to(torch.bool)
    eye = torch.eye(n, dtype=torch.bool, device=agent_mask.device)
    return ctx | eye


def rank_offsets(positions: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
    """Unclipped rank offsets ``off[b, i, j] = rank_i(j) - rank_i(i)`` within ``i``'s context.

    ``positions`` (B, N) are distances to the exit; ``ctx`` (B, N, N) from :func:`context_mask`.
    ``rank_i(j)`` is the number of members of ``i``'s context strictly ahead of ``j``.
    """
    ahead = (positions[:, :, None] < positions[:, None, :]).to(positions.dtype)  # ahead[b,k,j]: k ahead of j
    rank = torch.matmul(ctx.to(positions.dtype), ahead)  # rank[b,i,j] = sum_k ctx[b,i,k] * ahead[b,k,j]
    own = torch.diagonal(rank, dim1=1, dim2=2)  # rank_i(i)
    return (rank - own[:, :, None]).round().to(torch.long)


def edge_classes(
    positions: torch.Tensor,
    max_rel_pos: int,
    agent_mask: torch.Tensor | None = None,
    edge_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Class index ``c(i, j)`` in ``0 .. 2*max_rel_pos`` for every pair; (N,) or (B, N) positions.

    Pairs outside ``i``'s context get a class too (computed as if ``j`` were in it), but the
    attention never looks at them.
    """
    if max_rel_pos < 0:
        raise ValueError(f"max_rel_pos must be >= 0, got {max_rel_pos}")
    squeeze = positions.dim() == 1
    if squeeze:
        positions = positions[None]
        agent_mask = None if agent_mask is None else agent_mask[None]
        edge_mask = None if edge_mask is None else edge_mask[None]
    positions = positions.to(torch.float64)
    if agent_mask is None:
        agent_mask = torch.ones(positions.shape, dtype=torch.bool, device=positions.device)
    off = rank_offsets(positions, context_mask(agent_mask.to(torch.bool), edge_mask))
    cls = off.clamp(-max_rel_pos, max_rel_pos) + max_rel_pos
    return cls[0] if squeeze else cls
