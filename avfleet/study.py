"""`avfleet study SPEC.toml`: a whole study (trainings, evaluations, figures, tables) from one file.

    avfleet study studies/fig1b.toml [--workers N] [--runs-dir DIR] [--json PATH]
    avfleet study studies/fig1b.toml --ray-address HOST:PORT --runs-dir /shared/runs   # each run a Ray task
    avfleet study studies/fig1b.toml --figures-only        # every figure and table from the committed logs

The spec names groups of training runs (any `avfleet train` option, one run per seed), the held-out
evaluation and the figures and tables. The command trains what is missing (a run folder with a
trainer state resumes with ``--resume``; one that reached its budget is left alone), evaluates
every final policy and the IDM baseline with `avfleet eval` / `avfleet baseline` on the held-out
seeds, sweeps it over message loss with `avfleet sweep-loss` where the spec has a [sweep], copies
each finished run's logs (progress.csv, config.json, trainer_state.pt, the final policy) and every
evaluation's and sweep's JSON into the study folder, and then regenerates every figure (learning curves, mean and
95% CI over seeds; loss figures, avfleet/loss_figure.py) and table (held-out evaluation and
training, Welch's t and Mann-Whitney U between groups) from that folder alone. Rerunning the same command after a kill
continues where it stopped. The spec's format is in docs/RESULTS.md ("Studies").

Each task is one `avfleet` command in its own process: locally up to ``--workers`` at once, or,
with ``--ray-address``, one Ray task each (a training asks Ray for as many CPUs as its rollout
workers), writing its run folder under ``--runs-dir`` on the node that runs it and sending the
logs back to this process, so the nodes need no shared disk unless an interrupted run is to
resume on another node.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import csv
import dataclasses
import io
import itertools
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
import types
import typing
from pathlib import Path

from avfleet import fleet_options
from avfleet.commandline import CommandError

# The learning curves of the paper's figure 1b and the default training measures of a table.
DEFAULT_METRICS = ("episode_return_mean", "outflow_veh_per_hour", "system_mean_speed")
# `avfleet train` options a spec may not set: the study decides them per run.
STUDY_OWNED = ("out", "resume", "progress", "seed")
# What the study adds to the training options: per-group keys and scenario overrides.
GROUP_KEYS = ("name", "label", "seeds")
SCENARIO_KEYS = ("horizon", "set")
# A run is <group>_s<seed>, as `avfleet compare --runs` and scripts/plot_learning_curves.py read folders.
GROUP_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
FILE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
METRIC_LABELS = {"episode_return_mean": "return", "outflow_veh_per_hour": "outflow (veh/h)",
                 "system_mean_speed": "system mean speed (m/s)", "mean_speed": "mean speed (m/s)",
                 "insertion_backlog": "backlog (veh)", "mean_waiting": "vehicles waiting",
                 "mean_delay_s": "delay (s)", "collisions": "collisions"}
# The training measures that IDM's held-out evaluation also has (return depends on the reward).
IDM_METRICS = ("outflow_veh_per_hour", "system_mean_speed", "insertion_backlog", "mean_waiting", "mean_delay_s",
               "mean_speed")
POLL_S = 2.0  # how often the progress view re-reads the running trainings' progress.csv


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("study", help="a study from one spec file: train what is missing, resume what was "
                                     "interrupted, evaluate, and regenerate its figures and tables")
    p.add_argument("spec", metavar="SPEC.toml", help="the study's spec (docs/RESULTS.md, 'Studies')")
    p.add_argument("--figures-only", action="store_true",
                   help="only regenerate the figures and tables, from the study folder's logs")
    p.add_argument("--workers", type=fleet_options.bounded_int(1), default=1,
                   help="tasks at once on this machine (default 1: a training already uses 2 cores); "
                        "a loss sweep through ROS always runs alone")
    p.add_argument("--ray-address", metavar="ADDR",
                   help="run each task on this Ray cluster (HOST:PORT of its head) instead of locally")
    p.add_argument("--runs-dir", metavar="DIR",
                   help="where the run folders are written (default: the spec's study.runs_dir, else "
                        "runs/studies/<spec name>); with --ray-address, a path on the nodes")
    p.add_argument("--json", metavar="PATH", help="also write the summary as JSON")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_study)


# -- the spec ---------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Group:
    """Runs that differ only in their seed."""
    name: str
    label: str
    options: dict  # PPOConfig fields (timesteps included), as `avfleet train` takes them
    horizon: int | None
    sets: dict  # scenario overrides, `--set FIELD=VALUE`
    seeds: tuple[int, ...]
    table: int  # which [[runs]] table it came from: the tables run in their order

    @property
    def budget(self) -> int:
        return self.options["timesteps"]

    @property
    def scenario(self) -> str:
        return self.options.get("scenario", _ppo_default("scenario"))

    def run_names(self) -> list[str]:
        return [f"{self.name}_s{s}" for s in self.seeds]

    def train_argv(self, seed: int) -> list[str]:
        """`avfleet train` arguments of this group's run with ``seed`` (without --out and --resume)."""
        argv = []
        for k, v in self.options.items():
            opt = "--" + k.replace("_", "-")
            argv += ([opt] if v else ["--no-" + k.replace("_", "-")]) if isinstance(v, bool) else [opt, str(v)]
        if self.horizon is not None:
            argv += ["--horizon", str(self.horizon)]
        return argv + set_argv(self.sets) + ["--seed", str(seed)]


def set_argv(sets: dict) -> list[str]:
    """Scenario overrides as `--set FIELD=VALUE` options (VALUE as JSON, as the commands parse it)."""
    return [a for k, v in sets.items() for a in ("--set", f"{k}={json.dumps(v)}")]


@dataclasses.dataclass(frozen=True)
class HeldOutTraffic:
    """Traffic seeds ``seed`` .. ``seed + episodes - 1`` (and a horizon) that no training episode
    uses: what the held-out evaluation and the loss sweep run on, and their IDM baselines."""
    seed: int
    episodes: int
    horizon: int | None

    @property
    def seeds(self) -> list[int]:
        return list(range(self.seed, self.seed + self.episodes))

    def scenario_argv(self, scenario: str) -> list[str]:
        return ["--scenario", scenario, "--seed", str(self.seed), "--episodes", str(self.episodes),
                *(["--horizon", str(self.horizon)] if self.horizon is not None else [])]


