"""`avfleet bench --sections record`: what recording a bag (`avfleet run --record`) costs an episode.

Full merge2 episodes (the bundled policy, pool 20, lockstep) with and without `--record`,
alternated; the medians of the episode wall time and the control latency p99 of each, their ratio,
and the bag's size.
"""

from __future__ import annotations

import shutil
import statistics
from pathlib import Path

from benchmarks import fleet_process

MEASURES = ("wall_s", "p99_ms", "bag_mb")


def episode(work: Path, pool: int, domain_id: int | None, record: bool) -> dict:
    out, bag = work / "record_run", work / "record_bag"
    shutil.rmtree(bag, ignore_errors=True)
    proc = fleet_process.start(out, pool, domain_id, *(["--record", str(bag)] if record else []))
    res = fleet_process.finish(proc, out)
    size = sum(f.stat().st_size for f in bag.iterdir()) if record else 0
    return {"wall_s": res["wall_s"], "p99_ms": res["control_latency_ms"]["p99"], "bag_mb": size / 1e6}


def section_record(repeats: int, pool: int, work: Path, domain_id: int | None) -> dict:
    runs = {"plain": [], "record": []}
    for _ in range(repeats):  # alternated, so a slow moment of the machine hits both
        for kind in runs:
            runs[kind].append(episode(work, pool, domain_id, kind == "record"))
    med = {kind: {m: statistics.median(x[m] for x in v) for m in MEASURES} for kind, v in runs.items()}
    return {"pool": pool, "repeats": repeats, "runs": runs, "median": med,
            "ratio": med["record"]["wall_s"] / med["plain"]["wall_s"]}


def markdown(res: dict) -> list[str]:
    plain, rec = res["median"]["plain"], res["median"]["record"]
    return [f"## Recording a bag (merge2, pool {res['pool']}, lockstep; medians of {res['repeats']} alternated runs)",
            "", "| | episode wall s | control latency p99 ms | bag MB |", "|---|---|---|---|",
            f"| without `--record` | {plain['wall_s']:.2f} | {plain['p99_ms']:.2f} | |",
            f"| with `--record` | {rec['wall_s']:.2f} ({res['ratio']:.2f}x) | {rec['p99_ms']:.2f} | "
            f"{rec['bag_mb']:.1f} |"]
