"""Experiment files: a TOML description of a set of runs, validated on load.

:func:`load_experiment` (a file) and :func:`parse_experiment` (its parsed table) give an
:class:`Experiment`: its ``[defaults]``, every ``[[grid]]`` table expanded as a product
(:func:`expand_grid`) into named :class:`Run` s (:func:`run_name`: ``<env>__<algo>`` plus the
grid's varying keys and tag), and the ``[report]`` table (:class:`ReportSpec`). Every run's
settings are ``task_defaults(env)`` <- ``[report] window`` <- ``[defaults]`` <- the grid point,
validated through :func:`rmjax.train.config.resolve_config`. The format: docs/experiments.md,
"File format" (and "Module notes: experiment", the annotated example).
"""

from __future__ import annotations

import dataclasses
import itertools
import pathlib
import re
import tomllib
from typing import Annotated, Any

import pydantic

from rmjax.errors import UserError, did_you_mean
from rmjax.train.config import (TrainConfig, check_learner_table, config_keys,
                                learner_tables, merge, resolve_config)
from rmjax.train.defaults import default_algo, default_learner, task_defaults

GRID_META_KEYS = ("tag",)
# The report's metric under normalise = "best" (rmjax.report.markdown.add_best_normalized).
BEST_NORMALIZED_METRIC = "normalized_by_best_reward_per_step"
NORMALISE = ("none", "best")
# Steps to threshold without [report] threshold, for a metric normalised against the optimum
# (or the best run): 0.9 of it.
DEFAULT_NORMALIZED_THRESHOLD = 0.9
Episodes = Annotated[int, pydantic.Field(ge=1)]
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


def is_normalized(metric: str) -> bool:
    """A metric normalised against an optimum or the best run (1 = as good as that)."""
    return metric.startswith("normalized_")


