"""``Policy``: a network plus the specs it was trained with; what controllers and evaluators call."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch
from numpy.typing import ArrayLike

from . import distributions as D
from .base import ActorCritic
from .config import ActionSpec, ObservationSpec, PolicyConfig
from .nets import BuildNet, build_net
from .serialise import HASH_CHARS, serialise
from .serialise import code_version as current_code_version
from .tokens import token_rows


class Actions(NamedTuple):
    """``accel`` (N,) or (B, N) accelerations clipped to the action bounds (0 where not controlled);
    ``controlled`` the agents the policy acts for (False: padding, or MLP slots beyond num_rl)."""

    accel: np.ndarray
    controlled: np.ndarray


class Policy:
    """A trained (or freshly initialised) policy with its observation spec and action bounds.

    Build one with :meth:`create` or :func:`~fleet_policy.load_checkpoint`; save it with
    :func:`~fleet_policy.save_checkpoint`. Call :meth:`act` for a whole set of AVs at once, :meth:`act_one` for one AV
    from its own context (what a vehicle's node does). Both use the same network and agree.
    """

    def __init__(self, net: ActorCritic, obs_spec: ObservationSpec, action_spec: ActionSpec | None = None,
                 training: Mapping[str, Any] | None = None, code_version: str | None = None):
        self.net = net
        self.obs_spec = obs_spec
        self.action_spec = action_spec or ActionSpec()
        self.training: dict[str, Any] = dict(training or {})
        self.code_version = code_version or current_code_version()
        self._hash_key: tuple | None = None
        self._hash: str | None = None
        self._np_key: tuple | None = None
        # The network's tensors, once: state_dict() on every step cost a controller more than its decision.
        self._tensors = list(net.state_dict(keep_vars=True).values())

    def _weights_version(self) -> tuple[int, ...]:
        """Changes whenever any weight is written in place (optimiser steps, load_state_dict)."""
        return tuple(t._version for t in self._tensors)

    @classmethod
    def create(cls, config: PolicyConfig, obs_spec: ObservationSpec | Sequence[str],
               action_spec: ActionSpec | None = None, seed: int | None = None, *,
               build: BuildNet = build_net, **kw) -> Policy:
        """A freshly initialised policy; ``seed`` makes the initial weights reproducible. ``build``
        makes the network (as ``load_checkpoint``'s: the default refuses a global-view config)."""
        obs_spec = ObservationSpec.coerce(obs_spec)
        if seed is None:
            net = build(config, obs_spec, action_spec)
        else:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                net = build(config, obs_spec, action_spec)
        return cls(net, obs_spec, action_spec, **kw)

    # -- identity ------------------------------------------------------------------------------
    @property
    def config(self) -> PolicyConfig:
        return self.net.config

    @property
    def arch(self) -> str:
        return self.config.arch

    @property
    def content_hash(self) -> str:
        """SHA-256 of the checkpoint this policy saves to (weights and all metadata)."""
        key = (self._weights_version(), repr(sorted(self.training.items())), self.code_version)
        if key != self._hash_key:
            self._hash = serialise(self)[1]["content_hash"]
            self._hash_key = key
        return self._hash  # type: ignore[return-value]

    @property
    def policy_hash(self) -> str:
        """Short form of :attr:`content_hash` (16 hex digits), carried by every AccelCmd."""
        return self.content_hash[:HASH_CHARS]

    # -- acting --------------------------------------------------------------------------------
    def _as_tensor(self, x: ArrayLike, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=np.float32 if dtype == torch.float32 else np.float64), dtype=dtype)

    def _finish(self, mean: torch.Tensor, log_var: torch.Tensor, controlled: torch.Tensor, deterministic: bool,
                generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
        a = mean if deterministic else D.sample(mean, log_var, generator)
        a = a.clamp(self.action_spec.low, self.action_spec.high)
        return torch.where(controlled, a, torch.zeros_like(a)), controlled

    @torch.no_grad()
    def act(self, features: ArrayLike, positions: ArrayLike, agent_mask: ArrayLike | None = None,
            edge_mask: ArrayLike | None = None, *, deterministic: bool = True,
            generator: torch.Generator | None = None) -> Actions:
        """Actions for every AV of a set: ``features`` (N, D) or (B, N, D), ``positions`` (N,) or (B, N).

        The rows are the network's tokens, ``config.input_dim`` wide: a policy that hears the roadside
        takes them from ``fleet_policy.tokens.token_rows`` (a ramp token gets no action).

        Deterministic (the Gaussian mean) by default; ``deterministic=False`` samples, reproducibly
        when a seeded ``torch.Generator`` is given.
        """
        obs = self._as_tensor(features)
        pos = self._as_tensor(positions, torch.float64)
        single = obs.dim() == 2
        if obs.dim() == 2 and obs.shape[0] == 0 and obs.shape[1] != self.config.input_dim:
            obs = obs.reshape(0, self.config.input_dim)
        if single:
            obs, pos = obs[None], pos.reshape(1, -1)
            agent_mask = None if agent_mask is None else torch.as_tensor(np.asarray(agent_mask, bool))[None]
            edge_mask = None if edge_mask is None else torch.as_tensor(np.asarray(edge_mask, bool))[None]
        else:
            agent_mask = None if agent_mask is None else torch.as_tensor(np.asarray(agent_mask, bool))
            edge_mask = None if edge_mask is None else torch.as_tensor(np.asarray(edge_mask, bool))
        out = self.net(obs, pos, agent_mask, edge_mask)
        a, c = self._finish(out.mean, out.log_var, out.controlled, deterministic, generator)
        a, c = a.numpy().astype(np.float64), c.numpy()
        return Actions(a[0], c[0]) if single else Actions(a, c)

    def act_one(self, own_features: ArrayLike, own_position: float, neighbour_features: ArrayLike | None = None,
                neighbour_positions: ArrayLike | None = None, ramp_features: ArrayLike | None = None,
                ramp_positions: ArrayLike | None = None, *, deterministic: bool = True,
                generator: torch.Generator | None = None) -> float | None:
        """One AV's acceleration from its own context: itself plus the neighbours it heard, and for a
        policy that hears the roadside (``config.hears``), the ramp vehicles of the unit's view
        (features in the observation's order, positions in the AVs' frame; fleet_policy.tokens).

        Returns None when the policy does not control this AV (the MLP baseline, beyond num_rl):
        the caller leaves it to IDM.
        """
        d = self.config.obs_dim
        own = np.asarray(own_features, np.float32).reshape(1, d)
        nb = (np.zeros((0, d), np.float32) if neighbour_features is None
              else np.asarray(neighbour_features, np.float32).reshape(-1, d))
        nb_pos = np.zeros(0) if neighbour_positions is None else np.asarray(neighbour_positions, np.float64).reshape(-1)
        if len(nb_pos) != len(nb):
            raise ValueError(f"{len(nb)} neighbour observations but {len(nb_pos)} positions")
        obs_np, pos_np = token_rows(self.config, np.concatenate([own, nb]),
                                    np.concatenate([[float(own_position)], nb_pos]), ramp_features, ramp_positions)
        if deterministic and self.arch == "attention":
            # What a controller node runs every step: the numpy forward pass is ~4x cheaper than
            # torch's per-op overhead on one small set (tests/test_policy_numpy.py: equal to float32).
            mean = float(self._numpy_forward()(obs_np, pos_np)[0][0])
            return min(max(mean, self.action_spec.low), self.action_spec.high)
        with torch.no_grad():  # only here: the decorator's cost was a tenth of a node's step
            out = self.net.forward_one(torch.from_numpy(obs_np), torch.from_numpy(pos_np))
            a, c = self._finish(out.mean, out.log_var, out.controlled, deterministic, generator)
        return float(a) if bool(c) else None

    def _numpy_forward(self):
        """A numpy snapshot of the weights, rebuilt whenever a tensor of the network changed."""
        from .numpy_forward import NumpyForward

        key = self._weights_version()
        if self._np_key != key:
            self._np_forward, self._np_key = NumpyForward(self.net), key
        return self._np_forward

    def act_observations(self, observations: Mapping[Any, Any], *, deterministic: bool = True,
                         generator: torch.Generator | None = None) -> dict[Any, float]:
        """``{id: obs}`` (anything with ``.features`` and ``.position``) to ``{id: accel}`` for the AVs controlled."""
        ids = list(observations)
        if not ids:
            return {}
        feats = np.stack([np.asarray(observations[i].features, np.float32) for i in ids])
        pos = np.array([float(observations[i].position) for i in ids])
        res = self.act(*token_rows(self.config, feats, pos), deterministic=deterministic, generator=generator)
        return {i: float(a) for i, a, c in zip(ids, res.accel, res.controlled) if c}
