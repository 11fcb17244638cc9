"""Training configuration: one validated, frozen description of a run.

Unknown or mistyped keys are errors that name the key and list the valid ones (the CLI's
``--set key=value`` and the experiment files go through :func:`resolve_config`). Learner
settings live in ``ddpg`` / ``qlearning`` / ... sub-tables, one per table of a registered
learner (:mod:`rmjax.agents.registry`; no field here), whose keys are checked against the
learner's own config dataclass, in the same pass their values: types from that dataclass's
defaults, ranges from its spec's ``ranges`` (by key name, :data:`LEARNER_RANGES` unless the
learner says otherwise), then the dataclass's own checks (:func:`check_learner_values`;
docs/learners.md).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import pydantic
from pydantic_core import PydanticCustomError

from rmjax.agents.base import LAYER_KEYS as _LAYER_KEYS
from rmjax.agents.base import RANGES as LEARNER_RANGES
from rmjax.agents.base import Range  # noqa: F401 (part of this module's interface)
from rmjax.errors import UserError, did_you_mean
from rmjax.experience import algorithms

ALGOS = algorithms.NAMES


def learner_tables() -> tuple[str, ...]:
    """The learner config tables (``ddpg``, ``qlearning``, ...): one per registered learner
    config, each a key of :class:`TrainConfig`."""
    from rmjax.agents import registry

    return registry.tables()


class TrainConfig(pydantic.BaseModel):
    # Learner tables are the extra keys: each registered learner table, ``{}`` unless given
    # (:meth:`_learner_tables`); any other extra key is an error.
    model_config = pydantic.ConfigDict(extra="allow", frozen=True)

    env: str
    algo: Literal[algorithms.NAMES] = algorithms.DEFAULT
    learner: str | None = pydantic.Field(
        None, description="learner name (rmjax.agents.registry; default: the task's own)")
    seeds: int = pydantic.Field(1, ge=1)
    seed: int = pydantic.Field(0, ge=0, description="base seed; run i uses seed + i")
    steps: int = pydantic.Field(100_000, ge=1, description="environment steps per seed")
    num_envs: int = pydantic.Field(1, ge=1, description="parallel environments per seed")
    steps_per_iteration: int | None = pydantic.Field(
        None, ge=1, description="env steps per env between learner phases (DDPG 100, Q 1)")
    updates_per_iteration: int | None = pydantic.Field(
        None, ge=0, description="gradient steps per iteration (DDPG 50, Q 1)")
    eval_points: int | None = pydantic.Field(
        None, ge=1, description="evaluation points over the run; when set, wins over "
        "eval_every (neither set: 20 points)")
    eval_every: int | None = pydantic.Field(
        None, ge=1, description="environment steps between evaluation points, at most (the "
        "DDPG tasks' default: 10000); used when eval_points is not set")
    eval_episodes: int = pydantic.Field(
        1, ge=0, description="greedy evaluation episodes per point (0: no evaluation); a "
        "round robin rounds it up to whole cycles, episode i running task i mod n")
    stats_window: int = pydantic.Field(
        10, ge=1, description="episodes in the running average of reward per step")
    replay_mode: Literal["rows", "ground"] = "ground"
    replay_capacity: int = pydantic.Field(1_000_000, ge=1, description="real transitions")
    scale_with_rm_states: bool = pydantic.Field(
        True, description="CRM: multiply capacity and batch by U, as the original code")
    crm_reachable_only: bool = pydantic.Field(
        True, description="CRM: keep (replay learners) or apply (tabular Q-learning) the "
        "counterfactual row of RM state u only if some RM state reaches u under the previous "
        "step's label (every state on an episode's first step), as the original code; false "
        "uses all U rows")
    gamma_rs: float = pydantic.Field(0.9, ge=0, lt=1, description="RS value-iteration discount")
    shaping: Literal["none", "abstract-mdp"] = pydantic.Field(
        "none", description="extra potential-based shaping: 'abstract-mdp' learns the potential "
        "from an abstract MDP (settings: the abstract_mdp table; --algo cpb or crm; tabular and "
        "replay learners)")
    abstract_mdp: dict[str, Any] = pydantic.Field(
        default_factory=dict, description="abstract-MDP shaping settings: abstraction "
        "(rm_state, labels, rm_state_labels or package.module:factory), update_every, gamma, "
        "vi_iterations, self_loops, categories, shape_categories (docs/shaping.md)")
    env_options: dict[str, Any] = pydantic.Field(default_factory=dict)

    @pydantic.model_validator(mode="wrap")
    @classmethod
    def _learner_tables(cls, values, handler):
        cfg = handler(values)
        extra = cfg.__pydantic_extra__
        tables = learner_tables()
        for key, value in extra.items():
            if key not in tables:
                raise PydanticCustomError("unknown_key", "unknown key {key}", {"key": key})
            if not isinstance(value, dict):
                raise PydanticCustomError("table_type", "{key}", {"key": key, "value": value})
        # every table, in the registry's order (a dict each, as a declared field would be)
        cfg.__pydantic_extra__ = {t: dict(extra.get(t, {})) for t in tables}
        return cfg

    @pydantic.model_serializer(mode="wrap")
    def _ordered(self, handler):
        # the learner tables where their fields stood, before env_options (config.json)
        out = handler(self)
        tail = {k: out.pop(k) for k in ("env_options",) if k in out}
        tables = {k: out.pop(k) for k in list(out) if k not in type(self).model_fields}
        return {**out, **tables, **tail}

    def learner_table(self, table: str) -> dict[str, Any]:
        """The settings of learner table ``table`` (``{}`` when none are given)."""
        return (self.__pydantic_extra__ or {}).get(table, {})


def config_differences(stored: dict[str, Any], current: TrainConfig) -> list[tuple[str, Any, Any]]:
    """``(key, stored value, current value)`` for each top-level key where a stored run's
    config (``config.json``) differs from ``current``.

    A key the stored config lacks counts as its default: it was added to rmjax after that run
    was made, and new keys default to the old behaviour, so such a run can still resume.
    """
    defaults = TrainConfig(env=current.env).model_dump(mode="json")
    new = current.model_dump(mode="json")
    old = {k: stored.get(k, defaults.get(k)) for k in set(stored) | set(new)}
    return [(k, old[k], new.get(k)) for k in sorted(old) if old[k] != new.get(k)]


def config_keys() -> list[str]:
    return sorted({*TrainConfig.model_fields, *learner_tables()})


def _format_validation_error(exc: pydantic.ValidationError, source: str) -> str:
    err = exc.errors()[0]
    key = ".".join(str(p) for p in err["loc"]) or "<root>"
    if err["type"] in ("unknown_key", "table_type"):  # TrainConfig._learner_tables
        key = err["ctx"]["key"]
    if err["type"] == "table_type":
        return (f"{source}: key '{key}': Input should be a valid dictionary "
                f"(got {err['ctx']['value']!r})")
    if err["type"] in ("unknown_key", "extra_forbidden"):
        return (f"{source}: unknown key '{key}'{did_you_mean(key, config_keys())} "
                f"(valid keys: {', '.join(config_keys())})")
    if err["type"] == "missing":
        return f"{source}: missing required key '{key}'"
    return f"{source}: key '{key}': {err['msg']} (got {err.get('input')!r})"


def learner_keys(table: str) -> list[str]:
    """Valid keys of a learner table: its config's fields (+ extras such as DDPG's ``noise``,
    Baselines' noise string like ``adaptive-param_0.2``)."""
    return _learner_spec(table).valid_keys()


