"""Rollout workers as Ray actors on a cluster: ``avfleet train --ray-address HOST:PORT``.

The learner (the PPO update) runs where the command runs; each rollout worker is a Ray actor that
holds a ``RolloutWorker``, the same object a local worker process runs, placed by Ray on any node
with a free CPU. The trainer talks to the actors as it talks to its worker processes: weights once
per iteration, then episodes two in flight per worker, and the value update in worker 0. Every
episode carries its own traffic and sampling seeds and results come back in job order, so the
same seeds give the same iterations on a cluster as on local workers.

Every node must hold this project at the same path with its venv (Ray starts the actors with the
node's own Python), as the nodes of ``avfleet study --ray-address`` do.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from .envs import EnvSpec
from .rollout import Job, RolloutWorker, WorkerError
from .trajectory import Trajectory


class RayError(RuntimeError):
    """The cluster could not be reached or could not place the workers."""


def check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Refuse a HOST:PORT where nothing listens at once: ``ray.init`` would retry it for minutes."""
    import socket

    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise RayError(f"--ray-address {address}: expected HOST:PORT (the head's GCS address, `ray start --head` "
                       "prints it)")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise RayError(f"--ray-address {address}: no Ray head answers there ({e.strerror or e})") from None


# Ray's switch that declares a cluster local-only; unset, Ray swaps a loopback head address for the
# host's outside one and connects there (off loopback). Ray reads it once, when it is first imported.
LOCAL_ONLY = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def is_loopback(address: str) -> bool:
    host = address.rpartition(":")[0].strip("[]")
    return host in ("localhost", "::1") or host.startswith("127.")


def connect(address: str):
    """Ray, connected to the cluster at ``address`` (HOST:PORT, checked to answer first), with usage
    reporting off and, for a head on loopback, the cluster declared local-only (as its `ray start`
    must be); every refusal is a RayError that names the address. Training and studies both join a
    cluster through here."""
    import os
    import sys

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if is_loopback(address):
        if "ray" in sys.modules and os.environ.get(LOCAL_ONLY) != "0":
            raise RayError(f"--ray-address {address}: Ray was imported before {LOCAL_ONLY}=0 was set, so it would "
                           "connect to this host's outside address instead of loopback")
        os.environ[LOCAL_ONLY] = "0"
    try:
        import ray
    except ImportError:
        raise RayError("--ray-address needs Ray: pip install ray (requirements.txt pins the version)") from None
    check_reachable(address)
    try:
        ray.init(address=address, logging_level="WARNING", log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as e:
        raise RayError(f"--ray-address {address}: {e}") from None
    return ray


class RayRolloutPool:
    """``workers`` rollout actors on the Ray cluster at ``address``; the interface of ``RolloutPool``."""

    def __init__(self, address: str, env_spec: EnvSpec, config_dict: dict, obs_dict: dict,
                 accel_bounds: tuple[float, float], workers: int, threads_per_worker: int = 1):
        self.ray = ray = connect(address)
        actor = ray.remote(num_cpus=threads_per_worker)(RolloutWorker)
        self._actors = [actor.remote(i, env_spec, config_dict, obs_dict, accel_bounds, threads_per_worker)
                        for i in range(workers)]
        self._value = None  # the value update's reference, while it runs in worker 0

    def _get(self, refs):
        try:
            return self.ray.get(refs)
        except self.ray.exceptions.RayTaskError as e:
            raise WorkerError(f"rollout worker failed:\n{e}") from None
        except self.ray.exceptions.RayActorError as e:
            raise WorkerError(f"a rollout worker died: {e}") from None

    def set_weights(self, state_dict: dict) -> None:
        cpu = self.ray.put({k: v.detach().cpu().clone() for k, v in state_dict.items()})
        self._get([a.set_weights.remote(cpu) for a in self._actors])

    def run(self, jobs: Sequence[Job], on_result: Callable[[Trajectory], None] | None = None) -> list[Trajectory]:
        """Run every job; returns the trajectories in job order. ``on_result`` sees each as it ends."""
        pending = list(jobs)
        running: dict = {}  # reference -> the actor running it
        results: dict[int, Trajectory] = {}
        # two jobs in flight per actor, so an actor never waits for the trainer between episodes
        for _ in range(2):
            for a in self._actors:
                if pending:
                    running[a.run_job.remote(pending.pop(0))] = a
        while running:
            (ref,), _ = self.ray.wait(list(running), num_returns=1)
            actor = running.pop(ref)
            traj = self._get(ref)
            results[traj.episode] = traj
            if on_result:
                on_result(traj)
            if pending:
                running[actor.run_job.remote(pending.pop(0))] = actor
        return [results[j.episode] for j in jobs]

    def start_value_update(self, job) -> None:
        self._value = self._actors[0].value_update.remote(job)

    def finish_value_update(self):
        ref, self._value = self._value, None
        return self._get(ref)

    def close(self) -> None:
        for a in self._actors:
            self.ray.kill(a)
        self._actors = []
        self.ray.shutdown()

    def __enter__(self) -> RayRolloutPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
