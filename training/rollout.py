"""Rollouts: run whole episodes with the current policy, in parallel worker processes.

libsumo allows one simulation per process, so each worker process owns one simulation and a
copy of the policy (its forward pass in numpy, see fleet_policy.numpy_forward). The trainer
broadcasts the weights once per iteration, then hands out episodes one by one; every episode
carries its own environment seed and its own sampling seed, so the trajectories (and hence
training) do not depend on how many workers there are or which worker ran which episode.

A trajectory stores, per control step, the AVs present (features, positions), the unclipped
Gaussian sample of every controlled AV and the Gaussian it was drawn from (mean, log-variance:
the behaviour policy PPO's ratio and KL are taken against), which AVs were controlled, the kept
edges when edge dropout is on, and the shared reward; for a centralised critic (``--critic
global``) or a global-view actor (``--view global``, training.global_view), also each step's
global state (merge_scenario.global_state), which a local-view actor never sees. Values are *not*
computed here: the trainer computes them in one batched pass with the value network it optimises.

Once an iteration's rollouts are in, worker 0 also runs the value network's half of the PPO update
(``value_update``) while the trainer runs the policy's half.
"""

from __future__ import annotations

import multiprocessing as mp
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import wait
from typing import Any

import numpy as np

from .envs import EnvSpec
from .trajectory import Trajectory


@dataclass(frozen=True)
class Job:
    episode: int               # global episode index (also orders the results)
    seed: int                  # environment seed (traffic)
    sample_seed: int           # action noise and edge dropout
    deterministic: bool = False
    edge_dropout: float = 0.0
    comm: str | None = None    # a --comm spec: receiver-side loss/range masks the attention edges
    global_state: bool = False  # record each step's global state (--critic global, --view global)
    view: str = "local"        # 'global': the actor also reads each step's global state (training.global_view)
    roadside_range: float | None = None  # the policy hears the roadside unit of this range (--hears avs+roadside)


def _stack(obs_map, dim: int) -> tuple[np.ndarray, np.ndarray, list]:
    ids = list(obs_map)
    if not ids:
        return np.zeros((0, dim), np.float32), np.zeros(0), ids
    vals = list(obs_map.values())
    f = np.stack([o.features for o in vals]).astype(np.float32, copy=False)
    p = np.fromiter((o.position for o in vals), np.float64, len(vals))
    return f, p, ids


def _tokens(env, unit, obs_map, dim: int) -> tuple[np.ndarray, np.ndarray, list]:
    """A step's token rows (``dim`` wide), positions and the AVs' ids: the AVs, in the ids' order, then,
    with a roadside unit (``unit``, merge_scenario.roadside), the ramp vehicles it sees now, which join a
    step only when it has AVs (fleet_policy.tokens)."""
    if unit is None:
        return _stack(obs_map, dim)
    from fleet_policy.tokens import with_ramp
    from merge_scenario.roadside import ramp_features

    f, p, ids = _stack(obs_map, dim - 1)
    if not ids:
        return np.zeros((0, dim), np.float32), p, ids
    return (*with_ramp(f, p, *ramp_features(unit.rows(env))), ids)


def _kept_with_ramp(keep: np.ndarray, rows: int) -> np.ndarray:
    """An AVs' edge mask (N, N) over a step's ``rows`` tokens: every edge to and from a ramp token kept, as
    the roadside's view arrives whole or not at all, apart from the AVs' messages (comms, edge dropout)."""
    full = np.ones((rows, rows), bool)
    full[:len(keep), :len(keep)] = keep
    return full


def torch_actor(net):
    """An actor calling the torch network (what evaluation uses: the same numbers as Policy.act)."""
    import torch

    def act(f, p, keep):
        with torch.inference_mode():
            out = net(torch.from_numpy(f)[None], torch.from_numpy(p)[None], None,
                      None if keep is None else torch.from_numpy(keep)[None])
        return out.mean[0].numpy(), out.log_var[0].numpy(), out.controlled[0].numpy()

    return act


