"""The processes of one fleet, supervised: the bridge, the controllers (restarted when they die) and
the reaper that cleans up after a killed launcher; every one stopped by its PID."""

from __future__ import annotations

import subprocess
import threading
import time
from pathlib import Path

from fleet_contract import rosenv
from fleet_launch import process_options, processes

# A dead controller is restarted after 0.5, 1, 2, 4, then 8 s; after that many deaths its slots stay out.
RESTART_BACKOFF_S = (0.5, 1.0, 2.0, 4.0, 8.0)


class Children:
    """The processes of one fleet: the bridge and the controllers, and their log files. It restarts
    a controller that dies (telling the bridge, which takes its slots out of the pool until the new
    node is discovered); ``stop`` ends every child by its PID. Every child also ends by itself if the
    launcher dies (``fleet_contract.lifeline``), and the reaper (``fleet_launch.reaper``) then removes the
    run's private folder and the children's shared memory."""

    def __init__(self):
        self.bridge: subprocess.Popen | None = None
        self.agents: dict[str, processes.ForkedChild] = {}
        self.logs: list = []
        self.restarts: list[dict] = []   # every death and restart, for the results
        self._argv: dict[str, list[str]] = {}
        self._log_path: dict[str, Path] = {}
        self._due: dict[str, float] = {}  # slots -> monotonic time of its restart
        self._death: dict[str, dict] = {}  # slots -> its last entry in restarts
        self._server: processes.CliForkServer | None = None
        self._private: str | None = None
        self._reaper: subprocess.Popen | None = None
        self._stopped = False
        # tend() runs in the thread that follows the bridge, stop() in the caller's: once stopping,
        # a controller that exits is not restarted.
        self._lock = threading.Lock()

    def start_reaper(self) -> None:
        """Start the reaper, which makes the run's private folder: whatever ends the launcher, the
        folder and the children's shared-memory files do not outlive it for long."""
        self._reaper = processes.start_python("fleet_launch.reaper", stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                              stderr=subprocess.DEVNULL)
        self._private = self._reaper.stdout.readline().decode().strip()
        self._reaper.stdout.close()

    def private_dir(self) -> str:
        """A folder (mode 0700) for the run's secrets, removed by the reaper when the run ends."""
        return self._private

    def reaper_pid(self) -> int | None:
        return self._reaper.pid if self._reaper else None

    def started(self, child) -> None:
        """Tell the reaper of a child, so that it waits for it before cleaning up after a killed launcher."""
        self._to_reaper(f"pid {child.pid}")

    def _to_reaper(self, line: str) -> None:
        try:
            self._reaper.stdin.write(line.encode() + b"\n")
            self._reaper.stdin.flush()
        except (BrokenPipeError, ValueError):
            pass  # the reaper is gone: nothing is left to clean up after a kill

    def start_agent(self, slots: str, argv: list[str], log_path: Path) -> None:
        if self._server is None:
            self._server = processes.CliForkServer()
        self._argv[slots], self._log_path[slots] = argv, log_path
        self.agents[slots] = self._server.start(argv, log_path)
        self.started(self.agents[slots])

    def sentinels(self) -> list[int]:
        return [p.sentinel for p in self.agents.values() if p.poll() is None]

    def tend(self, say) -> None:
        """Notice dead controllers (tell the bridge at once, schedule a restart) and restart those due."""
        with self._lock:
            if not self._stopped:
                self._tend(say)

    def _tend(self, say) -> None:
        now = time.monotonic()
        for slots, proc in self.agents.items():
            if proc.poll() is None or slots in self._due:
                continue
            deaths = sum(1 for r in self.restarts if r["slots"] == slots)
            self._tell_bridge(f"down {_slot_list(slots)}")
            self._death[slots] = {"slots": slots, "exit_code": proc.returncode, "died_wall": time.time(),
                                  "restarted_wall": None}
            self.restarts.append(self._death[slots])
            if deaths < len(RESTART_BACKOFF_S):
                self._due[slots] = now + RESTART_BACKOFF_S[deaths]
                say(f"avfleet run: controller {slots} exited with code {proc.returncode}; its vehicles are rebound "
                    f"or driven by IDM; restarting it in {RESTART_BACKOFF_S[deaths]:g} s")
            else:
                self._due[slots] = float("inf")
                say(f"avfleet run: controller {slots} exited with code {proc.returncode} for the "
                    f"{deaths + 1}th time; its slots stay out of the pool")
        for slots, due in list(self._due.items()):
            if due <= now:
                del self._due[slots]
                n = sum(1 for r in self.restarts if r["slots"] == slots)
                log = self._log_path[slots].with_suffix(f".restart{n}.log")
                self.agents[slots] = self._server.start([*self._argv[slots], "--rejoin"], log)
                self.started(self.agents[slots])
                self._death[slots]["restarted_wall"] = time.time()
                self._tell_bridge(f"up {_slot_list(slots)}")
                say(f"avfleet run: controller {slots} restarted (log: {log})")

    def _tell_bridge(self, line: str) -> None:
        try:
            self.bridge.stdin.write(line.encode() + b"\n")
            self.bridge.stdin.flush()
        except (BrokenPipeError, ValueError):
            pass  # the bridge is gone; follow() says so

    def stop(self) -> None:
        """Every child at once: SIGINT, then SIGTERM, then SIGKILL, a bounded wait after each. Once."""
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
            children = ([self.bridge] if self.bridge else []) + list(self.agents.values())
        processes.stop_all(children)
        for log in self.logs:
            log.close()
        rosenv.clean_shm(settle=True)
        if self._reaper is not None:  # it removes the private folder, and is done
            self._to_reaper("done")
            self._reaper.stdin.close()
            self._reaper.wait()


def _slot_list(slots: str) -> str:
    """'3' -> '3'; '0-3' -> '0,1,2,3' (the supervision pipe's form)."""
    return ",".join(str(s) for s in process_options.parse_slots(slots))
