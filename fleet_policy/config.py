"""The data that defines a policy besides its weights: architecture, observation spec, action bounds.

All three are plain frozen dataclasses with ``to_dict``/``from_dict`` so that they travel as JSON
inside a checkpoint and are validated on the way in.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

ARCHS = ("attention", "mlp")
# How the network's mean output becomes the Gaussian's mean: as it is ('linear'), squashed into the
# action bounds ('tanh'), or added to IDM's acceleration from the AV's own features within the bounds
# ('idm': a residual on the humans' driver model, fleet_policy.idm_base; attention only).
ACTION_MEANS = ("linear", "tanh", "idm")
# What the policy reads: each AV its own and its neighbours' observations ('local', what a vehicle can
# hear), or those plus the whole road's global state ('global': the centralised upper bound of
# training.global_view, which no vehicle can run: this package builds no such network).
VIEWS = ("local", "global")
IN_PROCESS_ONLY = "a global-view policy needs the whole road; it runs in-process only"


# What an AV attends to (fleet_policy.tokens): the AVs it hears ('avs', the paper's configuration: each
# AV's 5 features), or those and the ramp vehicles the roadside unit at the merge sees ('avs+roadside':
# each token one more input, its type, and the ramp's tokens present but never controlled).
HEARS = ("avs", "avs+roadside")


class ConfigError(ValueError):
    """A policy config, observation spec or action bound that cannot be right."""


def _int(d: Mapping[str, Any], key: str, lo: int) -> int:
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ConfigError(f"{key} must be an integer >= {lo}, got {v!r}")
    return v


@dataclass(frozen=True)
class PolicyConfig:
    """Architecture of a policy (and its value function).

    ``attention``: one self-attention layer of ``num_heads`` heads of ``head_dim``
    units with relative-position biases for ``2*max_rel_pos+1`` edge classes, ReLU, LayerNorm,
    a shared per-agent layer of ``hidden`` units, ReLU, LayerNorm, a linear layer to the Gaussian
    mean and log-variance of each agent's acceleration. The value network has the same trunk,
    then a max-pool over agents and a linear layer to one number.

    ``mlp``: Flow's centralised baseline; the observations of the first ``num_rl`` AVs (closest
    to the exit first), zero-padded or truncated, through ``mlp_hidden`` tanh layers, to a mean
    and log-variance per slot. AVs beyond ``num_rl`` are not controlled (left to IDM).

    ``hears`` (attention only beyond 'avs'): the token set each AV attends over (``HEARS``).
    """

    arch: str = "attention"
    obs_dim: int = 5
    # attention
    num_heads: int = 4
    head_dim: int = 16
    hidden: int = 64
    max_rel_pos: int = 3
    # mlp
    num_rl: int = 5
    mlp_hidden: tuple[int, ...] = (64, 64)
    # both
    action_mean: str = "linear"
    view: str = "local"

    def __post_init__(self) -> None:
        object.__setattr__(self, "mlp_hidden", tuple(self.mlp_hidden))
        self.validate()

    hears: str = "avs"

    @property
    def num_edge_classes(self) -> int:
        return 2 * self.max_rel_pos + 1

    @property
    def input_dim(self) -> int:
        """The width of a token row the network takes: the observation's features, then under
        'avs+roadside' the token's type (fleet_policy.tokens)."""
        return self.obs_dim + (self.hears != "avs")

    def validate(self) -> None:
        if self.arch not in ARCHS:
            raise ConfigError(f"arch must be one of {ARCHS}, got {self.arch!r}")
        if self.action_mean not in ACTION_MEANS:
            raise ConfigError(f"action_mean must be one of {ACTION_MEANS}, got {self.action_mean!r}")
        if self.view not in VIEWS:
            raise ConfigError(f"view must be one of {VIEWS}, got {self.view!r}")
        if self.view != "local" and self.arch != "attention":
            raise ConfigError(f"view {self.view!r} needs arch 'attention', got {self.arch!r}")
        if self.action_mean == "idm" and self.arch != "attention":
            raise ConfigError(f"action_mean 'idm' needs arch 'attention' (the MLP's slots are not its AVs' own rows), "
                              f"got {self.arch!r}")
        if self.hears not in HEARS:
            raise ConfigError(f"hears must be one of {HEARS}, got {self.hears!r}")
        if self.hears != "avs" and self.arch != "attention":
            raise ConfigError(f"hears {self.hears!r} needs arch 'attention' (the MLP's slots are AVs), "
                              f"got {self.arch!r}")
        if self.hears != "avs" and self.view != "local":
            raise ConfigError(f"hears {self.hears!r} is a local view's: the global view reads the ramp already")
        d = asdict(self)
        _int(d, "obs_dim", 1)
        if self.arch == "attention":
            _int(d, "num_heads", 1)
            _int(d, "head_dim", 1)
            _int(d, "hidden", 1)
            _int(d, "max_rel_pos", 0)
        else:
            _int(d, "num_rl", 1)
            if not self.mlp_hidden or any(
                isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in self.mlp_hidden
            ):
                raise ConfigError(f"mlp_hidden must be a non-empty list of positive integers, got {self.mlp_hidden!r}")

    def to_dict(self) -> dict[str, Any]:
        """Only the fields that matter for this arch (so a hash does not depend on unused ones);
        ``action_mean`` only when it is not ``linear`` and ``view`` only when it is not ``local``, so a
        linear local policy's metadata, and its hash, are those of a policy saved before the fields existed."""
        if self.arch == "attention":
            keys = ("arch", "obs_dim", "num_heads", "head_dim", "hidden", "max_rel_pos")
        else:
            keys = ("arch", "obs_dim", "num_rl", "mlp_hidden")
        if self.action_mean != "linear":
            keys += ("action_mean",)
        if self.view != "local":
            keys += ("view",)
        if self.hears != "avs":  # as action_mean: an 'avs' policy's metadata is what it always was
            keys += ("hears",)
        d = asdict(self)
        out = {k: d[k] for k in keys}
        if "mlp_hidden" in out:
            out["mlp_hidden"] = list(out["mlp_hidden"])
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PolicyConfig:
        if not isinstance(d, Mapping):
            raise ConfigError(f"architecture config must be an object, got {type(d).__name__}")
        arch = d.get("arch")
        if arch not in ARCHS:
            raise ConfigError(f"architecture config: arch must be one of {ARCHS}, got {arch!r}")
        required = set(cls(arch=arch).to_dict())
        unknown = set(d) - required - {"action_mean", "view", "hears"}  # optional: without them, linear, local, avs
        if unknown:
            raise ConfigError(f"architecture config has unknown keys for arch {arch!r}: {sorted(unknown)}")
        missing = required - set(d)
        if missing:
            raise ConfigError(f"architecture config lacks keys: {sorted(missing)}")
        kw = dict(d)
        if "mlp_hidden" in kw:
            if not isinstance(kw["mlp_hidden"], (list, tuple)):
                raise ConfigError(f"mlp_hidden must be a list, got {kw['mlp_hidden']!r}")
            kw["mlp_hidden"] = tuple(kw["mlp_hidden"])
        return cls(**kw)