def _learner_spec(table: str):
    """The spec of the first registered learner whose config table is ``table`` (learners
    sharing a table share its config class: ``dqn`` and ``ddqn``)."""
    from rmjax.agents import registry

    try:
        return registry.table_spec(table)
    except KeyError:
        raise ValueError(f"unknown learner table {table!r}") from None




def learner_range(key: str, ranges=LEARNER_RANGES) -> Range | None:
    """The range of learner setting ``key`` in ``ranges`` (a spec's, by default the shared
    :data:`LEARNER_RANGES`), or None."""
    import fnmatch

    return next((r for pattern, r in ranges if fnmatch.fnmatchcase(key, pattern)), None)


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _learner_field_kinds(config_cls) -> dict[str, tuple[type | None, bool]]:
    """``key -> (kind, may be None)``: each config field's kind is its default's type (bool,
    int, float, str, tuple or dict; None when it has no typed default)."""
    out = {}
    for f in dataclasses.fields(config_cls):
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = None
        kind = next((k for k in (bool, int, float, str, tuple, dict) if isinstance(default, k)),
                    None)
        out[f.name] = (kind, default is None or "None" in str(f.type))
    return out


_KIND_TEXT = {bool: "true or false", int: "an integer", float: "a number", str: "a string",
              tuple: "a list", dict: "a table"}


def _learner_value_problem(key: str, value: Any, kind: type | None, nullable: bool,
                           ranges=LEARNER_RANGES) -> str | None:
    """What ``value`` of learner setting ``key`` should have been, or None when it fits."""
    import fnmatch

    if value is None and nullable:
        return None
    if any(fnmatch.fnmatchcase(key, p) for p in _LAYER_KEYS):
        ok = isinstance(value, (list, tuple)) and all(
            isinstance(w, int) and not isinstance(w, bool) and w >= 1 for w in value)
        return None if ok else "a list of layer widths (integers >= 1)"
    rng = learner_range(key, ranges)
    if rng is not None and kind in (None, int, float):
        integer = rng.integer or kind is int
        ok = (isinstance(value, int) and not isinstance(value, bool)) if integer \
            else _is_number(value)
        if not ok or not rng.contains(float(value)):
            return f"{'an integer' if integer else 'a number'} {rng.text()}"
        return None
    if kind is None:
        return None  # no typed default (an extra key, a None default): the learner checks it
    fits = {bool: lambda v: isinstance(v, bool),
            int: lambda v: isinstance(v, int) and not isinstance(v, bool),
            float: lambda v: _is_number(v) and v == v,
            str: lambda v: isinstance(v, str),
            tuple: lambda v: isinstance(v, (list, tuple)),
            dict: lambda v: isinstance(v, dict)}[kind]
    return None if fits(value) else _KIND_TEXT[kind]


