"""Reading SUMO's own output files (summary, fcd) back, for checks, exports and plots.

Streaming parsers (iterparse, elements cleared as they go): an fcd file of one episode holds
about 60,000 vehicle records and a long run far more.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass

# One folder per episode under a --sumo-output root.
EPISODE_DIR = "episode_{index:03d}_seed_{seed}"
SCENARIO_FILE = "scenario.json"
SUMMARY_FILE = "summary.xml"
TRIPINFO_FILE = "tripinfo.xml"
FCD_FILE = "fcd.xml"


@dataclass(frozen=True)
class SummaryRow:
    time: float
    running: int
    mean_speed: float  # SUMO's meanSpeed over the running vehicles; -1 when none run
    waiting: int       # vehicles waiting to enter
    arrived: int
    inserted: int
    collisions: int


def read_summary(path: str | os.PathLike) -> list[SummaryRow]:
    rows = []
    for _, el in ET.iterparse(path, events=("end",)):
        if el.tag == "step":
            rows.append(SummaryRow(
                time=float(el.get("time")), running=int(el.get("running")),
                mean_speed=float(el.get("meanSpeed")), waiting=int(el.get("waiting")),
                arrived=int(el.get("arrived")),
                inserted=int(el.get("inserted")), collisions=int(el.get("collisions", 0)),
            ))
            el.clear()
    return rows


@dataclass(frozen=True)
class SummaryMetrics:
    """The episode metrics that SUMO's summary output gives on its own (see scenario.metrics)."""

    mean_speed: float         # sum(meanSpeed * running) / sum(running)
    system_mean_speed: float  # sum(meanSpeed * running) / sum(running + waiting)
    mean_waiting: float       # mean of waiting over the rows kept
    rows: int                 # rows kept


def summary_metrics(rows: list[SummaryRow], step_length: float, every: float | None = None,
                    until: float | None = None) -> SummaryMetrics:
    """The metrics of SUMO's summary rows.

    SUMO labels a summary row with the time at which its step *began*: the row "t" describes
    the network at t + step_length, which is when MergeSimulation (reading after the step)
    sees it. ``every`` keeps only rows whose end time is a multiple of it (the control period,
    to sample at the same instants as MergeSimulation); ``until`` drops rows ending later."""
    speed_sum = running = waiting = kept = 0.0
    for r in rows:
        end = r.time + step_length
        if until is not None and end > until + 1e-9:
            continue
        if every is not None and abs(end / every - round(end / every)) > 1e-6:
            continue
        kept += 1
        waiting += r.waiting
        if r.running > 0:
            speed_sum += r.mean_speed * r.running
            running += r.running
    return SummaryMetrics(
        mean_speed=speed_sum / running if running else 0.0,
        system_mean_speed=speed_sum / (running + waiting) if running + waiting else 0.0,
        mean_waiting=waiting / kept if kept else 0.0, rows=int(kept))


def summary_mean_speed(rows: list[SummaryRow], step_length: float, every: float | None = None,
                       until: float | None = None) -> float:
    """Vehicle-weighted mean speed of summary rows (``summary_metrics``)."""
    return summary_metrics(rows, step_length, every, until).mean_speed


def tripinfo_delay(path: str | os.PathLike) -> tuple[int, float]:
    """(trips, sum of timeLoss + departDelay) over every trip of a tripinfo file; with
    write-unfinished and write-undeparted on (as MergeSimulation writes it) that is every
    vehicle scheduled during the episode."""
    trips, total = 0, 0.0
    for _, el in ET.iterparse(path, events=("end",)):
        if el.tag == "tripinfo":
            trips += 1
            total += float(el.get("timeLoss")) + float(el.get("departDelay"))
            el.clear()
    return trips, total


@dataclass(frozen=True)
class FcdRecord:
    time: float
    veh_id: str
    veh_type: str
    speed: float
    lane: str
    pos: float


def iter_fcd(path: str | os.PathLike) -> Iterator[FcdRecord]:
    """Every vehicle record of an fcd file (written with attributes id,type,speed,lane,pos)."""
    time = 0.0
    for event, el in ET.iterparse(path, events=("start", "end")):
        if event == "start":
            if el.tag == "timestep":
                time = float(el.get("time"))
            continue
        if el.tag == "vehicle":
            yield FcdRecord(time, el.get("id"), el.get("type", ""), float(el.get("speed")),
                            el.get("lane", ""), float(el.get("pos", "nan")))
            el.clear()
        elif el.tag == "timestep":
            el.clear()
