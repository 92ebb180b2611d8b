"""The checkpoint format: safetensors weights + JSON metadata, validated on load."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from fleet_policy import (
    ActionSpec,
    CheckpointError,
    ObservationSpec,
    Policy,
    PolicyConfig,
    load_checkpoint,
    read_metadata,
    save_checkpoint,
)
from fleet_policy.serialise import META_FILE, WEIGHTS_FILE, compute_content_hash

NAMES = ("v/30", "(v_lead-v)/30", "lead_gap/L", "(v-v_follow)/30", "follow_gap/L")
TRAINING = {"scenario": "merge0", "steps": 12345, "seed": 7, "algorithm": "ppo"}


def make_policy(arch="attention", seed=0, spec=None, **kw):
    spec = spec or ObservationSpec(NAMES)
    return Policy.create(PolicyConfig(arch=arch, **kw), spec, ActionSpec(-1.5, 1.5), seed=seed, training=TRAINING)


def inputs(n=12, seed=0):
    rng = np.random.default_rng(seed)
    return rng.random((n, 5)).astype(np.float32), rng.random(n) * 900


@pytest.fixture(params=["attention", "mlp"])
def saved(request, tmp_path):
    pol = make_policy(request.param)
    path = tmp_path / "ckpt"
    h = save_checkpoint(path, pol)
    return pol, path, h


def rewrite_meta(path: Path, edit) -> None:
    """Edit policy.json and re-seal it with valid hashes (a consistent but different checkpoint)."""
    meta = json.loads((path / META_FILE).read_text())
    edit(meta)
    meta["content_hash"] = compute_content_hash(meta)
    (path / META_FILE).write_text(json.dumps(meta))


def test_round_trip_bit_identical_actions(saved):
    pol, path, h = saved
    loaded = load_checkpoint(path, expected_spec=NAMES, expected_action=ActionSpec(-1.5, 1.5))
    obs, pos = inputs()
    a, b = pol.act(obs, pos), loaded.act(obs, pos)
    assert np.array_equal(a.accel, b.accel) and np.array_equal(a.controlled, b.controlled)
    sa = pol.act(obs, pos, deterministic=False, generator=torch.Generator().manual_seed(1)).accel
    sb = loaded.act(obs, pos, deterministic=False, generator=torch.Generator().manual_seed(1)).accel
    assert np.array_equal(sa, sb)
    assert pol.act_one(obs[3], pos[3], obs[:3], pos[:3]) == loaded.act_one(obs[3], pos[3], obs[:3], pos[:3])
    with torch.no_grad():
        v = lambda p: p.net.value(torch.from_numpy(obs)[None], torch.from_numpy(pos)[None])  # noqa: E731
        assert torch.equal(v(pol), v(loaded))
    for (k, x), (k2, y) in zip(sorted(pol.net.state_dict().items()), sorted(loaded.net.state_dict().items())):
        assert k == k2 and torch.equal(x, y)
    assert loaded.content_hash == h == pol.content_hash
    assert loaded.policy_hash == h[:16]
    assert loaded.training == TRAINING
    # the path of either file inside the directory works too
    assert load_checkpoint(path / META_FILE).policy_hash == loaded.policy_hash


def test_metadata_carries_everything(saved):
    pol, path, h = saved
    meta = read_metadata(path)
    assert meta["format"] == "avfleet-policy" and meta["format_version"] == 1
    assert meta["architecture"] == pol.config.to_dict()
    assert meta["observation"]["feature_names"] == list(NAMES)
    assert meta["observation"]["normalisation"]["shift"] == [0.0] * 5
    assert meta["observation"]["normalisation"]["scale"] == [1.0] * 5
    assert meta["action"]["low"] == -1.5 and meta["action"]["high"] == 1.5
    assert meta["training"] == TRAINING
    assert meta["code_version"].startswith("avfleet ")
    assert meta["content_hash"] == h and len(h) == 64
    assert sorted(os.listdir(path)) == sorted([META_FILE, WEIGHTS_FILE])


def test_saving_is_deterministic(tmp_path):
    pol = make_policy()
    save_checkpoint(tmp_path / "a", pol)
    save_checkpoint(tmp_path / "b", load_checkpoint(tmp_path / "a"))
    for f in (META_FILE, WEIGHTS_FILE):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes()
    other = make_policy(seed=1)
    assert other.content_hash != pol.content_hash
    # training the weights changes the hash (the cache follows in-place updates)
    before = pol.policy_hash
    with torch.no_grad():
        pol.net.pi_head.bias.add_(0.1)
    assert pol.policy_hash != before


def test_normalisation_travels_inside_the_checkpoint(tmp_path):
    spec = ObservationSpec(NAMES, shift=(0.3, 0, 0.1, 0, 0.1), scale=(0.2, 0.1, 0.5, 0.1, 0.5))
    pol = make_policy(spec=spec)
    plain = make_policy()
    obs, pos = inputs()
    assert not np.array_equal(pol.act(obs, pos).accel, plain.act(obs, pos).accel)
    save_checkpoint(tmp_path / "n", pol)
    loaded = load_checkpoint(tmp_path / "n", expected_spec=NAMES)
    assert loaded.obs_spec == spec
    assert np.array_equal(loaded.act(obs, pos).accel, pol.act(obs, pos).accel)


def test_overwrite_is_explicit_and_atomic(tmp_path):
    pol = make_policy()
    path = tmp_path / "c"
    save_checkpoint(path, pol)
    with pytest.raises(CheckpointError, match="already exists"):
        save_checkpoint(path, pol)
    with torch.no_grad():
        pol.net.pi_head.bias.add_(1.0)
    h = save_checkpoint(path, pol, overwrite=True, training={"scenario": "merge2", "steps": 99, "seed": 1})
    assert load_checkpoint(path).content_hash == h
    assert read_metadata(path)["training"]["steps"] == 99
    assert sorted(os.listdir(tmp_path)) == ["c"]  # no temporary or old directories left


# -- refusals ----------------------------------------------------------------------------------
def test_missing(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="not a policy checkpoint"):
        load_checkpoint(tmp_path / "empty")


def test_corrupt_weights_refused(saved):
    _, path, _ = saved
    raw = bytearray((path / WEIGHTS_FILE).read_bytes())
    raw[-3] ^= 0xFF
    (path / WEIGHTS_FILE).write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="weights are corrupt or were replaced"):
        load_checkpoint(path)


def test_missing_weights_refused(saved):
    _, path, _ = saved
    (path / WEIGHTS_FILE).unlink()
    with pytest.raises(CheckpointError, match="weights file .* is missing"):
        load_checkpoint(path)


def test_truncated_safetensors_refused_even_with_matching_hashes(saved):
    _, path, _ = saved
    import hashlib

    raw = (path / WEIGHTS_FILE).read_bytes()[:100]
    (path / WEIGHTS_FILE).write_bytes(raw)
    rewrite_meta(path, lambda m: m.update(weights_sha256=hashlib.sha256(raw).hexdigest()))
    with pytest.raises(CheckpointError, match="corrupt safetensors"):
        load_checkpoint(path)


def test_corrupt_json_refused(saved):
    _, path, _ = saved
    (path / META_FILE).write_text('{"format": "avfleet-policy", ')
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_checkpoint(path)


def test_edited_metadata_refused(saved):
    _, path, _ = saved
    meta = json.loads((path / META_FILE).read_text())
    meta["training"]["scenario"] = "merge2"
    (path / META_FILE).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="metadata was modified"):
        load_checkpoint(path)


def test_wrong_format_version_refused(saved):
    _, path, _ = saved
    rewrite_meta(path, lambda m: m.update(format_version=2))
    with pytest.raises(CheckpointError, match="format version 2 is not supported"):
        load_checkpoint(path)


def test_architecture_weights_mismatch_refused(saved):
    pol, path, _ = saved
    if pol.arch == "attention":
        rewrite_meta(path, lambda m: m["architecture"].update(num_heads=2))
    else:
        rewrite_meta(path, lambda m: m["architecture"].update(num_rl=13))
    with pytest.raises(CheckpointError, match="weights do not fit the architecture.*shape mismatch"):
        load_checkpoint(path)


def test_invalid_architecture_refused(saved):
    _, path, _ = saved
    rewrite_meta(path, lambda m: m["architecture"].update(arch="transformer"))
    with pytest.raises(CheckpointError, match="invalid metadata: .*arch must be one of"):
        load_checkpoint(path)


def test_observation_mismatch_refused(saved):
    _, path, _ = saved
    swapped = list(NAMES)
    swapped[1], swapped[2] = swapped[2], swapped[1]
    with pytest.raises(CheckpointError, match="observation mismatch"):
        load_checkpoint(path, expected_spec=swapped)
    with pytest.raises(CheckpointError, match="observation mismatch"):
        load_checkpoint(path, expected_spec=list(NAMES)[:4])
    rewrite_meta(path, lambda m: m["observation"].update(feature_names=list(NAMES)[:4]))
    with pytest.raises(CheckpointError, match="invalid metadata"):
        load_checkpoint(path)


def test_action_mismatch_refused(saved):
    _, path, _ = saved
    with pytest.raises(CheckpointError, match="action bounds mismatch"):
        load_checkpoint(path, expected_action=ActionSpec(-3.0, 3.0))


def test_normalisation_disagreement_refused(saved):
    _, path, _ = saved
    rewrite_meta(path, lambda m: m["observation"]["normalisation"].update(scale=[2.0] * 5))
    with pytest.raises(CheckpointError, match="normalisation in the weights"):
        load_checkpoint(path)


def test_non_finite_weights_refused(tmp_path):
    pol = make_policy()
    with torch.no_grad():
        pol.net.pi_head.bias[0] = float("nan")
    save_checkpoint(tmp_path / "nan", pol)
    with pytest.raises(CheckpointError, match="non-finite"):
        load_checkpoint(tmp_path / "nan")


def test_bad_training_metadata_refused(saved):
    _, path, _ = saved
    rewrite_meta(path, lambda m: m["training"].update(steps=-5))
    with pytest.raises(CheckpointError, match="training.steps"):
        load_checkpoint(path)