@dataclasses.dataclass(frozen=True)
class Evaluation(HeldOutTraffic):
    scenarios: tuple[str, ...]  # named scenarios and variants: each is the folder evals/<name>/
    variants: dict = dataclasses.field(default_factory=dict)  # name -> (named scenario, its overrides)

    def scenario_argv(self, scenario: str) -> list[str]:
        base, sets = self.variants.get(scenario, (scenario, {}))
        return super().scenario_argv(base) + set_argv(sets)

    def configured(self, scenario: str, res: dict) -> bool:
        """Whether an evaluation ran on the scenario fields that ``scenario`` (a variant) sets."""
        _, sets = self.variants.get(scenario, (scenario, {}))
        return all(res.get("config", {}).get(k) == v for k, v in sets.items())


@dataclasses.dataclass(frozen=True)
class Sweep(HeldOutTraffic):
    """The loss sweep of every finished run's final policy (the paper's figure 1c)."""
    scenario: str
    rates: tuple[float, ...]
    model: str
    via: str

    def argv(self) -> list[str]:
        """`avfleet sweep-loss` arguments (without the policy and the output)."""
        return ["--scenario", self.scenario, "--rates", ",".join(repr(r) for r in self.rates), "--seed",
                str(self.seed), "--episodes", str(self.episodes), "--model", self.model, "--via", self.via,
                *(["--horizon", str(self.horizon)] if self.horizon is not None else [])]

    def made(self, res: dict) -> bool:
        """Whether a sweep-loss result is of these settings."""
        return ([r.get("rate") for r in res.get("rates", [])] == list(self.rates)
                and all(res.get(k) == getattr(self, k) for k in ("scenario", "seed", "episodes", "model", "via",
                                                                 "horizon")))


@dataclasses.dataclass(frozen=True)
class LossFigure:
    name: str
    title: str
    groups: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class Figure:
    name: str
    title: str
    groups: tuple[str, ...]
    metrics: tuple[str, ...]
    idm: bool


@dataclasses.dataclass(frozen=True)
class Table:
    name: str
    title: str
    groups: tuple[str, ...]
    scenarios: tuple[str, ...]
    training: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class Study:
    spec: Path
    title: str
    folder: Path  # the study folder: logs/, evals/, figures/, tables/ (committed)
    runs_dir: Path  # the run folders (trainer state, checkpoints; not committed)
    groups: tuple[Group, ...]
    evaluation: Evaluation | None
    figures: tuple[Figure, ...]
    tables: tuple[Table, ...]
    sweep: Sweep | None = None
    loss_figures: tuple[LossFigure, ...] = ()

    def group(self, name: str) -> Group:
        return next(g for g in self.groups if g.name == name)

    def runs(self) -> list[tuple[Group, int]]:
        """Every run: the [[runs]] tables in their order, each seed by seed (so that an unfinished
        study has the same seeds of every group of a table)."""
        order = {g.name: i for i, g in enumerate(self.groups)}
        runs = [(g, s) for g in self.groups for s in g.seeds]
        return sorted(runs, key=lambda r: (r[0].table, r[1], order[r[0].name]))


def _ppo_fields() -> dict[str, dataclasses.Field]:
    from training.config import PPOConfig

    return {f.name: f for f in dataclasses.fields(PPOConfig) if f.metadata.get("cli", True)}


def _ppo_default(name: str):
    f = _ppo_fields()[name]
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


def _check_type(where: str, value, kind) -> None:
    """A TOML value against a PPOConfig field's type (``X | None`` takes an X)."""
    if isinstance(kind, types.UnionType):
        kind = next(a for a in typing.get_args(kind) if a is not type(None))
    ok = (isinstance(value, bool) if kind is bool else
          isinstance(value, int) and not isinstance(value, bool) if kind is int else
          isinstance(value, (int, float)) and not isinstance(value, bool) if kind is float else
          isinstance(value, kind))
    if not ok:
        what = "a number" if kind is float else "an integer" if kind is int else kind.__name__
        raise SpecError(where, f"must be {what}, got {value!r}")


class SpecError(CommandError):
    """A bad spec value; the message names the field (``runs[1].max_rel_pos``)."""

    def __init__(self, where: str, message: str):
        super().__init__(f"{where}: {message}")


def _table(where: str, value, keys: tuple[str, ...]) -> dict:
    if not isinstance(value, dict):
        raise SpecError(where, f"must be a table, got {value!r}")
    for k in value:
        if k not in keys:
            raise SpecError(f"{where}.{k}" if where else k, f"unknown key (known: {', '.join(keys)})")
    return value


def _str(where: str, value, pattern: re.Pattern | None = None) -> str:
    if not isinstance(value, str) or not value or (pattern is not None and not pattern.fullmatch(value)):
        raise SpecError(where, f"must be a {'name of letters, digits, _ . -' if pattern else 'non-empty string'}"
                               f", got {value!r}")
    return value


def _int(where: str, value, low: int, high: int | None = None) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < low or (high is not None and value > high):
        raise SpecError(where, f"must be an integer {'>= ' + str(low) if high is None else f'in [{low}, {high}]'}"
                               f", got {value!r}")
    return value


def _names(where: str, value, known: list[str]) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise SpecError(where, f"must be a non-empty list of names, got {value!r}")
    for v in value:
        if v not in known:
            raise SpecError(where, f"unknown {v!r} (known: {', '.join(known)})")
    if len(set(value)) != len(value):
        raise SpecError(where, "names one twice")
    return tuple(value)


