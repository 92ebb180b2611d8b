"""What identifies a policy: its checkpoint's bytes, metadata and content hash (the checkpoint
module writes and reads them; the Policy computes its own hash with them)."""

from __future__ import annotations

import hashlib
import json
import subprocess
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

FORMAT = "avfleet-policy"
FORMAT_VERSION = 1
META_FILE = "policy.json"
WEIGHTS_FILE = "weights.safetensors"
HASH_CHARS = 16  # the short policy hash carried by every command


class CheckpointError(Exception):
    """A checkpoint that cannot be used: missing, corrupt, modified, or not what the caller expects."""


def code_version() -> str:
    """``avfleet <version>`` plus the git commit of the source tree when there is one."""
    import importlib.metadata

    version = f"avfleet {importlib.metadata.version('avfleet')}"
    root = Path(__file__).resolve().parents[2]
    try:
        rev = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=root, capture_output=True,
                             text=True, timeout=5)
        if rev.returncode == 0 and rev.stdout.strip():
            version += f" (git {rev.stdout.strip()})"
    except (OSError, subprocess.SubprocessError):
        pass
    return version


def canonical_json(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def compute_content_hash(meta: Mapping[str, Any]) -> str:
    return hashlib.sha256(canonical_json({k: v for k, v in meta.items() if k != "content_hash"})).hexdigest()


def _weights_bytes(state: Mapping[str, torch.Tensor]) -> bytes:
    from safetensors.torch import save

    tensors = {k: v.detach().to(torch.float32).contiguous().cpu().clone() for k, v in sorted(state.items())}
    return save(tensors, metadata={"format": FORMAT})


def _training_meta(training: Mapping[str, Any] | None) -> dict[str, Any]:
    t = {"scenario": None, "steps": 0, "seed": None}
    t.update(dict(training or {}))
    return t


def serialise(policy: Any, training: Mapping[str, Any] | None = None) -> tuple[bytes, dict[str, Any]]:
    # ``policy``: a fleet_policy.policy.Policy, which imports this module (importing it here, even for
    # type checking only, would be an import cycle).
    """The two files' contents for ``policy``: (weights bytes, metadata dict with both hashes)."""
    weights = _weights_bytes(policy.net.state_dict())
    meta: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "architecture": policy.config.to_dict(),
        "observation": policy.obs_spec.to_dict(),
        "action": policy.action_spec.to_dict(),
        "training": _training_meta(policy.training if training is None else training),
        "code_version": policy.code_version,
        "weights_file": WEIGHTS_FILE,
        "weights_sha256": hashlib.sha256(weights).hexdigest(),
    }
    _check_training(meta["training"])
    meta["content_hash"] = compute_content_hash(meta)
    return weights, meta


def _check_training(t: Any) -> None:
    if not isinstance(t, Mapping):
        raise CheckpointError("metadata 'training' must be an object")
    for key in ("scenario", "steps", "seed"):
        if key not in t:
            raise CheckpointError(f"metadata 'training' lacks {key!r}")
    if t["scenario"] is not None and not isinstance(t["scenario"], str):
        raise CheckpointError(f"training.scenario must be a string or null, got {t['scenario']!r}")
    if isinstance(t["steps"], bool) or not isinstance(t["steps"], int) or t["steps"] < 0:
        raise CheckpointError(f"training.steps must be a non-negative integer, got {t['steps']!r}")
    if t["seed"] is not None and (isinstance(t["seed"], bool) or not isinstance(t["seed"], int)):
        raise CheckpointError(f"training.seed must be an integer or null, got {t['seed']!r}")
