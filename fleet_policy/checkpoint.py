"""The checkpoint format: a directory with the weights in safetensors and the metadata in JSON.

    <checkpoint>/
        policy.json           format, architecture, observation spec (names, order, normalisation),
                              action bounds, training provenance (scenario, steps, seed, ...),
                              code version, weights_sha256, content_hash
        weights.safetensors   every tensor of the network (policy and value), float32

``content_hash`` is the SHA-256 of the canonical JSON of everything else in ``policy.json``
(which includes ``weights_sha256``), so it covers the weights and all metadata; the policy hash
a controller reports is its first 16 hex digits. Saving the same policy twice writes the same
bytes. :func:`load_checkpoint` checks every field and both hashes and raises
:class:`CheckpointError`, with a message saying what is wrong, on any mismatch or corruption.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from .base import ActorCritic
from .config import ActionSpec, ConfigError, ObservationSpec, PolicyConfig
from .nets import BuildNet, build_net
from .policy import Policy
from .serialise import (
    FORMAT,
    FORMAT_VERSION,
    HASH_CHARS,
    META_FILE,
    WEIGHTS_FILE,
    CheckpointError,
    _check_training,
    compute_content_hash,
    serialise,
)


def save_checkpoint(path: str | os.PathLike, policy: Policy, *, training: Mapping[str, Any] | None = None,
                    overwrite: bool = False) -> str:
    """Write ``policy`` as a checkpoint directory at ``path``; returns its content hash.

    The directory appears atomically: it is written beside ``path`` under a temporary name and
    renamed into place, so a reader (or a crash) never sees half a checkpoint. ``training``
    (scenario, steps, seed, anything else JSON-able) replaces ``policy.training`` when given.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise CheckpointError(f"{path} already exists (pass overwrite=True to replace it)")
    base = getattr(policy.net, "idm_base", None)
    if base is not None and not bool(torch.isfinite(base).all()):  # never set (ActorCritic.set_idm_base)
        raise CheckpointError(f"{path}: tensor idm_base holds non-finite values; not saved")
    weights, meta = serialise(policy, training)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.tmp-"))
    try:
        (tmp / WEIGHTS_FILE).write_bytes(weights)
        (tmp / META_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        for f in (WEIGHTS_FILE, META_FILE):
            with open(tmp / f, "rb") as fh:
                os.fsync(fh.fileno())
        if path.exists():
            old = path.parent / f".{path.name}.old-{os.getpid()}"
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return meta["content_hash"]


def _resolve(path: Path) -> Path:
    if path.is_file() and path.name in (META_FILE, WEIGHTS_FILE):
        return path.parent
    return path


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The parsed ``policy.json`` of a checkpoint (not validated beyond being JSON)."""
    d = _resolve(Path(path))
    meta_path = d / META_FILE
    if not d.is_dir():
        raise CheckpointError(f"{path}: no such checkpoint directory")
    if not meta_path.is_file():
        raise CheckpointError(f"{path}: not a policy checkpoint (no {META_FILE})")
    try:
        meta = json.loads(meta_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{meta_path}: corrupt metadata, not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{meta_path}: corrupt metadata, expected a JSON object")
    return meta


def load_checkpoint(path: str | os.PathLike, expected_spec: ObservationSpec | Sequence[str] | None = None,
                    expected_action: ActionSpec | None = None, *, build: BuildNet = build_net) -> Policy:
    """Load and validate a checkpoint; returns a :class:`~fleet_policy.Policy`.

    ``expected_spec``: the observation the caller will feed (an ObservationSpec or just the
    feature names, in order); a checkpoint trained on other features, or in another order, is
    refused. ``expected_action``: refuse a checkpoint whose action bounds differ. ``build``: what
    makes the network from its architecture; the default refuses a global-view policy (its
    architecture's ``view``), which only the trainer's builder makes (in-process evaluation).
    """
    d = _resolve(Path(path))
    meta = read_metadata(d)
    where = str(d)
    _check_format_and_hash(meta, where)
    raw = _read_weights(d, meta)
    config, obs_spec, action_spec = _specs(meta, where)
    _check_expected(obs_spec, action_spec, expected_spec, expected_action, where)
    try:
        net = build(config, obs_spec, action_spec)
    except ConfigError as e:
        raise CheckpointError(f"{where}: {e}") from None
    net.load_state_dict(_weights_for(net, raw, obs_spec, action_spec, d / WEIGHTS_FILE, where), strict=True)
    net.eval()
    policy = Policy(net, obs_spec, action_spec, training=dict(meta["training"]), code_version=meta["code_version"])
    if policy.content_hash != meta["content_hash"]:  # e.g. a float that does not round-trip
        raise CheckpointError(f"{where}: the loaded policy does not reproduce the recorded content hash")
    return policy


def _check_format_and_hash(meta: dict[str, Any], where: str) -> None:
    """The format, its version, every field, and the content hash over the metadata."""
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{where}: not an avfleet policy checkpoint (format {meta.get('format')!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{where}: checkpoint format version {meta.get('format_version')!r} is not supported "
            f"(this code reads version {FORMAT_VERSION})"
        )
    required = ("architecture", "observation", "action", "training", "code_version", "weights_file",
                "weights_sha256", "content_hash")
    missing = [k for k in required if k not in meta]
    if missing:
        raise CheckpointError(f"{where}: metadata lacks {missing}")
    recomputed = compute_content_hash(meta)
    if recomputed != meta["content_hash"]:
        raise CheckpointError(
            f"{where}: metadata was modified after saving (content hash {meta['content_hash'][:HASH_CHARS]} "
            f"recorded, {recomputed[:HASH_CHARS]} computed)"
        )


def _read_weights(d: Path, meta: dict[str, Any]) -> bytes:
    """The weights file's bytes, checked against the SHA-256 the metadata records."""
    wpath = d / str(meta["weights_file"])
    if meta["weights_file"] != WEIGHTS_FILE or not wpath.is_file():
        raise CheckpointError(f"{d}: weights file {meta['weights_file']!r} is missing")
    raw = wpath.read_bytes()
    sha = hashlib.sha256(raw).hexdigest()
    if sha != meta["weights_sha256"]:
        raise CheckpointError(
            f"{wpath}: weights are corrupt or were replaced (sha256 {sha[:HASH_CHARS]}, "
            f"metadata records {str(meta['weights_sha256'])[:HASH_CHARS]})"
        )
    return raw


def _specs(meta: dict[str, Any], where: str) -> tuple[PolicyConfig, ObservationSpec, ActionSpec]:
    """The architecture, observation and action the metadata describes, consistent with each other."""
    try:
        config = PolicyConfig.from_dict(meta["architecture"])
        obs_spec = ObservationSpec.from_dict(meta["observation"])
        action_spec = ActionSpec.from_dict(meta["action"])
    except (ConfigError, TypeError) as e:
        raise CheckpointError(f"{where}: invalid metadata: {e}") from None
    _check_training(meta["training"])
    if obs_spec.dim != config.obs_dim:
        raise CheckpointError(f"{where}: observation spec has {obs_spec.dim} features, "
                              f"architecture expects {config.obs_dim}")
    return config, obs_spec, action_spec


def _check_expected(obs_spec: ObservationSpec, action_spec: ActionSpec,
                    expected_spec: ObservationSpec | Sequence[str] | None, expected_action: ActionSpec | None,
                    where: str) -> None:
    """Refuse a checkpoint that reads other features, or acts within other bounds, than the caller's."""
    if expected_spec is not None:
        exp = ObservationSpec.coerce(expected_spec)
        if exp.feature_names != obs_spec.feature_names:
            raise CheckpointError(
                f"{where}: observation mismatch: the checkpoint reads features {list(obs_spec.feature_names)} "
                f"but the caller provides {list(exp.feature_names)}"
            )
    bounds = (action_spec.low, action_spec.high)
    if expected_action is not None and (expected_action.low, expected_action.high) != bounds:
        raise CheckpointError(
            f"{where}: action bounds mismatch: checkpoint [{action_spec.low}, {action_spec.high}], "
            f"expected [{expected_action.low}, {expected_action.high}]"
        )


def _weights_for(net: ActorCritic, raw: bytes, obs_spec: ObservationSpec, action_spec: ActionSpec, wpath: Path,
                 where: str) -> dict[str, torch.Tensor]:
    """The decoded tensors, checked to fit ``net`` exactly: names, shapes, float32, finite, and the
    observation normalisation and (a ``tanh`` mean's) action bounds the metadata records."""
    from safetensors import SafetensorError
    from safetensors.torch import load as st_load

    try:
        tensors = st_load(raw)
    except (SafetensorError, Exception) as e:  # noqa: B014  (any decoding failure is corruption)
        raise CheckpointError(f"{wpath}: corrupt safetensors file ({e})") from None
    want = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in tensors.items()}
    if want != got:
        problems = []
        if set(want) - set(got):
            problems.append(f"missing tensors {sorted(set(want) - set(got))}")
        if set(got) - set(want):
            problems.append(f"unexpected tensors {sorted(set(got) - set(want))}")
        bad = [f"{k} {got[k]} != {want[k]}" for k in sorted(set(want) & set(got)) if want[k] != got[k]]
        if bad:
            problems.append("shape mismatch " + ", ".join(bad))
        raise CheckpointError(f"{where}: weights do not fit the architecture {net.config.to_dict()}: "
                              + "; ".join(problems))
    for k, v in tensors.items():
        if v.dtype != torch.float32:
            raise CheckpointError(f"{where}: tensor {k} is {v.dtype}, expected float32")
        if not torch.isfinite(v).all():
            raise CheckpointError(f"{where}: tensor {k} holds non-finite values")
    for name, values in (("obs_shift", obs_spec.shift), ("obs_scale", obs_spec.scale)):
        if not torch.equal(tensors[name], torch.tensor(values, dtype=torch.float32)):
            raise CheckpointError(f"{where}: normalisation in the weights ({name}) differs from the metadata")
    for name, value in (("action_low", action_spec.low), ("action_high", action_spec.high)):
        if name in tensors and not torch.equal(tensors[name], torch.tensor(value, dtype=torch.float32)):
            raise CheckpointError(f"{where}: action bounds in the weights ({name}) differ from the metadata")
    return tensors


def is_checkpoint(path: str | os.PathLike) -> bool:
    d = _resolve(Path(path))
    return (d / META_FILE).is_file() and (d / WEIGHTS_FILE).is_file()

