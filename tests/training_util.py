"""What test_training_parts.py and test_global_critic.py share: one value update run in this process
and in rollout worker 0 of a pool, to show that the two give the same weights."""

from __future__ import annotations

import torch

from fleet_policy import ObservationSpec
from training.envs import EnvSpec
from training.rollout import RolloutPool
from training.toy import FEATURE_NAMES


def value_update_here_and_in_worker_0(net, job):
    """The results of ``job`` run by a pool with no workers (in this process) and by one with a
    worker, under one torch thread as in a worker, so that both sum in the same order."""
    results, threads = [], torch.get_num_threads()
    torch.set_num_threads(1)
    spec = ObservationSpec(FEATURE_NAMES)
    try:
        for workers in (0, 1):
            with RolloutPool(EnvSpec("toy"), net.config.to_dict(), spec.to_dict(), (-1.5, 1.5), workers=workers) as pool:
                pool.start_value_update(job)
                results.append(pool.finish_value_update())
    finally:
        torch.set_num_threads(threads)
    return results
