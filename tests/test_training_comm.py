"""Training under a communication model masks exactly the edges a controller would not hear."""

import numpy as np
import pytest

from fleet_control.comms import CommConfig, CommError, Receiver, check_trainable, parse_comm, training_mask
from fleet_policy import Policy, PolicyConfig
from training.rollout import Job, numpy_actor, run_episode
from training.toy import FEATURE_NAMES, ToyRoad


def test_training_mask_is_what_each_receiver_hears():
    cfg = CommConfig(model="gilbert-elliott", p_gb=0.3, p_bg=0.4, loss_good=0.1, loss_bad=0.9, range_m=60.0, seed=5)
    ids = ["a", "b", "c", "d"]
    links: dict = {}
    receivers = {v: Receiver(cfg, v, episode=2) for v in ids}
    rng = np.random.default_rng(0)
    for step in range(40):
        pos = rng.uniform(0, 150, len(ids))
        keep = training_mask(cfg, links, ids, pos, step, episode=2)
        for i, rx in enumerate(ids):
            for j, tx in enumerate(ids):
                if i != j:
                    receivers[rx].offer(tx, step, tx, pos[j] - pos[i])
            heard = receivers[rx].heard(step)
            assert {ids[j] for j in np.flatnonzero(keep[i]) if j != i} == set(heard), (step, rx)
        assert keep.diagonal().all()


def test_rollouts_under_comm_record_masks_at_the_model_loss_rate():
    policy = Policy.create(PolicyConfig(), list(FEATURE_NAMES), seed=0)
    spec = "model=bernoulli,loss=0.4"
    traj = run_episode(ToyRoad(horizon=200), numpy_actor(policy.net),
                       Job(episode=0, seed=1, sample_seed=1, comm=spec), (-1.5, 1.5))
    assert traj.edges is not None and len(traj.edges) == int((traj.counts.astype(int) ** 2).sum())
    off = []
    start = 0
    for n in traj.counts:
        m = traj.edges[start:start + n * n].reshape(n, n)
        start += n * n
        off.extend(m[~np.eye(n, dtype=bool)])
    assert len(off) > 500 and np.mean(off) == pytest.approx(0.6, abs=0.05)


@pytest.mark.parametrize("spec", ["delay=1", "stale=reuse,max_age=2", "max_age=0"])
def test_training_refuses_delays_and_stale_copies(spec):
    with pytest.raises(CommError, match="training supports"):
        check_trainable(parse_comm(spec))