def check_learner_values(table: str, values: dict[str, Any], source: str, *,
                         axes: bool = False, partial: bool = False) -> None:
    """Types and ranges of a learner table's values: the types from its config class's
    defaults, the ranges from its spec's ``ranges``; then the config class is built from the
    table's fields, running the learner's own checks (choices such as ``activation``).
    ``axes``: a ``[[grid]]`` table, where a list is the set of values a key takes (each is
    checked). ``partial``: a part of a run's table (an experiment file's ``[defaults]`` or
    ``[[grid]]``), whose cross-field checks wait for the whole table (not built)."""
    if not values:
        return
    try:
        spec = _learner_spec(table)
    except ValueError:
        return  # check_learner_keys reports the table
    kinds = _learner_field_kinds(spec.config_cls)
    for key, value in values.items():
        kind, nullable = kinds.get(key, (None, True))
        candidates = value if axes and isinstance(value, list) else [value]
        for v in candidates:
            want = _learner_value_problem(key, v, kind, nullable, spec.ranges)
            if want is not None:
                hint = ""
                if axes and isinstance(value, list) and kind is tuple:
                    hint = (" (in a [[grid]] table a list is the set of values a key takes: "
                            f"write [{value!r}] for one list)")
                raise UserError(f"{source}: key '{table}.{key}': expected {want}, got {v!r}"
                                + hint)
    if axes or partial:
        return
    fields = {k: tuple(v) if kinds[k][0] is tuple and isinstance(v, list) else v
              for k, v in values.items() if k in kinds}
    try:
        spec.config_cls(**fields)
    except (ValueError, TypeError) as exc:
        raise UserError(f"{source}: {table}: {exc}".replace("\n", " ")) from None


def check_learner_table(table: str, values: dict[str, Any], source: str, *,
                        axes: bool = False, partial: bool = False) -> None:
    """A learner table's keys (:func:`check_learner_keys`), then its values
    (:func:`check_learner_values`)."""
    check_learner_keys(table, values, source)
    check_learner_values(table, values, source, axes=axes, partial=partial)


def check_learner_keys(table: str, values: dict[str, Any], source: str) -> None:
    if not values:
        return
    try:
        valid = learner_keys(table)
    except ValueError:
        raise UserError(f"{source}: '{table}' settings are given but no registered learner "
                        "uses that table") from None
    for key in values:
        if key not in valid:
            full = [f"{table}.{v}" for v in valid]
            raise UserError(f"{source}: unknown key '{table}.{key}'"
                            f"{did_you_mean(f'{table}.{key}', full)} (valid keys: "
                            f"{', '.join(full)})")


def check_abstract_mdp(cfg: TrainConfig, source: str = "config"):
    """The ``abstract_mdp`` table, validated (``None`` unless ``shaping = "abstract-mdp"``)."""
    from rmjax.experience.abstract import AbstractMDPConfig

    if cfg.shaping != "abstract-mdp":
        if cfg.abstract_mdp:
            raise UserError(f"{source}: abstract_mdp.* settings are given but shaping is "
                            f"'{cfg.shaping}' (set shaping = \"abstract-mdp\")")
        return None
    algorithms.get(cfg.algo).check(shaping=cfg.shaping, source=source)
    try:
        return AbstractMDPConfig.from_dict(cfg.abstract_mdp)
    except ValueError as exc:
        raise UserError(f"{source}: {exc}") from None


def resolve_config(values: dict[str, Any], *, source: str = "config") -> TrainConfig:
    """Validate ``values`` into a :class:`TrainConfig`; one-line UserError on bad input."""
    try:
        cfg = TrainConfig(**values)
    except pydantic.ValidationError as exc:
        raise UserError(_format_validation_error(exc, source)) from None
    except TypeError as exc:  # e.g. a non-string key
        raise UserError(f"{source}: {exc}") from None
    for table in learner_tables():
        check_learner_table(table, cfg.learner_table(table), source)
    check_abstract_mdp(cfg, source)
    if cfg.learner is not None:
        from rmjax.agents import registry

        if cfg.learner not in registry.names():
            raise UserError(f"{source}: key 'learner': unknown learner '{cfg.learner}' "
                            f"(valid: {', '.join(registry.names())})")
    return cfg


def parse_set_options(pairs: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """``["ddpg.actor_lr=1e-3", "steps=5000"]`` -> nested dict (values parsed as JSON if possible)."""
    import json

    out: dict[str, Any] = {}
    for pair in pairs:
        if "=" not in pair:
            raise UserError(f"--set {pair!r}: expected key=value")
        key, raw = pair.split("=", 1)
        key = key.strip()
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        parts = key.split(".")
        if not all(parts):
            raise UserError(f"--set {pair!r}: empty key")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise UserError(f"--set {pair!r}: '{p}' is not a table")
        node[parts[-1]] = value
    return out


def merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in override.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out