def _groups(train: dict, runs: list) -> list[Group]:
    from training.config import ConfigError, PPOConfig
    from training.envs import EnvSpec

    fields = _ppo_fields()
    hints = typing.get_type_hints(PPOConfig)
    options = tuple(k for k in fields if k not in STUDY_OWNED)
    _table("train", train, (*options, *SCENARIO_KEYS, "seeds"))
    if not isinstance(runs, list) or not runs:
        raise SpecError("runs", "give at least one [[runs]] table")
    groups: list[Group] = []
    for i, run in enumerate(runs):
        where = f"runs[{i}]"
        _table(where, run, (*options, *SCENARIO_KEYS, *GROUP_KEYS))
        merged = {**train, **run}
        listed = [k for k in options if isinstance(run.get(k), list)]
        for combo in itertools.product(*(run[k] for k in listed)):
            values = {**merged, **dict(zip(listed, combo))}
            def src(k: str, where=where, run=run) -> str:  # where the key was given
                return f"{where}.{k}" if k in run else f"train.{k}"

            opts = {k: values[k] for k in options if k in values}
            for k, v in opts.items():
                _check_type(src(k), v, hints[k])
            if "timesteps" not in opts:
                raise SpecError(f"{where}.timesteps", "missing: the budget of every run, in environment steps")
            horizon = values.get("horizon")
            if horizon is not None:
                _int(src("horizon"), horizon, 1)
            sets = _table(src("set"), values.get("set", {}), tuple(values.get("set", {})))
            seeds = values.get("seeds")
            if (not isinstance(seeds, list) or not seeds or len(set(map(str, seeds))) != len(seeds)
                    or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 1000 for s in seeds)):
                raise SpecError(src("seeds"), f"must be a list of distinct training seeds in [0, 999], got {seeds!r}")
            fmt = {**{k: _ppo_default(k) for k in options}, **opts,
                   "C": 2 * opts.get("max_rel_pos", _ppo_default("max_rel_pos")) + 1}
            try:
                name = str(values.get("name", "")).format(**fmt)
                label = str(values.get("label", values.get("name", ""))).format(**fmt)
            except (KeyError, IndexError, ValueError) as e:
                raise SpecError(f"{where}.name", f"cannot fill it in: {e!r} (fields: the options and C)") from None
            _str(f"{where}.name", name, GROUP_NAME)
            if re.search(r"_s\d+$", name) or name == "idm":
                raise SpecError(f"{where}.name", f"{name!r} would read as a run (<group>_s<seed>) or the baseline")
            if any(g.name == name for g in groups):
                raise SpecError(f"{where}.name", f"{name!r} names two groups; put each list-valued option "
                                                 f"({', '.join(listed) or 'none here'}) in it as {{option}}")
            if opts.get("scenario") == "toy":
                raise SpecError(src("scenario"), "a study evaluates on SUMO scenarios against IDM: not 'toy'")
            overrides = dict(sets) | ({} if horizon is None else {"horizon": horizon})
            if "reward" in overrides:
                raise SpecError(src("set"), "give the training reward as reward = ..., not in set")
            try:
                PPOConfig(**opts, seed=seeds[0], out="-", env_overrides=overrides)
                env = EnvSpec(opts.get("scenario", _ppo_default("scenario")), overrides)
                env.feature_names()
                env.describe()
            except ConfigError as e:
                raise SpecError(src(e.field), e.message) from None
            except (ValueError, TypeError) as e:  # the scenario or its overrides
                raise SpecError(src("scenario"), str(e)) from None
            groups.append(Group(name, label, opts, horizon, dict(sets), tuple(seeds), i))
    return groups


def _held_out(where: str, t: dict, scenarios: list[tuple[str, str, dict]], seed: int,
              episodes: int) -> tuple[int, int, int | None]:
    """The ``[where]`` table's seed, episodes and horizon (``seed`` and ``episodes`` the defaults),
    each of ``scenarios`` (where it was given, its named scenario, its overrides) built with that
    horizon."""
    from merge_scenario import get_scenario
    from training.config import TRAIN_SEED_BASE

    horizon = None if t.get("horizon") is None else _int(f"{where}.horizon", t["horizon"], 1)
    for given, base, sets in scenarios:
        try:
            get_scenario(base, **sets, **({} if horizon is None else {"horizon": horizon}))
        except (ValueError, TypeError) as e:
            raise SpecError(given, str(e)) from None
    episodes = _int(f"{where}.episodes", t.get("episodes", episodes), 1)
    seed = _int(f"{where}.seed", t.get("seed", seed), 0, TRAIN_SEED_BASE - episodes)  # below every training seed
    return seed, episodes, horizon


def _evaluation(ev) -> Evaluation | None:
    if ev is None:
        return None
    from merge_scenario.config import NAMED_SCENARIOS

    _table("eval", ev, ("scenarios", "variants", "seed", "episodes", "horizon"))
    scen = ev.get("scenarios")
    if (not isinstance(scen, list) or not scen or not all(isinstance(s, str) for s in scen)
            or len(set(scen)) != len(scen)):
        raise SpecError("eval.scenarios", f"must be a non-empty list of distinct scenario names, got {scen!r}")
    given = _table("eval.variants", ev.get("variants", {}), tuple(ev.get("variants", {})))
    variants = {}
    for name, v in given.items():
        where = f"eval.variants.{name}"
        _str(where, name, FILE_NAME)
        if name in NAMED_SCENARIOS:
            raise SpecError(where, f"{name!r} is a named scenario: give the variant a name of its own")
        if name not in scen:
            raise SpecError(where, "not evaluated: add it to eval.scenarios")
        _table(where, v, ("scenario", "set"))
        sets = _table(f"{where}.set", v.get("set", {}), tuple(v.get("set", {})))
        if not sets:
            raise SpecError(f"{where}.set", 'give the fields it overrides, e.g. set = {inflow_process = "poisson"}')
        for k in ("horizon", "seed", "name"):
            if k in sets:
                raise SpecError(f"{where}.set.{k}", "the held-out traffic is [eval]'s: give its horizon and seed there")
        variants[name] = (_str(f"{where}.scenario", v.get("scenario")), dict(sets))
    seed, episodes, horizon = _held_out("eval", ev, [(f"eval.variants.{s}" if s in variants else "eval.scenarios",
                                                      *variants.get(s, (s, {}))) for s in scen], 1000, 5)
    return Evaluation(scenarios=tuple(scen), seed=seed, episodes=episodes, horizon=horizon, variants=variants)


