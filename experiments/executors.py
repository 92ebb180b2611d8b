"""Where a study's tasks run: each task is one `avfleet` command in its own process, locally up to
``workers`` at once (LocalExecutor), or one Ray task each on a cluster (RayExecutor: a training asks
Ray for as many CPUs as its rollout workers), writing its run folder on the node that runs it and
sending the logs back to this process, so the nodes need no shared disk unless an interrupted run is
to resume on another node."""

from __future__ import annotations

import concurrent.futures
import io
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from experiments.folder import RESUME_FILES, reached
from fleet_launch.commandline import CommandError

# Child processes of the tasks running in this process (the local path), so that an interrupt
# reaches them as the Ctrl-C it is: each training saves its last finished iteration and exits.
_CHILDREN: set[subprocess.Popen] = set()
_CHILDREN_LOCK = threading.Lock()
_STOPPING = threading.Event()  # set by an interrupt: no task starts a command after it


def _run(argv: list[str], log, env: dict) -> int:
    with _CHILDREN_LOCK:
        if _STOPPING.is_set():
            raise KeyboardInterrupt
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
        _CHILDREN.add(proc)
    try:
        return proc.wait()
    except BaseException:  # a Ray cancel or an interrupt: let the command stop cleanly first
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        raise
    finally:
        with _CHILDREN_LOCK:
            _CHILDREN.discard(proc)


def avfleet_command() -> list[str]:
    """The `avfleet` command of the Python running this task (its console script where installed)."""
    script = Path(sys.executable).with_name("avfleet")
    return [str(script)] if script.exists() else [sys.executable, "-m", "avfleet.cli"]


def execute(task: dict) -> dict:
    """Run one task where this process is (here, or in a Ray worker) and return its result: the
    exit status, the end of its output, and the files it produced for the study folder."""
    t0 = time.perf_counter()
    if task["kind"] == "train":
        return _execute_train(task, t0)
    with tempfile.TemporaryDirectory(prefix="avfleet-study-") as tmp:
        for rel, data in task["inputs"].items():
            (Path(tmp) / rel).parent.mkdir(parents=True, exist_ok=True)
            (Path(tmp) / rel).write_bytes(data)
        log = io.BytesIO()
        with tempfile.TemporaryFile() as out:
            rc = _run(avfleet_command() + [a.replace("{tmp}", tmp) for a in task["argv"]], out, dict(os.environ))
            out.seek(0)
            log.write(out.read())
        files = {}
        for dst, src in task["outputs"].items():
            src_path = Path(src.replace("{tmp}", tmp))
            if rc == 0 and src_path.exists():
                files[dst] = src_path.read_bytes()
    return {"name": task["name"], "kind": task["kind"], "rc": rc, "state": "done" if rc == 0 else "failed",
            "tail": _tail(log.getvalue()), "files": files, "wall_s": time.perf_counter() - t0}


def _execute_train(task: dict, t0: float) -> dict:
    """Train (or resume, or leave alone) one run folder, then hand back its logs."""
    run_dir = Path(task["run_dir"])
    if task["inputs"] and not (run_dir / "trainer_state.pt").exists():  # continue the logged run
        run_dir.mkdir(parents=True, exist_ok=True)
        for rel, data in task["inputs"].items():
            (run_dir / rel).write_bytes(data)
    done = (run_dir / "policy" / "policy.json").exists() and reached(run_dir / "progress.csv") >= task["budget"]
    rc, state, tail = 0, "done", b""
    if not done:
        resume = (run_dir / "trainer_state.pt").exists()
        run_dir.mkdir(parents=True, exist_ok=True)
        argv = avfleet_command() + ["train", *task["argv"], "--out", str(run_dir), "--no-progress",
                             *(["--resume"] if resume else [])]
        shown = argv[argv.index("train"):]
        env = dict(os.environ, OMP_NUM_THREADS=str(task["threads"]))
        with open(run_dir / "train.log", "ab") as log:
            log.write(f"\n{time.strftime('%Y-%m-%d %H:%M:%S')} avfleet study: avfleet {' '.join(shown)}\n".encode())
            log.flush()
            rc = _run(argv, log, env)
        tail = _tail((run_dir / "train.log").read_bytes())
        state = ("resumed" if resume else "trained") if rc == 0 else "failed"
    files = {}
    if rc == 0:
        name = task["name"]
        for rel in RESUME_FILES:
            files[f"logs/{name}/{rel}"] = (run_dir / rel).read_bytes()
        for p in sorted((run_dir / "policy").iterdir()):
            if p.is_file():
                files[f"logs/{name}/policy/{p.name}"] = p.read_bytes()
    return {"name": task["name"], "kind": "train", "rc": rc, "state": state, "tail": tail, "files": files,
            "wall_s": time.perf_counter() - t0}


def _tail(data: bytes, lines: int = 15) -> str:
    return "\n".join(data.decode(errors="replace").rstrip().splitlines()[-lines:])


class LocalExecutor:
    """Up to ``workers`` tasks at once, each in its own child process of this one; a task marked
    ``alone`` (a sweep through ROS) starts once the others have finished and runs by itself."""

    def __init__(self, workers: int):
        self.workers = workers
        self.pool = concurrent.futures.ThreadPoolExecutor(max_workers=workers)
        self.running: dict[concurrent.futures.Future, dict] = {}

    def has_room(self, task: dict) -> bool:
        if task.get("alone") or any(t.get("alone") for t in self.running.values()):
            return not self.running
        return len(self.running) < self.workers

    def submit(self, task: dict) -> None:
        self.running[self.pool.submit(execute, task)] = task

    def wait(self, timeout: float) -> list[dict]:
        done, _ = concurrent.futures.wait(list(self.running), timeout=timeout,
                                          return_when=concurrent.futures.FIRST_COMPLETED)
        return [_result(self.running.pop(f), f.result) for f in done]

    def interrupt(self) -> None:
        with _CHILDREN_LOCK:
            _STOPPING.set()
            for proc in _CHILDREN:
                proc.send_signal(signal.SIGINT)
        self.pool.shutdown(wait=True, cancel_futures=True)

    def close(self) -> None:
        self.pool.shutdown(wait=True)


class RayExecutor:
    """Each task a Ray task on the cluster at ``address``: a training asks for its rollout
    workers' CPUs, an evaluation for one."""

    def __init__(self, address: str):
        from training.ray_rollout import RayError, connect

        try:
            self.ray = ray = connect(address)
        except RayError as e:
            raise CommandError(str(e)) from None
        self.remote = ray.remote(execute)
        self.running: dict = {}

    def has_room(self, task: dict) -> bool:
        return True  # Ray queues the tasks until a node has their CPUs

    def submit(self, task: dict) -> None:
        ref = self.remote.options(num_cpus=task["cpus"], name=task["name"], max_retries=1).remote(task)
        self.running[ref] = task

    def wait(self, timeout: float) -> list[dict]:
        if not self.running:
            return []
        done, _ = self.ray.wait(list(self.running), num_returns=1, timeout=timeout)
        return [_result(self.running.pop(ref), lambda ref=ref: self.ray.get(ref)) for ref in done]

    def interrupt(self) -> None:
        for ref in self.running:
            self.ray.cancel(ref)
        self.close()

    def close(self) -> None:
        self.ray.shutdown()


def _result(task: dict, get) -> dict:
    try:
        return get()
    except Exception as e:  # the task itself broke (not its command): report it as failed
        return {"name": task["name"], "kind": task["kind"], "rc": -1, "state": "failed",
                "tail": f"{type(e).__name__}: {e}", "files": {}, "wall_s": 0.0}
