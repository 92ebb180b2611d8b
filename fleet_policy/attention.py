"""The attentional policy and value networks (Wright & Horowitz 2019, section 5).

For each query agent ``i`` and each agent ``j`` in its context (``i`` itself plus the neighbours
it attends to), per head with ``m`` units:

    e_ij    = (h_i W_Q) . (h_j W_K + a_K[c(i,j)]) / sqrt(m)
    alpha_i = softmax_j(e_ij)                              over j in i's context only
    z_i     = sum_j alpha_ij (h_j W_V + a_V[c(i,j)])

with ``c(i, j)`` the edge class (relative rank along the road, see ``edge_classes``) and
``a_K``, ``a_V`` learned per class and per head (Shaw et al. 2018). Heads are concatenated, then
ReLU, LayerNorm, a shared per-agent linear layer, ReLU, LayerNorm; no residual connections.
The policy head is a linear layer to (mean, log-variance) per agent; the value network has its
own trunk of the same shape, then a max-pool over agents and a linear layer to one number.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .base import ActorCritic, Graph, PolicyOutput
from .config import ActionSpec, ObservationSpec, PolicyConfig
from .distributions import LOG_VAR_MAX, LOG_VAR_MIN
from .edge_classes import context_mask, rank_offsets


class RelativeMultiHeadAttention(nn.Module):
    """One multi-head self-attention layer with relative-position (edge class) biases on keys and values."""

    def __init__(self, in_dim: int, num_heads: int, head_dim: int, num_classes: int):
        super().__init__()
        self.num_heads, self.head_dim, self.num_classes = num_heads, head_dim, num_classes
        width = num_heads * head_dim
        self.w_q = nn.Linear(in_dim, width, bias=False)
        self.w_k = nn.Linear(in_dim, width, bias=False)
        self.w_v = nn.Linear(in_dim, width, bias=False)
        self.a_k = nn.Parameter(torch.randn(num_classes, num_heads, head_dim) / math.sqrt(head_dim))
        self.a_v = nn.Parameter(torch.randn(num_classes, num_heads, head_dim) / math.sqrt(head_dim))

    def forward(self, x_q: torch.Tensor, x_kv: torch.Tensor, classes: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``x_q`` (B, Nq, D) queries, ``x_kv`` (B, N, D) context, ``classes`` and ``mask`` (B, Nq, N).

        Every row of ``mask`` must have at least one True entry. Returns (B, Nq, heads*head_dim).
        """
        b, nq, _ = x_q.shape
        n = x_kv.shape[1]
        h, m = self.num_heads, self.head_dim
        q = self.w_q(x_q).view(b, nq, h, m).transpose(1, 2)  # B,H,Nq,m
        k = self.w_k(x_kv).view(b, n, h, m).transpose(1, 2)  # B,H,N,m
        v = self.w_v(x_kv).view(b, n, h, m).transpose(1, 2)  # B,H,N,m

        # e_ij = q_i.k_j + q_i.a_K[c(i,j)]. The second term for every class c at once: since
        # q_i = h_i W_Q (no bias), q_i.a_K[c] = h_i (W_Q a_K[c]^T), one small matmul on the input.
        d = x_q.shape[-1]
        w_qa = torch.einsum("hmd,chm->dhc", self.w_q.weight.view(h, m, d), self.a_k).reshape(d, h * self.num_classes)
        q_ak = (x_q @ w_qa).view(b, nq, h, self.num_classes).transpose(1, 2)  # B,H,Nq,C
        idx = classes[:, None].expand(b, h, nq, n)
        # Compiled (training), the two attention products are broadcast-multiply-sums, which inductor
        # fuses into its kernels: that beats batched matmuls over B*H tiny matrices at every width
        # (docs/training.md). Eager torch would materialise them, so it keeps the matmuls.
        fused = torch.compiler.is_compiling()
        qk = (q[..., :, None, :] * k[..., None, :, :]).sum(-1) if fused else torch.matmul(q, k.transpose(-1, -2))
        scores = (qk + torch.gather(q_ak, 3, idx)) / math.sqrt(m)
        scores = scores.masked_fill(~mask[:, None], float("-inf"))
        alpha = torch.softmax(scores, dim=-1)  # B,H,Nq,N; exactly 0 outside the context

        # z_i = sum_j alpha_ij v_j + sum_c (sum_{j: c(i,j)=c} alpha_ij) a_V[c]
        out = (alpha[..., None] * v[:, :, None]).sum(-2) if fused else torch.matmul(alpha, v)
        alpha_c = alpha.new_zeros(b, h, nq, self.num_classes).scatter_add(3, idx, alpha)
        out = out + torch.einsum("bhic,chm->bhim", alpha_c, self.a_v)
        return out.transpose(1, 2).reshape(b, nq, h * m)