def _sweep(sw) -> Sweep | None:
    if sw is None:
        return None
    _table("sweep", sw, ("scenario", "rates", "seed", "episodes", "model", "via", "horizon"))
    scenario = _str("sweep.scenario", sw.get("scenario"))
    seed, episodes, horizon = _held_out("sweep", sw, [("sweep.scenario", scenario, {})], 100, 3)
    rates = sw.get("rates")
    if (not isinstance(rates, list) or not rates or len(set(rates)) != len(rates)
            or not all(isinstance(r, (int, float)) and not isinstance(r, bool) and 0 <= r <= 1 for r in rates)):
        raise SpecError("sweep.rates", f"must be a list of distinct loss rates in [0, 1], got {rates!r}")
    choices = {"model": ("bernoulli", "gilbert-elliott"), "via": ("ros", "inprocess")}
    picked = {k: sw.get(k, v[0]) for k, v in choices.items()}
    for k, v in picked.items():
        if v not in choices[k]:
            raise SpecError(f"sweep.{k}", f"must be one of {', '.join(choices[k])}, got {v!r}")
    return Sweep(scenario=scenario, rates=tuple(float(r) for r in rates), seed=seed, episodes=episodes,
                 model=picked["model"], via=picked["via"], horizon=horizon)


def load_spec(path: str, runs_dir: str | None = None) -> Study:
    """The study of a spec file, every field checked (a SpecError names the first bad one)."""
    from training.ppo import PROGRESS_FIELDS

    spec = Path(path)
    try:
        raw = tomllib.loads(spec.read_text())
    except OSError as e:
        raise CommandError(f"{path}: {e.strerror}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise CommandError(f"{path}: not TOML: {e}") from None
    try:
        return _study(spec, raw, runs_dir, PROGRESS_FIELDS)
    except SpecError as e:
        raise CommandError(f"{path}: {e}") from None


def _study(spec: Path, raw: dict, runs_dir: str | None, progress_fields: list[str]) -> Study:
    _table("", raw, ("study", "train", "runs", "eval", "sweep", "figure", "table", "loss_figure"))
    head = _table("study", raw.get("study", {}), ("title", "out", "runs_dir"))
    title = _str("study.title", head.get("title", spec.stem))
    folder = spec.parent / _str("study.out", head.get("out", spec.stem))
    runs = Path(runs_dir or _str("study.runs_dir", head.get("runs_dir", f"runs/studies/{spec.stem}")))
    groups = _groups(raw.get("train", {}), raw.get("runs"))
    names = [g.name for g in groups]
    evaluation = _evaluation(raw.get("eval"))
    sweep = _sweep(raw.get("sweep"))
    metrics = [f for f in progress_fields if f not in ("iteration", "timesteps", "episodes", "policy_hash")]
    figures, tables, loss_figures, files = [], [], [], set()
    for kind, entries in (("figure", raw.get("figure", [])), ("table", raw.get("table", [])),
                          ("loss_figure", raw.get("loss_figure", []))):
        if not isinstance(entries, list):
            raise SpecError(kind, f"must be [[{kind}]] tables")
        for i, t in enumerate(entries):
            where = f"{kind}[{i}]"
            keys = {"figure": ("name", "title", "groups", "metrics", "idm"),
                    "table": ("name", "title", "groups", "scenarios", "training"),
                    "loss_figure": ("name", "title", "groups")}[kind]
            _table(where, t, keys)
            name = _str(f"{where}.name", t.get("name"), FILE_NAME)
            # a loss figure writes a figure and a table of its name
            made = {"figure": ("figure",), "table": ("table",), "loss_figure": ("figure", "table")}[kind]
            if any((m, name) in files for m in made):
                raise SpecError(f"{where}.name", f"a second figure or table named {name!r}")
            files.update((m, name) for m in made)
            title_t = _str(f"{where}.title", t.get("title", name))
            in_groups = _names(f"{where}.groups", t.get("groups", names), names)
            if kind == "loss_figure":
                if sweep is None:
                    raise SpecError(where, "a loss figure needs the loss sweep: give [sweep]")
                labels = [g.label for g in groups if g.name in in_groups]
                if len(set(labels)) != len(labels):
                    raise SpecError(f"{where}.groups", f"two of its groups have one label: {labels}")
                loss_figures.append(LossFigure(name, title_t, in_groups))
            elif kind == "figure":
                ms = _names(f"{where}.metrics", t.get("metrics", list(DEFAULT_METRICS)), metrics)
                idm = t.get("idm", True)
                if not isinstance(idm, bool):
                    raise SpecError(f"{where}.idm", f"must be true or false, got {idm!r}")
                figures.append(Figure(name, title_t, in_groups, ms, idm))
            else:
                if evaluation is None:
                    raise SpecError(where, "a table needs the held-out evaluation: give [eval]")
                scen = _names(f"{where}.scenarios", t.get("scenarios", list(evaluation.scenarios)),
                              list(evaluation.scenarios))
                training = _names(f"{where}.training", t.get("training", list(DEFAULT_METRICS)), metrics)
                tables.append(Table(name, title_t, in_groups, scen, training))
    return Study(spec, title, folder, runs, tuple(groups), evaluation, tuple(figures), tuple(tables), sweep,
                 tuple(loss_figures))


# -- the study folder: what is logged -------------------------------------------------------------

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


# -- tasks ------------------------------------------------------------------------------------------

# What a run folder needs to continue where a logged run stopped (`avfleet train --resume`).
RESUME_FILES = ("progress.csv", "config.json", "trainer_state.pt")


def train_task(study: Study, group: Group, seed: int, runs_dir: Path) -> dict:
    """A run's training. Where its run folder has no trainer state (a fresh checkout, another node)
    but the study folder logged one, the task carries the logged state, so that the run continues
    from it instead of starting again."""
    name = f"{group.name}_s{seed}"
    logged = study.folder / "logs" / name
    resumable = not (runs_dir / name / "trainer_state.pt").exists() and (logged / "trainer_state.pt").exists()
    return {"kind": "train", "name": name, "run_dir": str(runs_dir / name), "budget": group.budget,
            "argv": group.train_argv(seed), "threads": group.options.get("threads", _ppo_default("threads")),
            "cpus": max(1, group.options.get("workers", _ppo_default("workers"))),
            "inputs": {rel: (logged / rel).read_bytes() for rel in RESUME_FILES} if resumable else {}}


def _policy_inputs(study: Study, run: str) -> dict[str, bytes]:
    """A finished run's final policy from the study folder, as a task's input files."""
    policy = study.folder / "logs" / run / "policy"
    return {f"policy/{p.name}": p.read_bytes() for p in sorted(policy.iterdir()) if p.is_file()}


def eval_task(study: Study, run: str) -> list[dict]:
    """The evaluations of a finished run's final policy (taken from the study folder) on every scenario."""
    inputs = _policy_inputs(study, run)
    return [{"kind": "eval", "name": f"{run} on {scen}", "cpus": 1, "inputs": inputs,
             "argv": ["eval", *study.evaluation.scenario_argv(scen), "--policy", "{tmp}/policy",
                      "--json", "{tmp}/eval.json", "--no-progress"],
             "outputs": {str(eval_path(study, scen, run).relative_to(study.folder)): "{tmp}/eval.json"}}
            for scen in study.evaluation.scenarios]


def sweep_task(study: Study, run: str) -> dict:
    """The loss sweep of a finished run's final policy; through ROS its fleet gets a namespace of its
    own, so that sweeps running at once on one host and domain do not hear each other."""
    namespace = "study_" + re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9]", "_", run)).strip("_")
    ros = study.sweep.via == "ros"
    # a lockstep fleet that a busy machine slows past its gather timeout decides without a neighbour
    # and gives other figures, so locally a ROS sweep runs alone
    return {"kind": "sweep", "name": f"{run} loss sweep", "cpus": 2 if ros else 1, "alone": ros,
            "inputs": _policy_inputs(study, run),
            "argv": ["sweep-loss", *study.sweep.argv(), "--policy", "{tmp}/policy", "--out", "{tmp}/sweep",
                     "--json", "{tmp}/sweep.json", *(["--namespace", namespace] if ros else [])],
            "outputs": {str(sweep_path(study, run).relative_to(study.folder)): "{tmp}/sweep.json"}}