def numpy_actor(net):
    """An actor with the numpy forward pass (rollouts: several times cheaper per step)."""
    from fleet_policy.numpy_forward import NumpyForward

    return NumpyForward(net)


def run_episode(env, actor, job: Job, accel_bounds: tuple[float, float], dim: int = 5) -> Trajectory:
    """One episode of ``env`` driven by ``actor(features, positions, kept_edges) -> (mean, log_var,
    controlled)`` (with ``job.view`` 'global', ``actor(..., global_state)``: the step's, which
    ``job.global_state`` must then record), recorded as a Trajectory. ``dim``: the width of a token row
    (``PolicyConfig.input_dim``); with ``job.roadside_range`` each step's rows are the AVs' and the ramp's."""
    lo, hi = accel_bounds
    rng = np.random.default_rng(job.sample_seed)
    comm = None
    if job.comm:
        from fleet_control.comms import parse_comm, training_mask

        comm, links = parse_comm(job.comm), {}
    masked = job.edge_dropout > 0 or comm is not None
    counts, obs_l, pos_l, act_l, mean_l, lv_l, ctl_l, rew_l, edge_l = [], [], [], [], [], [], [], [], []
    global_l = []  # each step's global state, read with its observations
    env_s = policy_s = 0.0
    t0 = time.perf_counter()
    env.reset(job.seed)
    unit = None
    if job.roadside_range is not None:  # the episode's road (a mix changes it from one episode to the next)
        from merge_scenario.roadside import RoadsideUnit

        unit = RoadsideUnit(env.net, job.roadside_range)
    obs_map = env.observations()
    if job.global_state:
        global_l.append(env.global_state())
    env_s += time.perf_counter() - t0
    res = None
    while True:
        t0 = time.perf_counter()
        f, p, ids = _tokens(env, unit, obs_map, dim)
        n, n_av = len(f), len(ids)
        actions: dict = {}
        if n:
            keep = None
            if comm is not None:
                keep = training_mask(comm, links, ids, p[:n_av], len(counts), job.episode)
            elif job.edge_dropout > 0:
                keep = rng.random((n_av, n_av)) >= job.edge_dropout
                np.fill_diagonal(keep, True)
            if keep is not None and n > n_av:
                keep = _kept_with_ramp(keep, n)
            if keep is not None:
                edge_l.append(keep.reshape(-1))
            mean, log_var, ctl = actor(f, p, keep) if job.view == "local" else actor(f, p, keep, global_l[-1])
            mean_l.append(mean.astype(np.float32))
            lv_l.append(log_var.astype(np.float32))
            mean = mean.astype(np.float64)
            if job.deterministic:
                a = mean
            else:
                a = mean + np.exp(0.5 * log_var.astype(np.float64)) * rng.standard_normal(n)
            a = np.where(ctl, a, 0.0)
            clipped = np.minimum(np.maximum(a, lo), hi)
            actions = {ids[k]: float(clipped[k]) for k in np.flatnonzero(ctl)}
            obs_l.append(f)
            pos_l.append(p)
            act_l.append(a.astype(np.float32))
            ctl_l.append(ctl)
        counts.append(n)
        t1 = time.perf_counter()
        res = env.step(actions)
        rew_l.append(float(res.reward))
        done = bool(res.done)
        if not done:
            obs_map = env.observations()
            if job.global_state:
                global_l.append(env.global_state())
        t2 = time.perf_counter()
        policy_s += t1 - t0
        env_s += t2 - t1
        if done:
            break
    terminated = bool(res.collided)
    t0 = time.perf_counter()
    if terminated:
        ff, fp = np.zeros((0, dim), np.float32), np.zeros(0)
    else:
        ff, fp, _ = _tokens(env, unit, env.observations(), dim)
    final_global = env.global_state() if job.global_state and not terminated else None
    metrics = env.metrics().to_dict()
    env_s += time.perf_counter() - t0
    cat = lambda xs, shape, dt: np.concatenate(xs).astype(dt, copy=False) if xs else np.zeros(shape, dt)  # noqa: E731
    traj = Trajectory(
        episode=job.episode, seed=job.seed, counts=np.asarray(counts, np.int32),
        obs=cat(obs_l, (0, dim), np.float32), pos=cat(pos_l, (0,), np.float64),
        actions=cat(act_l, (0,), np.float32), means=cat(mean_l, (0,), np.float32),
        log_vars=cat(lv_l, (0,), np.float32), controlled=cat(ctl_l, (0,), bool),
        rewards=np.asarray(rew_l, np.float64),
        edges=cat(edge_l, (0,), bool) if masked else None,
        terminated=terminated, final_obs=ff, final_pos=fp, metrics=metrics, env_s=env_s, policy_s=policy_s,
    )
    if job.global_state:
        traj.global_counts = np.asarray([len(g.vehicles) for g in global_l], np.int32)
        traj.global_vehicles = np.concatenate([g.vehicles for g in global_l])
        traj.global_scalars = np.stack([g.scalars for g in global_l])
        traj.final_global = final_global
    return traj


