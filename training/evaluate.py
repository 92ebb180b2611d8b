"""Evaluate a policy checkpoint on a scenario, in this process (one simulation, episode after episode).

Deterministic by default (each AV applies its Gaussian mean); episode ``i`` uses SUMO seed
``seed + i``. The result has the keys of ``avfleet baseline`` plus ``policy_hash``, so the two
JSON files can be compared side by side. Any scenario works with any checkpoint whose features
and action bounds match: the attention policy is set-based, so a policy trained on merge0 runs
on merge2 (the paper's cross-context test); the MLP controls its first ``num_rl`` AVs wherever it is.
A rule-based controller (``fleet_control.classical.ControllerSpec``) evaluates the same way, always
decentralised, on the road of the scenario it drives. A global-view policy (training.global_view,
the centralised upper bound) evaluates only here, batched: it reads each step's global state. A
policy that hears the roadside unit (``hears`` 'avs+roadside') reads each step's ramp vehicles from
a unit of the range it trained with (``roadside_range``), batched and decentralised alike.
"""

from __future__ import annotations

import time
from typing import Any

from fleet_control import decentralised
from fleet_control.classical import ControllerSpec, RuleController, road_of
from fleet_control.roadside_view import trained_range

from .envs import EnvSpec
from .global_view import global_view_actor
from .rollout import Job, run_episode, torch_actor


def evaluate(policy, env_spec: EnvSpec, episodes: int, seed: int, *, deterministic: bool = True,
             progress: bool = False, sample_seed: int = 0, fleet: tuple | None = None,
             sumo_output=None) -> dict[str, Any]:
    """``fleet=(pool, comm)``: decentralised, as the ROS fleet runs it (``fleet_control.decentralised``):
    each AV with a slot decides alone from what its receiver hears; otherwise one batched forward
    over all AVs (the trainer's rollout path). ``sumo_output``: a folder for SUMO's outputs of
    each episode (``episode_<i>_seed_<seed>/``). ``policy``: a Policy, or a ControllerSpec (which
    needs ``fleet``)."""
    from tqdm import tqdm

    from fleet_contract import report

    roadside = None
    if isinstance(policy, ControllerSpec):
        if fleet is None:
            raise ValueError("a rule-based controller decides per vehicle: give fleet=(pool, comm)")
        env = env_spec.make(sumo_output)
        policy = RuleController(policy, road_of(env))
    else:
        import torch

        view = policy.config.view
        if view == "global" and fleet is not None:
            raise ValueError("a global-view policy decides from the whole road, not per vehicle: evaluate it "
                             "batched (no fleet)")
        torch.set_num_threads(1)  # per-step inference on one small set: threads only add overhead
        policy.net.eval()
        roadside = trained_range(policy)
        if roadside is not None and env_spec.is_toy:
            raise ValueError("a policy that hears the roadside unit needs a SUMO scenario: the toy road has no ramp")
        env = env_spec.make(sumo_output)
        actor = torch_actor(policy.net) if view == "local" else global_view_actor(policy.net)
        bounds = (policy.action_spec.low, policy.action_spec.high)
    rows = []
    t0 = time.perf_counter()
    bar = tqdm(total=episodes, unit="episode", desc=f"eval {env_spec.scenario}", disable=not progress, leave=False)
    try:
        for i in range(episodes):
            t = time.perf_counter()
            if fleet is not None:
                pool, comm = fleet
                ep = decentralised.run_episode(env, policy, pool=pool, comm=comm, seed=seed + i, episode=i,
                                               roadside_range=roadside)
            else:
                job = Job(i, seed + i, sample_seed + i, deterministic=deterministic, global_state=view == "global",
                          view=view, roadside_range=roadside)
                traj = run_episode(env, actor, job, bounds, policy.config.input_dim)
                ep = dict(traj.metrics)
                ep["policy_s"] = traj.policy_s
            ep["wall_s"] = time.perf_counter() - t
            rows.append(ep)
            bar.update(1)
            bar.set_postfix(v=f"{ep['mean_speed']:.2f}", ret=f"{ep['return']:.1f}")
    finally:
        bar.close()
        env.close()
    return report.episodes_result(
        env_spec.scenario, policy.arch, env_spec.describe(), rows,
        wall_s=time.perf_counter() - t0,
        policy_hash=policy.policy_hash,
        deterministic=deterministic,
        evaluation="batched" if fleet is None else "decentralised",
        policy_training=policy.training,
        **({} if fleet is None else {"pool": fleet[0], "comm": fleet[1].describe()}),
        **({} if roadside is None else {"roadside_range": roadside}),
    )