def followups_per_run(study: Study) -> int:
    """The tasks each finished training is followed by: its evaluations and its loss sweep."""
    return (len(study.evaluation.scenarios) if study.evaluation else 0) + (1 if study.sweep else 0)


def pending_followups(study: Study, run: str) -> list[dict]:
    """The evaluations and the sweep of a finished run that the study folder does not hold for its
    current policy."""
    have = logged_run(study, run)["policy_hash"]
    todo = []
    if study.evaluation is not None:
        todo += [t for scen, t in zip(study.evaluation.scenarios, eval_task(study, run))
                 if not eval_current(study, eval_path(study, scen, run), have, scenario=scen)]
    if study.sweep is not None and sweep_current(study, run, have) is None:
        todo.append(sweep_task(study, run))
    return todo


def idm_task(study: Study, traffic: HeldOutTraffic, scenario: str, path: Path, name: str) -> dict:
    """IDM's baseline on ``traffic``'s seeds, written to ``path`` in the study folder: the held-out
    evaluation's, or the sweep's (its level in the loss figures: IDM does not communicate)."""
    return {"kind": "idm", "name": name, "cpus": 1, "inputs": {},
            "argv": ["baseline", *traffic.scenario_argv(scenario), "--json", "{tmp}/idm.json", "--no-progress"],
            "outputs": {str(path.relative_to(study.folder)): "{tmp}/idm.json"}}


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


def _avfleet() -> list[str]:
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
            rc = _run(_avfleet() + [a.replace("{tmp}", tmp) for a in task["argv"]], out, dict(os.environ))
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
        argv = _avfleet() + ["train", *task["argv"], "--out", str(run_dir), "--no-progress",
                             *(["--resume"] if resume else [])]
        shown = argv[argv.index("train"):]
        env = dict(os.environ, OMP_NUM_THREADS=str(task["threads"]))  # as scripts/train_queue.sh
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
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        try:
            import ray
        except ImportError:
            raise CommandError("--ray-address needs Ray: pip install ray (requirements.txt pins the version)") from None
        self.ray = ray
        try:
            ray.init(address=address, logging_level="WARNING", log_to_driver=False)
        except (ConnectionError, ValueError, RuntimeError) as e:
            raise CommandError(f"--ray-address {address}: {e}") from None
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


def plan(study: Study, runs_dir: Path) -> tuple[list[dict], list[str], int]:
    """The tasks to start now (trainings and the evaluations that need no training), the runs whose
    evaluations follow their training, and how many tasks that makes in all."""
    trains, later, follow = [], [], []
    for group, seed in study.runs():
        run = f"{group.name}_s{seed}"
        if finished_hash(study, group, run) is None:
            trains.append(train_task(study, group, seed, runs_dir))
            later.append(run)
        else:
            follow += pending_followups(study, run)
    ev, sw = study.evaluation, study.sweep
    idms = [] if ev is None else [idm_task(study, ev, s, eval_path(study, s, "idm"), f"IDM on {s}")
                                  for s in ev.scenarios
                                  if not eval_current(study, eval_path(study, s, "idm"), None, scenario=s)]
    if sw is not None and not eval_current(study, sweep_path(study, "idm"), None, sw):
        idms.append(idm_task(study, sw, sw.scenario, sweep_path(study, "idm"),
                             f"IDM on {sw.scenario}, the sweep's seeds"))
    per_run = followups_per_run(study)
    later = later if per_run else []
    total = len(trains) + len(idms) + len(follow) + len(later) * per_run
    return idms + follow + trains, later, total


