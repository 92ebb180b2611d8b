"""A study's spec (a TOML file: docs/RESULTS.md, "Studies"), parsed and checked field by field: the
groups of training runs (any `avfleet train` option, one run per seed), the held-out evaluation, the
loss sweep, and the figures and tables to make. A bad field is a SpecError that names it."""

from __future__ import annotations

import dataclasses
import itertools
import json
import re
import tomllib
import types
import typing
from pathlib import Path

from fleet_launch.commandline import CommandError

# The learning curves of the paper's figure 1b and the default training measures of a table.
DEFAULT_METRICS = ("episode_return_mean", "outflow_veh_per_hour", "system_mean_speed")
# `avfleet train` options a spec may not set: the study decides them per run.
STUDY_OWNED = ("out", "resume", "progress", "seed")
# What the study adds to the training options: per-group keys and scenario overrides.
GROUP_KEYS = ("name", "label", "seeds")
SCENARIO_KEYS = ("horizon", "set")
# A run is <group>_s<seed>, as `avfleet compare --runs` reads folders.
GROUP_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
FILE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
METRIC_LABELS = {"episode_return_mean": "return", "outflow_veh_per_hour": "outflow (veh/h)",
                 "system_mean_speed": "system mean speed (m/s)", "mean_speed": "mean speed (m/s)",
                 "insertion_backlog": "backlog (veh)", "mean_waiting": "vehicles waiting",
                 "mean_delay_s": "delay (s)", "collisions": "collisions"}
# The training measures that IDM's held-out evaluation also has (return depends on the reward).
IDM_METRICS = ("outflow_veh_per_hour", "system_mean_speed", "insertion_backlog", "mean_waiting", "mean_delay_s",
               "mean_speed")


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
        return self.options.get("scenario", ppo_default("scenario"))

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
class TimeTo:
    """The wall-clock time each run took to reach each of ``levels`` of ``measure`` (its mean over
    the last ``smooth`` iterations), finished runs or not (experiments.time_to_quality)."""
    name: str
    title: str
    groups: tuple[str, ...]
    measure: str
    levels: tuple[float, ...]
    smooth: int


@dataclasses.dataclass(frozen=True)
class Headroom:
    """`avfleet headroom` on held-out seeds (experiments.headroom), written to the table ``name``; its
    centralised row is the final policy of group ``upper_bound`` (its first seed, a global-view
    policy) once that run is trained, "not yet trained" before."""
    name: str
    seed: int
    episodes: int
    upper_bound: str | None

    @property
    def seeds(self) -> list[int]:
        return list(range(self.seed, self.seed + self.episodes))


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
    time_tos: tuple[TimeTo, ...] = ()
    headroom: Headroom | None = None

    def group(self, name: str) -> Group:
        return next(g for g in self.groups if g.name == name)

    def upper_bound_run(self) -> str | None:
        """The run whose final policy fills the headroom's centralised row (its group's first seed)."""
        hr = self.headroom
        if hr is None or hr.upper_bound is None:
            return None
        return f"{hr.upper_bound}_s{self.group(hr.upper_bound).seeds[0]}"

    def runs(self) -> list[tuple[Group, int]]:
        """Every run: the [[runs]] tables in their order, each seed by seed (so that an unfinished
        study has the same seeds of every group of a table)."""
        order = {g.name: i for i, g in enumerate(self.groups)}
        runs = [(g, s) for g in self.groups for s in g.seeds]
        return sorted(runs, key=lambda r: (r[0].table, r[1], order[r[0].name]))


def _ppo_fields() -> dict[str, dataclasses.Field]:
    from training.config import PPOConfig

    return {f.name: f for f in dataclasses.fields(PPOConfig) if f.metadata.get("cli", True)}


def ppo_default(name: str):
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
            fmt = {**{k: ppo_default(k) for k in options}, **opts,
                   "C": 2 * opts.get("max_rel_pos", ppo_default("max_rel_pos")) + 1}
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
                env = EnvSpec(opts.get("scenario", ppo_default("scenario")), overrides)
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


def _headroom(hr, groups: list[Group]) -> Headroom | None:
    if hr is None:
        return None
    from training.config import TRAIN_SEED_BASE

    _table("headroom", hr, ("name", "seed", "episodes", "upper_bound"))
    name = _str("headroom.name", hr.get("name", "headroom"), FILE_NAME)
    episodes = _int("headroom.episodes", hr.get("episodes", 10), 1)
    seed = _int("headroom.seed", hr.get("seed", 5000), 0, TRAIN_SEED_BASE - episodes)  # below every training seed
    upper = hr.get("upper_bound")
    if upper is not None:
        (upper,) = _names("headroom.upper_bound", [upper], [g.name for g in groups])
        group = next(g for g in groups if g.name == upper)
        if group.options.get("view", ppo_default("view")) != "global":
            raise SpecError("headroom.upper_bound", f"group {upper!r} is not a global-view policy: the centralised "
                                                    'upper bound trains with view = "global"')
    return Headroom(name, seed, episodes, upper)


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
    _table("", raw, ("study", "train", "runs", "eval", "sweep", "figure", "table", "loss_figure", "time_to",
                     "headroom"))
    head = _table("study", raw.get("study", {}), ("title", "out", "runs_dir"))
    title = _str("study.title", head.get("title", spec.stem))
    folder = spec.parent / _str("study.out", head.get("out", spec.stem))
    runs = Path(runs_dir or _str("study.runs_dir", head.get("runs_dir", f"runs/studies/{spec.stem}")))
    groups = _groups(raw.get("train", {}), raw.get("runs"))
    names = [g.name for g in groups]
    evaluation = _evaluation(raw.get("eval"))
    sweep = _sweep(raw.get("sweep"))
    headroom = _headroom(raw.get("headroom"), groups)
    metrics = [f for f in progress_fields if f not in ("iteration", "timesteps", "episodes", "policy_hash")]
    figures, tables, loss_figures, time_tos = [], [], [], []
    files = set() if headroom is None else {("table", headroom.name)}
    for kind, entries in (("figure", raw.get("figure", [])), ("table", raw.get("table", [])),
                          ("loss_figure", raw.get("loss_figure", [])), ("time_to", raw.get("time_to", []))):
        if not isinstance(entries, list):
            raise SpecError(kind, f"must be [[{kind}]] tables")
        for i, t in enumerate(entries):
            where = f"{kind}[{i}]"
            keys = {"figure": ("name", "title", "groups", "metrics", "idm"),
                    "table": ("name", "title", "groups", "scenarios", "training"),
                    "loss_figure": ("name", "title", "groups"),
                    "time_to": ("name", "title", "groups", "measure", "levels", "smooth")}[kind]
            _table(where, t, keys)
            name = _str(f"{where}.name", t.get("name"), FILE_NAME)
            # a loss figure and a time-to table write a figure and a table of their name
            made = {"figure": ("figure",), "table": ("table",)}.get(kind, ("figure", "table"))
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
            elif kind == "time_to":
                measure = _str(f"{where}.measure", t.get("measure", "system_mean_speed"))
                if measure not in metrics:
                    raise SpecError(f"{where}.measure", f"unknown {measure!r} (known: {', '.join(metrics)})")
                levels = t.get("levels")
                if (not isinstance(levels, list) or not levels
                        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in levels)):
                    raise SpecError(f"{where}.levels", f"must be a list of numbers, got {levels!r}")
                smooth = _int(f"{where}.smooth", t.get("smooth", 10), 1)
                time_tos.append(TimeTo(name, title_t, in_groups, measure, tuple(float(v) for v in levels), smooth))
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
                 tuple(loss_figures), tuple(time_tos), headroom)