# -- workers ---------------------------------------------------------------------------------------
def _build(config_dict, obs_dict):
    from fleet_policy import ObservationSpec, PolicyConfig

    from .global_view import build_policy_net

    net = build_policy_net(PolicyConfig.from_dict(config_dict), ObservationSpec.from_dict(obs_dict))
    net.eval()
    return net


def rollout_actor(net):
    """The actor a worker samples with: the numpy forward pass, or for a global-view policy torch's
    (training.global_view says why)."""
    if net.config.view == "global":
        from .global_view import global_view_actor

        return global_view_actor(net)
    return numpy_actor(net)


class RolloutWorker:
    """One rollout worker's state and jobs: a simulation (made at its first episode), a copy of the
    policy, the centralised critic (made at its first value update with --critic global), and the
    value update's compiled loss kept between iterations. A worker process, the in-process pool
    (``workers=0``) and a Ray actor (``ray_rollout``) all run one of these."""

    def __init__(self, index: int, env_spec: EnvSpec, config_dict, obs_dict, accel_bounds,
                 threads: int | None = None):
        import torch

        if threads is not None:  # a process of its own (None: the trainer's, whose threads stay its own)
            torch.set_num_threads(threads)
        self.index, self.env_spec, self.accel_bounds = index, env_spec, accel_bounds
        self.net = _build(config_dict, obs_dict)
        self.actor = rollout_actor(self.net)
        self.env = None
        self.global_critic = None
        self.value_loss = None

    def set_weights(self, state_dict: dict) -> None:
        self.net.load_state_dict(state_dict)
        self.actor = rollout_actor(self.net)

    def run_job(self, job: Job) -> Trajectory:
        if self.env is None:
            self.env = self.env_spec.make()
        traj = run_episode(self.env, self.actor, job, self.accel_bounds, self.net.config.input_dim)
        traj.worker = self.index
        return traj

    def value_update(self, job):
        from .compiled import Compiled
        from .value_update import CRITIC_LOSSES, run_value_update

        if job.critic == "global" and self.global_critic is None:
            from .global_critic import GlobalCritic

            self.global_critic = GlobalCritic()  # its weights come with every job
        self.value_loss = self.value_loss or Compiled(CRITIC_LOSSES[job.critic], job.compile)
        return run_value_update(self.net if job.critic == "local" else self.global_critic, job, self.value_loss)

    def close(self) -> None:
        env, self.env = self.env, None
        if env is not None:
            env.close()


def _worker_main(conn, index: int, env_spec: EnvSpec, config_dict, obs_dict, accel_bounds, threads: int) -> None:
    worker = None
    try:
        worker = RolloutWorker(index, env_spec, config_dict, obs_dict, accel_bounds, threads)
        while True:
            msg = conn.recv()
            kind = msg[0]
            if kind == "close":
                break
            try:
                if kind == "weights":
                    worker.set_weights(msg[1])
                    conn.send(("ok", None))
                elif kind == "job":
                    conn.send(("traj", worker.run_job(msg[1])))
                elif kind == "value":
                    conn.send(("value", worker.value_update(msg[1])))
                else:
                    conn.send(("error", f"unknown message {kind!r}"))
            except Exception:
                conn.send(("error", traceback.format_exc()))
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        if worker is not None:
            try:
                worker.close()
            except Exception:
                pass
        conn.close()