def run_tasks(study: Study, executor, runs_dir: Path, progress: bool) -> list[dict]:
    """Run the study's tasks to the end; each finished task's files go into the study folder at once
    (so a kill loses at most the tasks in flight)."""
    from tqdm import tqdm

    queue, follow, total = plan(study, runs_dir)
    results = []
    bar = tqdm(total=total, unit="task", desc=f"study {study.spec.stem}", disable=not progress, dynamic_ncols=True)
    try:
        while queue or executor.running:
            while queue and executor.has_room(queue[0]):
                executor.submit(queue.pop(0))
            for res in executor.wait(POLL_S):
                results.append(res)
                write_files(study.folder, res.pop("files"))
                bar.update(1)
                if res["state"] == "failed":
                    bar.write(f"FAILED: {res['name']}\n{res['tail']}")
                if res["kind"] == "train" and res["name"] in follow:
                    todo = [] if res["state"] == "failed" else pending_followups(study, res["name"])
                    queue[:0] = todo  # its evaluations go first, so that results arrive run by run
                    bar.total -= followups_per_run(study) - len(todo)
            bar.set_postfix_str(_running_view(executor, runs_dir), refresh=True)
    except KeyboardInterrupt:
        bar.write("interrupted: stopping the running tasks (each training keeps its last finished iteration)")
        executor.interrupt()
        raise
    finally:
        bar.close()
    executor.close()
    return results


def _running_view(executor, runs_dir: Path) -> str:
    """The running tasks; a training with its steps so far where its folder can be read from here."""
    parts = []
    for task in executor.running.values():
        if task["kind"] == "train":
            parts.append(f"{task['name']} {reached(Path(task['run_dir']) / 'progress.csv')}/{task['budget']}")
        else:
            parts.append(task["name"])
    return ", ".join(parts)


# -- figures and tables, from the study folder alone ----------------------------------------------

def group_logs(study: Study, group: Group) -> dict[int, list[dict]]:
    """seed -> progress rows of the group's finished runs that the study folder holds."""
    out = {}
    for seed in sorted(group.seeds):
        rows = read_progress(study.folder / "logs" / f"{group.name}_s{seed}" / "progress.csv")
        if rows and finished_hash(study, group, f"{group.name}_s{seed}"):
            out[seed] = rows
    return out


def curve(runs: dict[int, list[dict]], metric: str) -> tuple[list[float], list[float], list[float], list[int]]:
    """Seeds aligned on the iteration: mean steps, the mean and its 95% CI half-width over the seeds
    that reached it, and how many did."""
    from fleet_contract.report import mean_ci95

    steps, mean, ci, n = [], [], [], []
    for i in range(max(len(r) for r in runs.values())):
        rows = [r[i] for r in runs.values() if i < len(r)]
        m, c = mean_ci95([float(r[metric]) for r in rows])
        steps.append(sum(int(r["timesteps"]) for r in rows) / len(rows))
        mean.append(m)
        ci.append(0.0 if math.isnan(c) else c)
        n.append(len(rows))
    return steps, mean, ci, n


def render_figure(study: Study, fig: Figure) -> bytes | None:
    """The learning-curve figure as PNG bytes (None: no finished run of its groups yet). The same
    logs give the same bytes: a fixed backend, size and resolution and no software stamp."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    logs = {g: group_logs(study, study.group(g)) for g in fig.groups}
    if not any(logs.values()):
        return None
    fig_, axes = plt.subplots(1, len(fig.metrics), figsize=(5.5 * len(fig.metrics), 4.2), squeeze=False)
    for ax, metric in zip(axes[0], fig.metrics):
        for name in fig.groups:
            runs = logs[name]
            if not runs:
                continue
            steps, mean, ci, _ = curve(runs, metric)
            g = study.group(name)
            seeds = f"{len(runs)} seed{'s' if len(runs) > 1 else ''}"
            line, = ax.plot(steps, mean, marker="o", markersize=3, label=f"{g.label} ({seeds})")
            ax.fill_between(steps, [m - c for m, c in zip(mean, ci)], [m + c for m, c in zip(mean, ci)],
                            color=line.get_color(), alpha=0.2, linewidth=0)
        if fig.idm and metric in IDM_METRICS and study.evaluation is not None:
            for scen in sorted({study.group(g).scenario for g in fig.groups}):
                idm = read_json(eval_path(study, scen, "idm"))
                if idm is not None:
                    ax.axhline(idm[metric], color="grey", ls="--", lw=1,
                               label=f"IDM on {scen}, held-out seeds {study.evaluation.seed}-"
                                     f"{study.evaluation.seeds[-1]}")
        ax.set_xlabel("training steps")
        ax.set_ylabel(f"{METRIC_LABELS.get(metric, metric)}, training episodes")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig_.suptitle(f"{fig.title}: mean and 95% CI over training seeds")
    fig_.tight_layout()
    buf = io.BytesIO()
    fig_.savefig(buf, format="png", dpi=100, metadata={"Software": None})
    plt.close(fig_)
    return buf.getvalue()


def _fmt(v: float, digits: int) -> str:
    return "n/a" if v is None or math.isnan(v) else f"{v:.{digits}f}"


def _digits(k: str) -> int:
    return 0 if k in ("outflow_veh_per_hour", "insertion_backlog") else 1 if "return" in k else 2


def _eval_reward_note(study: Study, table: Table) -> str:
    """Which reward the held-out returns are in: the evaluated scenario's, whatever a run trained on."""
    rewards = sorted({(read_json(eval_path(study, s, "idm")) or {}).get("config", {}).get("reward") or "?"
                      for s in table.scenarios})
    return (f" The held-out return is under the evaluated scenario's reward ({', '.join(rewards)}) for every "
            "policy, whatever it was trained with; the training returns are each run's own reward.")


def _variants_note(ev: Evaluation, table: Table) -> str:
    """What the table's variants are: each a named scenario with some fields set."""
    used = [s for s in table.scenarios if s in ev.variants]
    return "".join(f" `{s}` is {ev.variants[s][0]} with "
                   + ", ".join(f"{k} = {json.dumps(v)}" for k, v in ev.variants[s][1].items()) + "."
                   for s in used)


