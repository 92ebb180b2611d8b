"""`avfleet bench --sections swap`: live fleet-wide policy swaps on a running merge2 fleet.

A fleet (pool 20, lockstep, processes mode, 3 episodes, so that it still steps when the later swaps
arrive) starts with one policy; once it steps, `avfleet swap` asks for the other (then back, ...)
every 2 s. For each swap: the time the controllers took to validate and load, the time from the
`avfleet swap` call and from the bridge's receipt to the first step the new policy drives, and the
bridge's collect time (the control-loop latency) of the step during which it loaded, against the
normal steps'. Target: no step slower than the lockstep deadline while a swap loads.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import time
from pathlib import Path

from benchmarks import fleet_process

DEADLINE_S = 0.5
EPISODES = 3
SWAPS = 3
SETTLE_S = 3.0  # stepping before the first swap
BETWEEN_S = 2.0


def swap_calls(policies: tuple[str, str], swaps: int, key: Path, namespace: str, domain: list[str]) -> list:
    """(wall time of the call, exit code) of each `avfleet swap`, alternating the two policies."""
    calls = []
    for i in range(swaps):
        t = time.time()
        r = subprocess.run(fleet_process.avfleet("swap", "--policy", policies[(i + 1) % 2], "--key-file", str(key),
                                                 "--namespace", namespace, *domain), capture_output=True)
        calls.append((t, r.returncode))
        time.sleep(BETWEEN_S)
    return calls


def section_swap(policy: str, new_policy: str, swaps: int, pool: int, work: Path, domain_id: int | None) -> dict:
    out, key, namespace = work / "swap_run", work / "swap.key", f"bench_swap_{os.getpid()}"
    subprocess.run(fleet_process.avfleet("keygen", str(key)), check=True, capture_output=True)
    domain = ["--domain-id", str(domain_id)] if domain_id is not None else []
    proc = fleet_process.start(out, pool, domain_id, "--episodes", str(EPISODES), "--policy", policy,
                               "--deadline", str(DEADLINE_S), "--key-file", str(key), "--namespace", namespace)
    with fleet_process.stopped_on_error(proc):
        fleet_process.wait_ready(proc, out)
        time.sleep(SETTLE_S)
        calls = swap_calls((policy, new_policy), swaps, key, namespace, domain)
    fleet_process.finish(proc, out)
    return measured(fleet_process.bridge_record(out), calls) | {"pool": pool, "deadline_ms": DEADLINE_S * 1e3}


def measured(bridge: dict, calls: list) -> dict:
    """Each swap's times from the bridge's step timing; step numbers restart per episode, so each
    swap is placed in the episode by the wall clock."""
    timing = {(ep, step): (wall, ms) for ep, step, wall, ms in bridge["step_timing"]}
    swap_keys = set()
    for s in bridge["swaps"]:
        s["episode"] = max((ep for (ep, _), (wall, _) in timing.items() if wall <= s["requested_wall"]), default=0)
        swap_keys.add((s["episode"], s["during_step"]))
    normal = [ms for key, (_, ms) in timing.items() if key not in swap_keys]
    rows = []
    for s, (t_call, code) in zip(bridge["swaps"], calls):
        first_new = timing.get((s["episode"], s["at_step"]), (float("nan"),))[0]
        rows.append({"ok": code == 0, "load_ms": s["load_ms"], "from_call_ms": (first_new - t_call) * 1e3,
                     "from_bridge_ms": (first_new - s["requested_wall"]) * 1e3,
                     "swap_step_collect_ms": timing[(s["episode"], s["during_step"])][1]})
    return {"normal_collect_median_ms": statistics.median(normal), "normal_collect_max_ms": max(normal),
            "slowest_step_ms": max(ms for _, ms in timing.values()), "swaps": rows}


def markdown(res: dict) -> list[str]:
    over = res["slowest_step_ms"] >= res["deadline_ms"]
    lines = [f"## Live policy swaps (merge2, pool {res['pool']}, lockstep deadline {res['deadline_ms']:.0f} ms)", "",
             f"Normal steps' collect time: median {res['normal_collect_median_ms']:.1f} ms, max "
             f"{res['normal_collect_max_ms']:.1f} ms. To the first step the new policy drives: from the `avfleet swap` "
             "call (which includes that process starting ROS and discovering the fleet), and from the bridge "
             "receiving the request.", "",
             "| swap | ok | load ms | from call ms | from bridge ms | swap step collect ms |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {i} | {'yes' if r['ok'] else '**no**'} | {r['load_ms']:.1f} | {r['from_call_ms']:.1f} | "
              f"{r['from_bridge_ms']:.1f} | {r['swap_step_collect_ms']:.1f} |" for i, r in enumerate(res["swaps"])]
    return [*lines, "", f"Slowest step overall: {res['slowest_step_ms']:.1f} ms "
                        f"({'**over**' if over else 'under'} the deadline)."]