class WorkerError(RuntimeError):
    """A rollout worker failed; carries its traceback."""


@dataclass
class RolloutPool:
    """``workers`` rollout processes (0: run in this process, for tests and debugging)."""

    env_spec: EnvSpec
    config_dict: dict
    obs_dict: dict
    accel_bounds: tuple[float, float]
    workers: int = 2
    threads_per_worker: int = 1
    _procs: list = field(default_factory=list)
    _conns: list = field(default_factory=list)
    _local: RolloutWorker | None = None
    _value_job: Any = None  # with no workers: the value update waiting to run here

    def __post_init__(self) -> None:
        if self.workers == 0:
            self._local = RolloutWorker(0, self.env_spec, self.config_dict, self.obs_dict, self.accel_bounds)
            return
        ctx = mp.get_context("spawn")
        for i in range(self.workers):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker_main, name=f"avfleet-rollout-{i}", daemon=True,
                            args=(child, i, self.env_spec, self.config_dict, self.obs_dict, self.accel_bounds,
                                  self.threads_per_worker))
            p.start()
            child.close()
            self._procs.append(p)
            self._conns.append(parent)

    def _recv(self, conn):
        try:
            kind, payload = conn.recv()
        except EOFError:
            raise WorkerError("a rollout worker died (see its output above)") from None
        if kind == "error":
            raise WorkerError(f"rollout worker failed:\n{payload}")
        return kind, payload

    def set_weights(self, state_dict: dict) -> None:
        if self._local is not None:
            self._local.set_weights(state_dict)
            return
        cpu = {k: v.detach().cpu().clone() for k, v in state_dict.items()}
        for c in self._conns:
            c.send(("weights", cpu))
        for c in self._conns:
            self._recv(c)

    def run(self, jobs: Sequence[Job], on_result: Callable[[Trajectory], None] | None = None) -> list[Trajectory]:
        """Run every job; returns the trajectories in job order. ``on_result`` sees each as it ends."""
        results: dict[int, Trajectory] = {}
        if self._local is not None:
            for j in jobs:
                t = results[j.episode] = self._local.run_job(j)
                if on_result:
                    on_result(t)
            return [results[j.episode] for j in jobs]
        pending = list(jobs)
        busy: dict[Any, int] = {}
        # two jobs in flight per worker, so a worker never waits for the trainer between episodes
        for _ in range(2):
            for c in self._conns:
                if pending:
                    c.send(("job", pending.pop(0)))
                    busy[c] = busy.get(c, 0) + 1
        while len(results) < len(jobs):
            for c in wait([c for c in self._conns if busy.get(c)]):
                _, traj = self._recv(c)
                busy[c] -= 1
                results[traj.episode] = traj
                if on_result:
                    on_result(traj)
                if pending:
                    c.send(("job", pending.pop(0)))
                    busy[c] += 1
        return [results[j.episode] for j in jobs]

    def start_value_update(self, job) -> None:
        """Start the value network's half of the PPO update (``value_update.ValueJob``) in worker 0,
        which is idle once the rollouts are in; with no workers it runs in ``finish_value_update``."""
        if self._local is not None:
            self._value_job = job
            return
        self._conns[0].send(("value", job))

    def finish_value_update(self):
        """Wait for the value update; returns its ``value_update.ValueResult``."""
        if self._local is not None:
            job, self._value_job = self._value_job, None
            return self._local.value_update(job)
        return self._recv(self._conns[0])[1]

    def close(self) -> None:
        if self._local is not None:
            try:
                self._local.close()
            finally:
                self._local = None
            return
        for c in self._conns:
            try:
                c.send(("close",))
            except (BrokenPipeError, OSError):
                pass
        for p in self._procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
                p.join(timeout=5)
        for c in self._conns:
            c.close()
        self._procs, self._conns = [], []

    def __enter__(self) -> RolloutPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