def render_table(study: Study, table: Table) -> str:
    """The markdown table: the held-out evaluation of every group against IDM, the training
    measures, and every pair of groups by Welch's t and Mann-Whitney U over the training seeds."""
    from avfleet.compare import HEADERS, MEASURES
    from fleet_contract.report import RATIO_KEYS, mean_ci95, two_sample_tests

    ev = study.evaluation
    groups = [study.group(g) for g in table.groups]
    budgets = sorted({g.budget for g in groups})
    lines = [f"# {table.title}", "",
             f"Generated by `avfleet study {study.spec.name}` from the logs in `{study.folder.name}/logs` and "
             f"`{study.folder.name}/evals`. Budget {', '.join(f'{b:,}' for b in budgets)} steps per run; "
             f"held-out traffic seeds {ev.seed}-{ev.seeds[-1]} ({ev.episodes} episodes"
             + (f", horizon {ev.horizon}" if ev.horizon else "") + "), deterministic policies. Mean ± 95% CI "
             "over training seeds (each the mean of its episodes); in brackets the ratio to IDM on the same "
             "seeds. Only finished runs count: `seeds` says how many of each group's there are."
             + _eval_reward_note(study, table) + _variants_note(ev, table), "",
             "| group | evaluated on | seeds | " + " | ".join(HEADERS[k] for k in MEASURES) + " | collisions |",
             "|---|---|---|" + "---|" * len(MEASURES) + "---|"]
    values: dict[tuple[str, str], dict[str, list[float]]] = {}
    for scen in table.scenarios:
        idm = read_json(eval_path(study, scen, "idm"))
        if idm is not None:
            lines.append(f"| IDM | {scen} | - | " + " | ".join(_fmt(idm[k], _digits(k)) for k in MEASURES)
                         + f" | {idm['collisions']} |")
        for g in groups:
            rows = []
            for name in g.run_names():
                have = finished_hash(study, g, name)
                res = read_json(eval_path(study, scen, name))
                if have is not None and res is not None and res.get("policy_hash") == have:
                    rows.append(res)
            if not rows:
                lines.append(f"| {g.label} | {scen} | 0 |" + " |" * len(MEASURES) + " |")
                continue
            values[(g.name, scen)] = {k: [r[k] for r in rows] for k in MEASURES}
            cells = []
            for k in MEASURES:
                m, c = mean_ci95(values[(g.name, scen)][k])
                text = _fmt(m, _digits(k)) + ("" if len(rows) < 2 else f" ± {_fmt(c, _digits(k))}")
                if k in RATIO_KEYS and idm is not None:
                    text += f" ({m / idm[k]:.2f}x)" if idm[k] else " (n/a)"
                cells.append(text)
            lines.append(f"| {g.label} | {scen} | {len(rows)} | " + " | ".join(cells)
                         + f" | {sum(r['collisions'] for r in rows)} |")
    training: dict[str, dict[str, list[float]]] = {}
    lines += ["", "Training: each run's mean over all its iterations (the area under its learning curve, per "
              "iteration: how fast it learned) and over its last tenth of iterations (where it ended), in the "
              "training episodes; mean ± 95% CI over the seeds, and the seeds' standard deviation.", "",
              "| group | seeds | steps | " + " | ".join(f"{METRIC_LABELS.get(k, k)}: {s}" for k in table.training
                                                       for s in ("whole run", "last tenth")) + " |",
              "|---|---|---|" + "---|" * (2 * len(table.training))]
    for g in groups:
        runs = group_logs(study, g)
        if not runs:
            lines.append(f"| {g.label} | 0 | |" + " |" * (2 * len(table.training)))
            continue
        cells = []
        for k in table.training:
            for stat in ("whole run", "last tenth"):
                per_seed = []
                for r in runs.values():
                    part = r if stat == "whole run" else r[-max(1, len(r) // 10):]
                    per_seed.append(sum(float(x[k]) for x in part) / len(part))
                training.setdefault(g.name, {})[f"{k}:{stat}"] = per_seed
                m, c = mean_ci95(per_seed)
                sd = (sum((v - m) ** 2 for v in per_seed) / (len(per_seed) - 1)) ** 0.5 if len(per_seed) > 1 else 0.0
                d = _digits(k)
                cells.append(_fmt(m, d) + ("" if len(per_seed) < 2 else f" ± {_fmt(c, d)} (sd {_fmt(sd, d)})"))
        steps = sorted({int(r[-1]["timesteps"]) for r in runs.values()})
        span = f"{steps[0]:,}" + (f"-{steps[-1]:,}" if len(steps) > 1 else "")
        lines.append(f"| {g.label} | {len(runs)} | {span} | " + " | ".join(cells) + " |")
    tests = []
    for a, b in itertools.combinations(groups, 2):
        for scen in table.scenarios:
            va, vb = values.get((a.name, scen)), values.get((b.name, scen))
            for k in MEASURES:
                if va and vb and len(va[k]) > 1 and len(vb[k]) > 1:
                    t, pw, pu = two_sample_tests(va[k], vb[k])
                    tests.append(f"| {a.label} | {b.label} | held out on {scen} | {HEADERS[k]} | {len(va[k])} vs "
                                 f"{len(vb[k])} | {t:.2f} | {pw:.3f} | {pu:.3f} |")
        ta, tb = training.get(a.name), training.get(b.name)
        for key in (ta or {}):
            if tb and len(ta[key]) > 1 and len(tb[key]) > 1:
                k, stat = key.split(":")
                t, pw, pu = two_sample_tests(ta[key], tb[key])
                tests.append(f"| {a.label} | {b.label} | training, {stat} | {METRIC_LABELS.get(k, k)} | "
                             f"{len(ta[key])} vs {len(tb[key])} | {t:.2f} | {pw:.3f} | {pu:.3f} |")
    lines += ["", "Every pair of groups, over their training seeds (Welch's t and the Mann-Whitney U test, "
              "two-sided, uncorrected for the several tests; t > 0: the first group's mean is higher; with 3 "
              "seeds against 3 the smallest possible Mann-Whitney p is 0.100):", ""]
    if tests:
        lines += ["| A | B | where | measure | seeds | t | Welch p | Mann-Whitney p |",
                  "|---|---|---|---|---|---|---|---|", *tests]
    else:
        lines.append("(no pair of groups has two finished seeds each yet)")
    return "\n".join(lines) + "\n"


def render_loss_figure(study: Study, lf: LossFigure) -> tuple[bytes, str] | None:
    """The loss figure (PNG bytes) and its table (Markdown) from the study folder's sweeps of the
    groups' finished runs (None: no run of its groups has a current sweep yet)."""
    from avfleet import loss_figure

    lines, per_seed = {}, {}
    for name in lf.groups:
        g = study.group(name)
        found = {run: res for run in g.run_names()
                 if (res := sweep_current(study, run, finished_hash(study, g, run))) is not None}
        if found:
            lines[g.label], per_seed[g.label] = loss_figure.combine(found)
    if not lines:
        return None
    sw = study.sweep
    idm = read_json(sweep_path(study, "idm")) if eval_current(study, sweep_path(study, "idm"), None, sw) else None
    found_tests = loss_figure.tests(per_seed)
    text = [f"# {lf.title}", "",
            f"Generated by `avfleet study {study.spec.name}` from the logs in `{study.folder.name}/logs` and the "
            f"sweeps in `{study.folder.name}/sweeps`: each finished run's final policy swept by `avfleet "
            f"sweep-loss {' '.join(sw.argv())}` ({sw.model} loss, via {sw.via}; traffic seeds {sw.seed}-"
            f"{sw.seeds[-1]}, the same at every rate). Mean ± 95% CI over training seeds (each the mean of its "
            "episodes); in brackets the ratio to IDM on the same seeds. Only finished runs count: `seeds` "
            "says how many of each group's there are.", "",
            *loss_figure.markdown(lines, found_tests, idm, "group")]
    png = loss_figure.render_png(lines, idm, f"{lf.title}: mean and 95% CI over training seeds", "group")
    return png, "\n".join(text) + "\n"


def regenerate(study: Study) -> dict[str, list[str]]:
    """Every figure and table of the study from its folder; returns what was written, unchanged or
    left out (no finished run yet)."""
    out = {"written": [], "unchanged": [], "empty": []}
    for fig in study.figures:
        path = study.folder / "figures" / f"{fig.name}.png"
        data = render_figure(study, fig)
        if data is None:
            out["empty"].append(str(path))
        else:
            out["written" if write_if_changed(path, data) else "unchanged"].append(str(path))
    for table in study.tables:
        path = study.folder / "tables" / f"{table.name}.md"
        changed = write_if_changed(path, render_table(study, table).encode())
        out["written" if changed else "unchanged"].append(str(path))
    for lf in study.loss_figures:
        paths = (study.folder / "figures" / f"{lf.name}.png", study.folder / "tables" / f"{lf.name}.md")
        made = render_loss_figure(study, lf)
        if made is None:
            out["empty"] += [str(p) for p in paths]
            continue
        for path, data in zip(paths, (made[0], made[1].encode())):
            out["written" if write_if_changed(path, data) else "unchanged"].append(str(path))
    return out


# -- the command ------------------------------------------------------------------------------------

def summary(study: Study, runs_dir: Path, results: list[dict], made: dict) -> dict:
    states = {r["name"]: r for r in results}
    runs = []
    for group, seed in study.runs():
        name = f"{group.name}_s{seed}"
        have = logged_run(study, name)
        res = states.get(name)
        state = res["state"] if res else ("done" if have["policy_hash"] and have["steps"] >= group.budget
                                          else "not started")
        steps = have["steps"] if have["policy_hash"] else reached(runs_dir / name / "progress.csv")
        runs.append({"run": name, "group": group.name, "seed": seed, "budget": group.budget, "steps": steps,
                     "state": state, "policy_hash": have["policy_hash"]})
    failed = [{"task": r["name"], "output": r["tail"]} for r in results if r["state"] == "failed"]
    evals = [r["name"] for r in results if r["kind"] in ("eval", "idm", "sweep") and r["state"] == "done"]
    return {"spec": str(study.spec), "folder": str(study.folder), "runs_dir": str(runs_dir), "runs": runs,
            "tasks_run": len(results), "evaluated": evals, "failed": failed, **made}


def cmd_study(args: argparse.Namespace) -> int:
    from fleet_contract import report

    json_out = fleet_options.json_path(args.json)
    study = load_spec(args.spec, args.runs_dir)
    runs_dir = study.runs_dir.absolute()
    results: list[dict] = []
    if not args.figures_only:
        study.folder.mkdir(parents=True, exist_ok=True)
        executor = RayExecutor(args.ray_address) if args.ray_address else LocalExecutor(args.workers)
        previous = signal.signal(signal.SIGTERM, _interrupt)  # `kill PID` stops the study as Ctrl-C does
        # A shell's background job starts with SIGINT ignored, and its children would inherit that:
        # the trainings must take the SIGINT an interrupt forwards to them
        signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            results = run_tasks(study, executor, runs_dir, not args.no_progress)
        finally:
            signal.signal(signal.SIGTERM, previous)
    made = regenerate(study)
    out = summary(study, runs_dir, results, made)
    print(f"study {study.spec}: {len(study.groups)} groups, {len(out['runs'])} runs; folder {study.folder}, "
          f"run folders {runs_dir}")
    print(report.format_table(["run", "steps", "budget", "state", "policy"],
                              [(r["run"], r["steps"], r["budget"], r["state"], r["policy_hash"] or "-")
                               for r in out["runs"]]))
    if not args.figures_only:
        print(f"tasks run: {out['tasks_run']} ({len(out['evaluated'])} evaluations), failed: {len(out['failed'])}")
    for f in out["failed"]:
        print(f"FAILED {f['task']}:\n{f['output']}")
    for what in ("written", "unchanged", "empty"):
        if made[what]:
            print(f"{what if what != 'empty' else 'no finished run yet'}: {', '.join(made[what])}")
    if json_out:
        report.write_json(json_out, out)
    return 1 if out["failed"] else 0


def _interrupt(signum, frame):
    raise KeyboardInterrupt