class ReportSpec(pydantic.BaseModel):
    """The ``[report]`` table."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    metric: str | dict[str, str] = pydantic.Field(
        "auto", description="metric column for curves/report; 'auto': the task's own (its "
        "registry entry: normalised for office, reward_per_step otherwise)")
    threshold: float | dict[str, float] | None = pydantic.Field(
        None, description="'steps to reach threshold' (a number or a table env -> number); "
        f"default: {DEFAULT_NORMALIZED_THRESHOLD:g} for a normalised metric (normalized_*), "
        "none otherwise")
    bootstrap_reps: int = pydantic.Field(2000, ge=10, description="bootstrap resamples (IQM CIs)")
    swimmer_path: bool = pydantic.Field(True, description="roll out a trained swimmer policy")
    events: list[str] = pydantic.Field(
        default_factory=list, description="event columns (cumulative counts, e.g. Doom's frags "
        "and deaths) to report per episode, over the last interval and the whole run")
    window: Episodes | dict[str, Episodes] | None = pydantic.Field(
        None, description="episodes each point of the training curves averages (a number or a "
        "table env -> number): every run's stats_window; default: the runs' own (task "
        "defaults)")
    normalise: str = pydantic.Field(
        "none", description="'best': each task's reward per step divided by the best reward "
        "per step of any episode of any run of the experiment on that task (the original's "
        "water export); 'none': as the metric says")
    baseline: str | None = pydantic.Field(
        None, description="label of the run (as the report's tables name it, e.g. "
        "'cpb__plain', or the full run name) that the probability of improvement compares "
        "every other run of a task with; default: the task's CPB run, or its plainest one "
        "when several runs use CPB")
    reference: str | dict[str, str] | None = pydantic.Field(
        None, description="published results drawn beside ours (rmjax.report.reference): "
        "'original', 'original:<domain>', a directory of the same format, or a table env -> "
        "one of these")
    reference_steps: list[pydantic.PositiveInt] | None = pydantic.Field(
        None, description="step counts of the reference's per-seed table (default: all the "
        "per-seed data has, up to our runs' length)")

    @pydantic.field_validator("reference")
    @classmethod
    def _check_reference(cls, value):
        if value is not None:
            from rmjax.report.reference import check_setting

            check_setting(value)
        return value

    @pydantic.field_validator("window", mode="before")
    @classmethod
    def _window_episodes(cls, v):
        def ok(x):
            return isinstance(x, int) and not isinstance(x, bool) and x >= 1

        if isinstance(v, dict):
            for env, x in v.items():
                if not ok(x):
                    raise ValueError(f"{env}: must be a whole number of episodes >= 1, got {x!r}")
        elif v is not None and not ok(v):
            raise ValueError("must be a whole number of episodes >= 1 or a table env -> "
                             "number")
        return v

    @pydantic.field_validator("normalise")
    @classmethod
    def _normalise_choice(cls, v, info: pydantic.ValidationInfo):
        if v not in NORMALISE:
            raise ValueError(f"must be one of {', '.join(repr(c) for c in NORMALISE)}")
        metric = info.data.get("metric", "auto")
        metrics = metric.values() if isinstance(metric, dict) else [metric]
        bad = [m for m in metrics if m not in ("auto", "reward_per_step")]
        if v == "best" and bad:
            raise ValueError(f"'best' divides reward_per_step, so metric must be "
                             f"'reward_per_step' or 'auto', not {bad[0]!r}")
        return v

    def base_metric_for(self, env: str) -> str:
        """The metric column as the file names it (``auto``: the task's own)."""
        m = self.metric.get(env, "auto") if isinstance(self.metric, dict) else self.metric
        if m == "auto":
            from rmjax.envs.registry import report_metric

            return report_metric(env)
        return m

    def metric_for(self, env: str) -> str:
        """The column the report shows for ``env``: :data:`BEST_NORMALIZED_METRIC` under
        ``normalise = "best"`` (UserError if the task's own metric is not reward_per_step)."""
        m = self.base_metric_for(env)
        if self.normalise != "best":
            return m
        if m != "reward_per_step":
            raise UserError(f"[report] normalise = 'best' divides reward_per_step, but the "
                            f"metric of {env} is {m!r}: set metric = \"reward_per_step\" or "
                            f"normalise = \"none\"")
        return BEST_NORMALIZED_METRIC

    def window_for(self, env: str) -> int | None:
        if isinstance(self.window, dict):
            return self.window.get(env)
        return self.window

    def threshold_for(self, env: str) -> float | None:
        """The threshold set for ``env``, else :data:`DEFAULT_NORMALIZED_THRESHOLD` when its
        metric is normalised (``normalized_*``), else None."""
        given = self.threshold.get(env) if isinstance(self.threshold, dict) else self.threshold
        if given is not None:
            return given
        return DEFAULT_NORMALIZED_THRESHOLD if is_normalized(self.metric_for(env)) else None


class ExperimentFile(pydantic.BaseModel):
    """The top level of an experiment file (run-level keys are checked separately)."""

    model_config = pydantic.ConfigDict(extra="forbid")

    name: str | None = None
    description: str = ""
    defaults: dict[str, Any] = pydantic.Field(default_factory=dict)
    grid: list[dict[str, Any]] = pydantic.Field(min_length=1)
    report: dict[str, Any] = pydantic.Field(default_factory=dict)
    slurm: dict[str, Any] = pydantic.Field(default_factory=dict)
    sweep: dict[str, Any] = pydantic.Field(default_factory=dict)


class SweepSpec(pydantic.BaseModel):
    """The ``[sweep]`` table: where ``rmjax sweep`` puts the results (``--results`` wins)."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    results: str | None = pydantic.Field(
        None, description="result store root: a directory or an fsspec URL (s3://bucket/prefix)")


@dataclasses.dataclass(frozen=True)
class Run:
    name: str
    config: TrainConfig
    grid_index: int  # 0-based index of the [[grid]] table it came from


@dataclasses.dataclass(frozen=True)
class Experiment:
    name: str
    description: str
    runs: tuple[Run, ...]
    report: ReportSpec
    source: str  # path of the file
    text: str  # the file's text (copied next to the results)
    slurm: Any = None  # the [slurm] table (rmjax.sweep.slurm_launcher.SlurmSpec)
    results: str | None = None  # [sweep] results

    def run(self, name: str) -> Run:
        for r in self.runs:
            if r.name == name:
                return r
        raise KeyError(name)

    @property
    def envs(self) -> list[str]:
        return list(dict.fromkeys(r.config.env for r in self.runs))

    def select(self, patterns: list[str] | tuple[str, ...] | None) -> list[Run]:
        """Runs whose names match any of the shell patterns (all runs when none given)."""
        import fnmatch

        if not patterns:
            return list(self.runs)
        chosen = [r for r in self.runs if any(fnmatch.fnmatchcase(r.name, p) for p in patterns)]
        unmatched = [p for p in patterns
                     if not any(fnmatch.fnmatchcase(r.name, p) for r in self.runs)]
        if unmatched:
            raise UserError(f"--only {unmatched[0]!r} matches no run of experiment '{self.name}' "
                            f"(runs: {', '.join(r.name for r in self.runs)})")
        return chosen


# -- validation helpers ------------------------------------------------------------------------

def _valid_list(keys) -> str:
    return ", ".join(sorted(keys))


def _pydantic_message(exc: pydantic.ValidationError, where: str, valid: list[str]) -> str:
    err = exc.errors()[0]
    # Flat tables: the first location part is the key (later parts name union members).
    key = str(err["loc"][0]) if err["loc"] else "<root>"
    if err["type"] == "extra_forbidden":
        return f"{where}: unknown key '{key}' (valid keys: {_valid_list(valid)})"
    if err["type"] == "missing":
        return f"{where}: missing required key '{key}'"
    msg = err["msg"].removeprefix("Value error, ")  # a validator's own message
    return f"{where}: key '{key}': {msg} (got {err.get('input')!r})"


def _check_run_keys(table: dict, where: str, *, allow_meta: bool) -> None:
    valid = config_keys() + (list(GRID_META_KEYS) if allow_meta else [])
    for key, value in table.items():
        if key not in valid:
            raise UserError(f"{where}: unknown key '{key}'{did_you_mean(key, valid)} "
                            f"(valid keys: {_valid_list(valid)})")
        tables = learner_tables()
        if key in tables or key == "env_options":
            if not isinstance(value, dict):
                raise UserError(f"{where}: key '{key}' must be a table, got {value!r}")
        if key in tables:  # in a [[grid]] table a list is an axis: each value
            check_learner_table(key, value, where, axes=allow_meta, partial=True)


def _learner_table(values: dict) -> tuple[str, str]:
    """The learner a run uses (its ``learner`` key, else the task's) and its config table."""
    from rmjax.agents import registry

    name = values.get("learner") or default_learner(values["env"])
    try:
        return name, registry.get(name).table
    except KeyError:
        return name, ""  # resolve_config reports the unknown learner


def _check_learner_table_matches(values: dict, grid_table: dict, where: str) -> dict:
    """Another learner's table is an error in a [[grid]] table; from [defaults] it is
    dropped (a [defaults] table may serve tasks with different learners)."""
    name, own = _learner_table(values)
    tables = learner_tables()
    for other in tables:
        if other != own and grid_table.get(other):
            raise UserError(f"{where}: key '{other}' is set but env '{values['env']}' uses "
                            f"{name} (its settings table is '{own}')")
    return {k: v for k, v in values.items() if k == own or k not in tables}


def _check_env(env: Any, where: str) -> None:
    """A registered name, or a user task's import path that loads (its module is imported)."""
    from rmjax.envs import registry

    if not isinstance(env, str):
        raise UserError(f"{where}: key 'env': expected a task name, got {env!r}")
    if registry.is_import_path(env):
        try:
            registry.check(env)
        except UserError as exc:
            raise UserError(f"{where}: key 'env': {exc}") from None
        return
    names = known_env_names()
    if names is not None and env not in names:
        raise UserError(f"{where}: unknown env '{env}' (valid: {', '.join(names)}, or an "
                        "import path 'package.module:function' / 'path/to/file.py:function')")


def known_env_names() -> list[str] | None:
    """The task names ``rmjax.envs.make`` accepts, when the env layer lists them."""
    try:
        import rmjax.envs as envs
    except ImportError:  # pragma: no cover
        return None
    for attr in ("TASK_NAMES", "ENV_NAMES", "NAMES"):
        names = getattr(envs, attr, None)
        if names:
            return list(names)
    fn = getattr(envs, "task_names", None) or getattr(envs, "names", None)
    if callable(fn):
        try:
            return list(fn())
        except Exception:  # pragma: no cover
            return None
    return None


# -- grid expansion ----------------------------------------------------------------------------

def _flatten(table: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _unflatten(flat: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, v in flat.items():
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = v
    return out


def _slug(value: Any) -> str:
    s = str(value).lower() if isinstance(value, bool) else str(value)
    return re.sub(r"[^A-Za-z0-9._-]+", "-", s).strip("-") or "x"


def expand_grid(table: dict[str, Any]) -> list[tuple[dict[str, Any], list[str]]]:
    """Cartesian product of the list-valued leaves of one ``[[grid]]`` table.

    Returns ``(values, name_parts)`` per point; ``name_parts`` are ``key=value`` for the axes
    with more than one value (``env`` and ``algo`` are named by value only, in front).
    """
    flat = _flatten({k: v for k, v in table.items() if k not in GRID_META_KEYS})
    axes = [(k, v) for k, v in flat.items() if isinstance(v, list)]
    fixed = {k: v for k, v in flat.items() if not isinstance(v, list)}
    for k, v in axes:
        if not v:
            raise ValueError(f"key '{k}' is an empty list")
    points = []
    for combo in itertools.product(*[v for _, v in axes]):
        values = dict(fixed)
        parts = []
        for (k, vals), val in zip(axes, combo):
            values[k] = val
            if len(vals) > 1 and k not in ("env", "algo"):
                parts.append(f"{k}={_slug(val)}")
        points.append((_unflatten(values), parts))
    return points


def run_name(config: TrainConfig, parts: list[str], tag: str | None) -> str:
    # A registered name is its own slug; an import path becomes one (no '/' or ':').
    name = "__".join([_slug(config.env), config.algo, *parts])
    return f"{name}__{_slug(tag)}" if tag else name


# -- loading -----------------------------------------------------------------------------------

def parse_experiment(data: dict[str, Any], source: str, text: str = "") -> Experiment:
    try:
        spec = ExperimentFile(**data)
    except pydantic.ValidationError as exc:
        err = exc.errors()[0]
        loc = err["loc"]
        if loc == ("grid",) and err["type"] == "missing":
            raise UserError(f"{source}: missing [[grid]] table (at least one is needed)") from None
        if loc and loc[0] == "grid" and err["type"] in ("too_short", "list_type", "dict_type"):
            raise UserError(f"{source}: 'grid' must be one or more [[grid]] tables") from None
        if loc and loc[0] in ("defaults", "report", "slurm", "sweep") and err["type"] == "dict_type":
            raise UserError(f"{source}: '{loc[0]}' must be a table ([{loc[0]}])") from None
        raise UserError(_pydantic_message(exc, source, list(ExperimentFile.model_fields))) \
            from None
    try:
        report = ReportSpec(**spec.report)
    except pydantic.ValidationError as exc:
        raise UserError(_pydantic_message(exc, f"{source}: [report]",
                                          list(ReportSpec.model_fields))) from None
    from rmjax.sweep.slurm_launcher import parse_spec

    slurm = parse_spec(spec.slurm, source)

    try:
        sweep = SweepSpec(**spec.sweep)
    except pydantic.ValidationError as exc:
        raise UserError(_pydantic_message(exc, f"{source}: [sweep]",
                                          list(SweepSpec.model_fields))) from None
    if sweep.results is not None:
        from rmjax import storage

        storage.path(sweep.results)  # an unknown protocol is an error now, not after training
    name = spec.name or pathlib.Path(source).stem
    if not _NAME_RE.match(name):
        raise UserError(f"{source}: key 'name': {name!r} is not a valid directory name "
                        "(letters, digits, '.', '_', '-')")
    _check_run_keys(spec.defaults, f"{source}: [defaults]", allow_meta=False)

    runs: list[Run] = []
    origin: dict[str, int] = {}
    for gi, table in enumerate(spec.grid):
        where = f"{source}: [[grid]] #{gi + 1}"
        _check_run_keys(table, where, allow_meta=True)
        tag = table.get("tag")
        if tag is not None and not isinstance(tag, str):
            raise UserError(f"{where}: key 'tag' must be a string, got {tag!r}")
        try:
            points = expand_grid(table)
        except ValueError as exc:
            raise UserError(f"{where}: {exc}") from None
        for values, parts in points:
            merged = merge(spec.defaults, values)
            env = merged.get("env")
            if env is None:
                raise UserError(f"{where}: missing required key 'env' "
                                "(set it in [defaults] or in the [[grid]] table)")
            _check_env(env, where)
            merged = _check_learner_table_matches(merged, table, where)
            if "algo" not in merged:
                learner = merged.get("learner")
                merged["algo"] = default_algo(env, learner if isinstance(learner, str) else None)
            window = report.window_for(env)
            if window is not None and merged.get("stats_window", window) != window:
                raise UserError(f"{where}: key 'stats_window' = {merged['stats_window']!r} "
                                f"conflicts with [report] window = {window} ({env}); set one")
            full = merge(merge(task_defaults(env, merged.get("learner")),
                               {} if window is None else {"stats_window": window}), merged)
            cfg = resolve_config(full, source=f"{where} ({env}, {merged['algo']})")
            rname = run_name(cfg, parts, tag)
            if rname in origin:
                other = origin[rname]
                raise UserError(
                    f"{where}: run name '{rname}' is also produced by [[grid]] #{other + 1}; "
                    "give one of the tables a distinct 'tag'")
            origin[rname] = gi
            runs.append(Run(rname, cfg, gi))
    return Experiment(name, spec.description, tuple(runs), report, source, text, slurm,
                      sweep.results)


def load_experiment(path: str | pathlib.Path) -> Experiment:
    """Read and validate an experiment file; every problem is a one-line UserError."""
    path = pathlib.Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{path}: no such experiment file") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = re.search(r"\(at line (\d+), column (\d+)\)", msg)
        if m:
            raise UserError(msg[:m.start()].strip(), path=str(path), line=int(m.group(1)),
                            column=int(m.group(2))) from None
        raise UserError(f"{path}: invalid TOML: {msg}") from None
    return parse_experiment(data, str(path), text)
