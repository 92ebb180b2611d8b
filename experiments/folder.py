"""The study folder (committed: logs/, evals/, sweeps/, figures/, tables/) and the run folders (not
committed): what each holds of a run, read back; files written atomically."""

from __future__ import annotations

import csv
import json
import os
import shutil
from pathlib import Path

from experiments.spec import Group, HeldOutTraffic, Study


def read_progress(path: Path) -> list[dict]:
    """The rows of a progress.csv (empty if there is none or it is unreadable)."""
    try:
        with open(path, newline="") as f:
            return [r for r in csv.DictReader(f) if r.get("timesteps", "").isdigit()]
    except OSError:
        return []


def reached(path: Path) -> int:
    rows = read_progress(path)
    return int(rows[-1]["timesteps"]) if rows else 0


def policy_hash(policy_dir: Path) -> str | None:
    from fleet_policy.serialise import HASH_CHARS

    try:
        return json.loads((policy_dir / "policy.json").read_text())["content_hash"][:HASH_CHARS]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def logged_run(study: Study, run: str) -> dict:
    """A run as the study folder has it: steps reached, the final policy's hash (None: no finished run)."""
    d = study.folder / "logs" / run
    return {"steps": reached(d / "progress.csv"), "policy_hash": policy_hash(d / "policy")}


def eval_path(study: Study, scenario: str, what: str) -> Path:
    return study.folder / "evals" / scenario / f"{what}.json"


def finished_hash(study: Study, group: Group, run: str) -> str | None:
    """The final policy's hash of a logged run that reached its group's budget (None: not finished,
    e.g. logged at a budget the spec has since raised)."""
    have = logged_run(study, run)
    return have["policy_hash"] if have["steps"] >= group.budget else None


def sweep_path(study: Study, what: str) -> Path:
    return study.folder / "sweeps" / f"{what}.json"


def sweep_current(study: Study, run: str, have: str | None) -> dict | None:
    """A run's sweep from the study folder if it is of the spec's settings and of the policy whose
    hash is ``have``."""
    res = read_json(sweep_path(study, run))
    if res is None or have is None or res.get("policy_hash") != have or not study.sweep.made(res):
        return None
    return res


def headroom_path(study: Study) -> Path:
    return study.folder / "headroom" / f"{study.headroom.name}.json"


def headroom_current(study: Study, upper_hash: str | None) -> dict | None:
    """The study folder's headroom JSON if it is of the spec's seeds, has every row `avfleet headroom`
    measures today at every share, and its centralised row is of the policy whose hash is ``upper_hash``
    (None: it has none)."""
    from experiments import headroom

    res = read_json(headroom_path(study))
    if res is None or res.get("seeds") != study.headroom.seeds:
        return None
    if any(set(headroom.MEASURED) - set(rows) for rows in res.get("results", {}).values()):
        return None
    return res if res.get("upper_bound", {}).get("policy_hash") == upper_hash else None


def eval_current(study: Study, path: Path, want_hash: str | None, ev: HeldOutTraffic | None = None,
                 scenario: str | None = None) -> bool:
    """Whether an evaluation JSON is of these held-out seeds (and horizon), of ``scenario``'s fields
    (a variant) and, for a policy, of its current final policy; of the sweep's seeds for its IDM
    baseline (``ev``)."""
    res = read_json(path)
    ev = ev or study.evaluation
    if res is None or [e.get("seed") for e in res.get("episodes", [])] != ev.seeds:
        return False
    if ev.horizon is not None and res.get("config", {}).get("horizon") != ev.horizon:
        return False
    if scenario is not None and not ev.configured(scenario, res):
        return False
    return want_hash is None or res.get("policy_hash") == want_hash


def write_files(folder: Path, files: dict[str, bytes]) -> None:
    """Write a task's files into the study folder; a run's logs replace its earlier ones as a whole."""
    runs = {Path(rel).parts[1] for rel in files if Path(rel).parts[0] == "logs"}
    for run in runs:
        target = folder / "logs" / run
        tmp = folder / "logs" / f".{run}.tmp-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        for rel, data in files.items():
            parts = Path(rel).parts
            if parts[0] == "logs" and parts[1] == run:
                (tmp / Path(*parts[2:])).parent.mkdir(parents=True, exist_ok=True)
                (tmp / Path(*parts[2:])).write_bytes(data)
        old = folder / "logs" / f".{run}.old-{os.getpid()}"
        if target.exists():
            target.rename(old)
        tmp.rename(target)
        shutil.rmtree(old, ignore_errors=True)
    for rel, data in files.items():
        if Path(rel).parts[0] != "logs":
            write_if_changed(folder / rel, data)


def write_if_changed(path: Path, data: bytes) -> bool:
    """Write ``data`` atomically unless the file already holds exactly it (a regenerated figure
    that did not change keeps its file)."""
    if path.exists() and path.read_bytes() == data:
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return True


# What a run folder needs to continue where a logged run stopped (`avfleet train --resume`).
RESUME_FILES = ("progress.csv", "config.json", "trainer_state.pt")
