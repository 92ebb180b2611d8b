"""The policy's forward pass for ONE set of AVs in plain numpy, for fast per-step inference.

A torch forward of the attention policy on one small set costs ~200 us, almost all of it
per-op overhead; the same arithmetic in numpy costs a fraction of that. Rollout workers act
with this; the trainer recomputes every log-probability with the torch network it optimises,
so the two agreeing to float32 rounding (tests/test_policy_numpy.py) is all that is needed.
Float32 throughout, like the torch network. Its rows are a token set (fleet_policy.tokens): the AVs,
and under 'avs+roadside' the ramp vehicles too, which it gives no action.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .distributions import LOG_VAR_MAX, LOG_VAR_MIN
from .idm_base import idm_numpy
from .tokens import av_rows

if TYPE_CHECKING:
    from .base import ActorCritic


def _ln(x: np.ndarray, w: np.ndarray, b: np.ndarray, eps: float = 1e-5) -> np.ndarray:
    inv = np.float32(1.0 / x.shape[-1])
    xc = x - x.sum(-1, keepdims=True) * inv
    var = np.einsum("ij,ij->i", xc, xc)[:, None] * inv
    return xc * (w / np.sqrt(var + np.float32(eps))) + b


class _Trunk:
    def __init__(self, sd: dict, prefix: str, heads: int, head_dim: int):
        g = lambda k: sd[f"{prefix}.{k}"]  # noqa: E731
        self.h, self.m = heads, head_dim
        self.w_qkv = np.concatenate([g("attn.w_q.weight"), g("attn.w_k.weight"), g("attn.w_v.weight")]).T.copy()
        self.a_k = g("attn.a_k").transpose(1, 2, 0).copy()  # H, m, C
        self.a_v = g("attn.a_v").transpose(1, 0, 2).copy()  # H, C, m
        self.n1w, self.n1b = g("norm1.weight"), g("norm1.bias")
        self.fcw, self.fcb = g("fc.weight").T.copy(), g("fc.bias")
        self.n2w, self.n2b = g("norm2.weight"), g("norm2.bias")
        self.scale = np.float32(1.0 / np.sqrt(head_dim))

    def __call__(self, x: np.ndarray, cls: np.ndarray, ctx: np.ndarray, onehot: np.ndarray) -> np.ndarray:
        n = x.shape[0]
        h, m = self.h, self.m
        qkv = (x @ self.w_qkv).reshape(n, 3, h, m).transpose(1, 2, 0, 3)  # 3, H, N, m
        q, k, v = qkv[0], qkv[1], qkv[2]
        q_ak = q @ self.a_k  # H, N, C
        bias = q_ak[:, np.arange(n)[:, None], cls]
        s = (q @ k.transpose(0, 2, 1) + bias) * self.scale
        s = np.where(ctx, s, -np.inf)
        s = np.exp(s - s.max(-1, keepdims=True))
        a = s / s.sum(-1, keepdims=True)
        alpha_c = np.matmul(a.transpose(1, 0, 2), onehot).transpose(1, 0, 2)  # H, N, C
        z = a @ v + alpha_c @ self.a_v  # H, N, m
        z = z.transpose(1, 0, 2).reshape(n, h * m)
        z = _ln(np.maximum(z, 0), self.n1w, self.n1b)
        return _ln(np.maximum(z @ self.fcw + self.fcb, 0), self.n2w, self.n2b)


class NumpyForward:
    """``NumpyForward(net)(obs (N, D), positions (N,), edge_mask=None) -> (mean, log_var, controlled)``.

    Takes a snapshot of the weights: build a new one after the weights change.
    """

    def __init__(self, net: ActorCritic):
        sd = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in net.state_dict().items()}
        cfg = net.config
        self.arch = cfg.arch
        self.cfg = cfg
        self.shift, self.scale = sd["obs_shift"], sd["obs_scale"]
        if cfg.hears != "avs":  # a token's type is read as it is (ActorCritic.normalise)
            self.shift = np.append(self.shift, np.float32(0))
            self.scale = np.append(self.scale, np.float32(1))
        self.squash = None  # the centre and half-width of a tanh mean's bounds (ActorCritic.action_mean)
        if cfg.action_mean == "tanh":
            lo, hi = sd["action_low"], sd["action_high"]
            self.squash = ((hi + lo) / np.float32(2), (hi - lo) / np.float32(2))
        self.idm = None  # the 'idm' mean's parameters and the features it reads (fleet_policy.idm_base)
        if cfg.action_mean == "idm":
            self.idm = (sd["idm_base"], net.idm_features)
        self._ones: dict[int, np.ndarray] = {}
        if cfg.arch == "attention":
            self.trunk = _Trunk(sd, "pi", cfg.num_heads, cfg.head_dim)
            self.head_w, self.head_b = sd["pi_head.weight"].T.copy(), sd["pi_head.bias"]
            self.k = cfg.max_rel_pos
            self.eye_c = np.eye(cfg.num_edge_classes, dtype=np.float32)
        else:
            layers = sorted({int(k.split(".")[1]) for k in sd if k.startswith("pi.")})
            self.layers = [(sd[f"pi.{i}.weight"].T.copy(), sd[f"pi.{i}.bias"]) for i in layers]

    def _mean(self, raw: np.ndarray, obs: np.ndarray) -> np.ndarray:
        if self.idm is not None:
            return idm_numpy(obs, *self.idm) + raw
        if self.squash is None:
            return raw
        mid, half = self.squash
        return mid + half * np.tanh((raw - mid) / half)

    def _full(self, n: int) -> np.ndarray:
        m = self._ones.get(n)
        if m is None:
            m = self._ones[n] = np.ones((n, n), bool)
        return m

    def __call__(self, obs: np.ndarray, positions: np.ndarray, edge_mask: np.ndarray | None = None):
        n = obs.shape[0]
        x = ((obs - self.shift) / self.scale).astype(np.float32, copy=False)
        if n == 0:
            z = np.zeros(0, np.float32)
            return z, z, np.zeros(0, bool)
        if self.arch == "attention":
            ahead = positions[:, None] < positions[None, :]  # ahead[k, j]: k is ahead of j
            if edge_mask is None:
                ctx = self._full(n)
                rank = ahead.sum(0)  # the same context for every query: plain ranks
                off = rank[None, :] - rank[:, None]
            else:
                ctx = edge_mask | np.eye(n, dtype=bool)
                r = ctx.astype(np.float64) @ ahead
                off = np.rint(r - np.diagonal(r)[:, None]).astype(np.int64)
            cls = np.minimum(np.maximum(off, -self.k), self.k) + self.k
            feats = self.trunk(x, cls, ctx, self.eye_c[cls])
            out = feats @ self.head_w + self.head_b
            mean, log_var = self._mean(out[:, 0], obs), np.minimum(np.maximum(out[:, 1], LOG_VAR_MIN), LOG_VAR_MAX)
            if self.cfg.hears == "avs":
                return mean, log_var, np.ones(n, bool)
            ctl = av_rows(self.cfg, obs)  # a ramp token is never controlled (ActorCritic.controls)
            zero = np.float32(0)
            return np.where(ctl, mean, zero), np.where(ctl, log_var, zero), ctl
        r, d = self.cfg.num_rl, self.cfg.obs_dim
        order = np.argsort(positions, kind="stable")
        vec = np.zeros((r, d), np.float32)
        take = order[:r]
        vec[: len(take)] = x[take]
        h = vec.reshape(-1)
        for i, (w, b) in enumerate(self.layers):
            h = h @ w + b
            if i < len(self.layers) - 1:
                h = np.tanh(h)
        h = h.reshape(r, 2)
        mean = np.zeros(n, np.float32)
        lv = np.zeros(n, np.float32)
        ctl = np.zeros(n, bool)
        mean[take] = self._mean(h[: len(take), 0], obs[take])
        lv[take] = np.minimum(np.maximum(h[: len(take), 1], LOG_VAR_MIN), LOG_VAR_MAX)
        ctl[take] = True
        return mean, lv, ctl