class AttentionTrunk(nn.Module):
    """attention -> ReLU -> LayerNorm -> linear(hidden) -> ReLU -> LayerNorm, per agent."""

    def __init__(self, config: PolicyConfig):
        super().__init__()
        width = config.num_heads * config.head_dim
        self.attn = RelativeMultiHeadAttention(config.input_dim, config.num_heads, config.head_dim,
                                               config.num_edge_classes)
        self.norm1 = nn.LayerNorm(width)
        self.fc = nn.Linear(width, config.hidden)
        self.norm2 = nn.LayerNorm(config.hidden)

    def forward(self, x_q: torch.Tensor, x_kv: torch.Tensor, classes: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        z = self.norm1(F.relu(self.attn(x_q, x_kv, classes, mask)))
        return self.norm2(F.relu(self.fc(z)))


class AttentionActorCritic(ActorCritic):
    """Shared decentralised attention policy + attentional value function."""

    def __init__(self, config: PolicyConfig, obs_spec: ObservationSpec, action_spec: ActionSpec | None = None):
        if config.arch != "attention":
            raise ValueError(f"AttentionActorCritic needs arch 'attention', got {config.arch!r}")
        super().__init__(config, obs_spec, action_spec)
        self.pi = AttentionTrunk(config)
        self.pi_head = nn.Linear(config.hidden, 2)  # (mean, log-variance)
        self.vf = AttentionTrunk(config)
        self.vf_head = nn.Linear(config.hidden, 1)
        nn.init.orthogonal_(self.pi_head.weight, gain=0.01)
        nn.init.zeros_(self.pi_head.bias)
        nn.init.orthogonal_(self.vf_head.weight, gain=1.0)
        nn.init.zeros_(self.vf_head.bias)

    def graph(self, positions: torch.Tensor, agent_mask: torch.Tensor,
              edge_mask: torch.Tensor | None = None) -> Graph:
        """The attention graph of a batch: edge classes and context mask, each (B, N, N).

        It depends only on positions and masks, not on the weights, so a trainer can compute it
        once per batch and pass it back as ``graph=`` to :meth:`forward` and :meth:`value`.
        """
        ctx = context_mask(agent_mask, edge_mask)
        k = self.config.max_rel_pos
        classes = rank_offsets(positions.to(torch.float64), ctx).clamp(-k, k) + k
        return classes, ctx

    def _head(self, feats: torch.Tensor, controlled: torch.Tensor, obs: torch.Tensor) -> PolicyOutput:
        """Each row's Gaussian from its features; ``obs``: the raw token rows of the same agents."""
        out = self.pi_head(feats)
        zero = torch.zeros((), dtype=out.dtype, device=out.device)
        mean = torch.where(controlled, self.action_mean(out[..., 0], obs), zero)
        log_var = torch.where(controlled, out[..., 1].clamp(LOG_VAR_MIN, LOG_VAR_MAX), zero)
        return PolicyOutput(mean, log_var, controlled)

    def forward(self, obs: torch.Tensor, positions: torch.Tensor, agent_mask: torch.Tensor | None = None,
                edge_mask: torch.Tensor | None = None, graph: Graph | None = None) -> PolicyOutput:
        self.check_inputs(obs, positions)
        agent_mask = self.default_mask(obs, agent_mask)
        classes, ctx = self.graph(positions, agent_mask, edge_mask) if graph is None else graph
        x = self.normalise(obs)
        return self._head(self.pi(x, x, classes, ctx), self.controls(obs, agent_mask), obs)

    def forward_one(self, obs: torch.Tensor, positions: torch.Tensor) -> PolicyOutput:
        """Only the query's row of the attention is computed (what one vehicle's node does)."""
        obs, positions = obs[None], positions[None]
        self.check_inputs(obs, positions)
        agent_mask = torch.ones(obs.shape[:2], dtype=torch.bool, device=obs.device)
        classes, ctx = self.graph(positions, agent_mask, None)
        x = self.normalise(obs)
        feats = self.pi(x[:, :1], x, classes[:, :1], ctx[:, :1])
        out = self._head(feats, self.controls(obs[:, :1], agent_mask[:, :1]), obs[:, :1])
        return PolicyOutput(out.mean[0, 0], out.log_var[0, 0], out.controlled[0, 0])

    def value_head(self) -> nn.Linear:
        return self.vf_head

    def value(self, obs: torch.Tensor, positions: torch.Tensor, agent_mask: torch.Tensor | None = None,
              graph: Graph | None = None, normalised: bool = False) -> torch.Tensor:
        """Attentional value over the full graph (no edge dropout: a training-time critic).

        ``graph``: as returned by ``graph(positions, agent_mask)`` (without an edge mask)."""
        self.check_inputs(obs, positions)
        agent_mask = self.default_mask(obs, agent_mask)
        classes, ctx = self.graph(positions, agent_mask, None) if graph is None else graph
        x = self.normalise(obs)
        feats = self.vf(x, x, classes, ctx)  # B,N,hidden
        if feats.shape[1] == 0:
            pooled = feats.new_zeros(feats.shape[0], feats.shape[2])
        else:
            pooled = feats.masked_fill(~agent_mask[..., None], float("-inf")).max(dim=1).values
            pooled = torch.where(agent_mask.any(dim=1, keepdim=True), pooled, torch.zeros_like(pooled))
        return self._value_out(self.vf_head(pooled)[..., 0], normalised)