@dataclass(frozen=True)
class ObservationSpec:
    """What the policy reads for each AV, and how it normalises it.

    The network sees ``(features - shift) / scale``, feature by feature, in the order of
    ``feature_names``. The normalisation is part of the policy: it is stored in the checkpoint
    (JSON and weights file both) and applied inside the network.
    """

    feature_names: tuple[str, ...]
    shift: tuple[float, ...] = field(default=())
    scale: tuple[float, ...] = field(default=())

    def __post_init__(self) -> None:
        names = tuple(self.feature_names)
        object.__setattr__(self, "feature_names", names)
        object.__setattr__(self, "shift", tuple(float(x) for x in self.shift) or (0.0,) * len(names))
        object.__setattr__(self, "scale", tuple(float(x) for x in self.scale) or (1.0,) * len(names))
        self.validate()

    @property
    def dim(self) -> int:
        return len(self.feature_names)

    def validate(self) -> None:
        if not self.feature_names:
            raise ConfigError("observation spec has no features")
        if not all(isinstance(n, str) and n for n in self.feature_names):
            raise ConfigError(f"feature names must be non-empty strings, got {list(self.feature_names)!r}")
        if len(set(self.feature_names)) != len(self.feature_names):
            raise ConfigError(f"feature names repeat: {list(self.feature_names)!r}")
        n = len(self.feature_names)
        if len(self.shift) != n or len(self.scale) != n:
            raise ConfigError(
                f"observation normalisation has {len(self.shift)} shifts and {len(self.scale)} scales "
                f"for {n} features"
            )
        if not all(math.isfinite(x) for x in self.shift):
            raise ConfigError(f"observation shift must be finite, got {list(self.shift)}")
        if not all(math.isfinite(x) and x > 0 for x in self.scale):
            raise ConfigError(f"observation scale must be finite and > 0, got {list(self.scale)}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "feature_names": list(self.feature_names),
            "normalisation": {"formula": "(x - shift) / scale", "shift": list(self.shift), "scale": list(self.scale)},
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ObservationSpec:
        try:
            norm = d["normalisation"]
            return cls(tuple(d["feature_names"]), tuple(norm["shift"]), tuple(norm["scale"]))
        except (KeyError, TypeError) as e:
            raise ConfigError(f"observation spec is malformed ({type(e).__name__}: {e})") from None

    @classmethod
    def coerce(cls, spec: ObservationSpec | Sequence[str]) -> ObservationSpec:
        return spec if isinstance(spec, ObservationSpec) else cls(tuple(spec))


@dataclass(frozen=True)
class ActionSpec:
    """One longitudinal acceleration per AV, clipped to ``[low, high]`` when applied."""

    low: float = -1.5
    high: float = 1.5
    name: str = "acceleration"
    units: str = "m/s^2"

    def __post_init__(self) -> None:
        object.__setattr__(self, "low", float(self.low))
        object.__setattr__(self, "high", float(self.high))
        if not (math.isfinite(self.low) and math.isfinite(self.high) and self.low < self.high):
            raise ConfigError(f"action bounds must be finite with low < high, got [{self.low}, {self.high}]")

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "units": self.units, "low": self.low, "high": self.high}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ActionSpec:
        try:
            return cls(low=d["low"], high=d["high"], name=d["name"], units=d["units"])
        except (KeyError, TypeError) as e:
            raise ConfigError(f"action spec is malformed ({type(e).__name__}: {e})") from None
