"""`avfleet bench --sections fault`: what one controller killed mid-episode costs the fleet.

Clean merge2 episodes (pool 20, the bundled policy, lockstep) alternate with episodes in which slot
0's controller is killed with SIGKILL a third of a clean episode's wall time after the fleet is
ready; the launcher restarts it and the bridge rebinds its vehicle. The figure is the ratio of the
median episode wall times; the target (docs/RELIABILITY.md): at most 1.5x a clean run.
"""

from __future__ import annotations

import os
import signal
import statistics
import time
from pathlib import Path

from benchmarks import fleet_process

KILL_AFTER = 0.33  # of a clean episode's wall time, after the fleet is ready
TARGET_RATIO = 1.5


def episode(out: Path, pool: int, domain_id: int | None, kill_at_s: float | None) -> dict:
    """One episode, slot 0's controller killed ``kill_at_s`` after the fleet is ready (None: clean)."""
    proc = fleet_process.start(out, pool, domain_id)
    with fleet_process.stopped_on_error(proc):
        if kill_at_s is not None:
            fleet_process.wait_ready(proc, out)
            time.sleep(kill_at_s)
            os.kill(fleet_process.read_pids(out)["agents"]["0"], signal.SIGKILL)
    res = fleet_process.finish(proc, out)
    events = fleet_process.bridge_record(out)["slot_events"]
    back = [e["step"] - o["step"] for o, e in zip(events[::2], events[1::2])]  # taken out, put back
    return {"wall_s": res["wall_s"], "missing": res["commands_missing"], "restarts": len(res["controller_restarts"]),
            "steps_out": back[0] if back else None}


def section_fault(repeats: int, pool: int, work: Path, domain_id: int | None) -> dict:
    """``repeats`` killed episodes and as many clean ones, alternated after a first clean one."""
    first = episode(work / "fault_clean", pool, domain_id, None)
    kill_at = KILL_AFTER * first["wall_s"]
    runs = {"clean": [first], "killed": []}
    for r in range(repeats):
        for kind in ("killed", "clean") if r else ("killed",):
            runs[kind].append(episode(work / f"fault_{kind}", pool, domain_id, kill_at if kind == "killed" else None))
    clean = statistics.median(x["wall_s"] for x in runs["clean"])
    killed = statistics.median(x["wall_s"] for x in runs["killed"])
    return {"pool": pool, "kill_at_s": kill_at, "runs": runs, "clean_wall_s": clean, "killed_wall_s": killed,
            "ratio": killed / clean}


def markdown(res: dict) -> list[str]:
    killed = res["runs"]["killed"]
    return [f"## A controller killed mid-episode (merge2, pool {res['pool']}, lockstep)", "",
            f"Slot 0's controller killed with SIGKILL {res['kill_at_s']:.2f} s after the fleet is ready, alternated",
            "with clean runs; medians of the episode wall time.", "",
            "| | median episode wall s | commands missing | steps until the slot was back |", "|---|---|---|---|",
            f"| clean ({len(res['runs']['clean'])} runs) | {res['clean_wall_s']:.2f} | | |",
            f"| one controller killed ({len(killed)} runs) | {res['killed_wall_s']:.2f} ({res['ratio']:.2f}x) | "
            f"{', '.join(str(x['missing']) for x in killed)} | {', '.join(str(x['steps_out']) for x in killed)} |"]
