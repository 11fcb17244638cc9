"""Exploration policies over Q-values: epsilon-greedy, softmax and shifted multinomial.

Small pure functions in the style of optax, shared by tabular Q-learning and the DQN family;
each takes Q-values ``[..., A]`` and treats the rows independently. Distributions
(``*_probs``) and samplers come in pairs, each sampler drawing from exactly its distribution
(what the tests check). Schedules are :mod:`rmjax.experience.schedules` (re-exported here);
:class:`ScheduleConfig` and :class:`ExplorationConfig` read them from config tables, and
:func:`make_policy` is the one entry point. Every policy and parameter, and the original's
readings: docs/learners.md, "Module notes: exploration" (and docs/exploration.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

# the schedules are the package's public API here too (rmjax.agents.exploration.linear, ...)
from rmjax.experience.schedules import Schedule, constant, exponential, linear  # noqa: F401

"""A function of the (possibly traced) integer step returning a float32 scalar."""

POLICIES = ("epsilon-greedy", "softmax", "shifted-multinomial")
SCHEDULE_KINDS = ("constant", "linear", "exponential")

# The scheduled parameter of each policy, its default value (SPEC 2.3: epsilon 0.1; the
# original Doom agent's temperature 10 was for its reward scale, 1.0 is the neutral choice).
PARAMETERS: dict[str, str | None] = {"epsilon-greedy": "epsilon", "softmax": "temperature",
                                     "shifted-multinomial": None}
DEFAULT_PARAMETER = {"epsilon-greedy": 0.1, "softmax": 1.0}
DEFAULT_BASELINE_DECAY = 0.95  # the original agent's running average of the minimum Q

_TINY = float(jnp.finfo(jnp.float32).tiny)  # smallest normal float32: the temperature floor
_TWO64 = 2.0 ** 64


def _f32(x) -> jax.Array:
    return jnp.asarray(x, jnp.float32)


@struct.dataclass
class ScheduleConfig:
    """A schedule as configuration: ``kind`` (static) and its numbers (array leaves).

    - ``kind="constant"``: ``start`` at every step (``end``, ``steps_or_rate`` unused).
    - ``kind="linear"``: :func:`linear` from ``start`` to ``end`` over ``steps_or_rate``
      steps.
    - ``kind="exponential"``: :func:`exponential` from ``start`` towards ``end`` with the
      per-step factor ``decay = steps_or_rate``.

    ``end`` defaults to ``start``; ``steps_or_rate`` is required by ``linear`` and
    ``exponential``. The numbers are pytree leaves, so a sweep can vmap over them;
    ``ScheduleConfig(**table)`` reads a TOML table such as ``{kind = "linear", start = 1.0,
    end = 0.1, steps_or_rate = 10000}``, and :meth:`from_value` also accepts a bare number.
    """

    kind: str = struct.field(pytree_node=False, default="constant")
    start: Any = 0.1
    end: Any = None
    steps_or_rate: Any = None

    @classmethod
    def from_value(cls, value: "ScheduleConfig | Mapping | float | int") -> "ScheduleConfig":
        """A config from a number (constant), a mapping of the fields, or a config (as is).

        Raises ``ValueError`` for unknown fields, naming the valid ones.
        """
        if isinstance(value, ScheduleConfig):
            return value
        if isinstance(value, Mapping):
            fields = ("kind", "start", "end", "steps_or_rate")
            unknown = sorted(set(value) - set(fields))
            if unknown:
                raise ValueError(f"unknown schedule field(s) {', '.join(map(repr, unknown))}; "
                                 f"valid fields: {', '.join(fields)}")
            return cls(**dict(value))
        if isinstance(value, bool) or not (isinstance(value, (int, float))
                                           or hasattr(value, "dtype")):
            raise ValueError(f"a schedule must be a number or a table with fields kind, start, "
                             f"end, steps_or_rate, got {value!r}")
        return cls(kind="constant", start=value)


def _concrete(x) -> float | None:
    """``float(x)`` when ``x`` is a concrete scalar (not traced), else ``None``."""
    try:
        return float(x)
    except (TypeError, jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return None


def make_schedule(cfg: ScheduleConfig | Mapping | float) -> Schedule:
    """The schedule ``step -> f32`` a :class:`ScheduleConfig` (or a mapping/number) describes.

    Raises ``ValueError`` for an unknown ``kind`` (listing the valid kinds), a missing
    ``steps_or_rate``, or (when the numbers are concrete) an exponential ``decay`` outside
    ``[0, 1]``.
    """
    cfg = ScheduleConfig.from_value(cfg)
    if cfg.kind not in SCHEDULE_KINDS:
        raise ValueError(f"unknown schedule kind {cfg.kind!r}; valid kinds: "
                         f"{', '.join(SCHEDULE_KINDS)}")
    if cfg.kind == "constant":
        return constant(cfg.start)
    end = cfg.start if cfg.end is None else cfg.end
    if cfg.steps_or_rate is None:
        what = "steps" if cfg.kind == "linear" else "decay rate"
        raise ValueError(f"a {cfg.kind} schedule needs steps_or_rate (its {what})")
    if cfg.kind == "linear":
        return linear(cfg.start, end, cfg.steps_or_rate)
    decay = _concrete(cfg.steps_or_rate)
    if decay is not None and not 0.0 <= decay <= 1.0:
        raise ValueError(f"an exponential schedule's steps_or_rate is the per-step decay "
                         f"factor, in [0, 1]; got {decay}")
    return exponential(cfg.start, end, cfg.steps_or_rate)


# ---------------------------------------------------------------------------------------------
# Distributions and samplers


def _row_param(param) -> jax.Array:
    """A scalar or per-row parameter ``[...]`` as ``f32[..., 1]``, broadcastable to ``q``."""
    return _f32(param)[..., None]


def _categorical(key: jax.Array, probs: jax.Array) -> jax.Array:
    """One draw per row from ``probs [..., A]`` (zero-probability actions are never drawn)."""
    return jax.random.categorical(key, jnp.log(probs), axis=-1).astype(jnp.int32)


def argmax_random_ties(q: jax.Array, key: jax.Array) -> jax.Array:
    """A maximal action of each row, uniformly at random among tied maxima: ``int32[...]``.

    Same rule and key use as ``rmjax.agents.qlearning`` (uniform noise on the maxima, argmax).
    """
    q = jnp.asarray(q)
    best = q >= jnp.max(q, axis=-1, keepdims=True)
    noise = jax.random.uniform(key, q.shape)
    return jnp.argmax(jnp.where(best, noise, -1.0), axis=-1).astype(jnp.int32)


def greedy_probs(q: jax.Array) -> jax.Array:
    """The greedy distribution with random ties: uniform over the maximal actions."""
    q = jnp.asarray(q)
    best = (q >= jnp.max(q, axis=-1, keepdims=True)).astype(jnp.float32)
    return best / jnp.sum(best, axis=-1, keepdims=True)


def epsilon_greedy_probs(q: jax.Array, epsilon: float | jax.Array) -> jax.Array:
    """``P(a) = epsilon / A + (1 - epsilon) * greedy_probs(q)[a]``, ``f32[..., A]``.

    ``epsilon`` is clipped to ``[0, 1]``.
    """
    q = jnp.asarray(q)
    eps = jnp.clip(_row_param(epsilon), 0.0, 1.0)
    return eps / q.shape[-1] + (1.0 - eps) * greedy_probs(q)


def epsilon_greedy(q: jax.Array, key: jax.Array, epsilon: float | jax.Array) -> jax.Array:
    """An epsilon-greedy action per row, ``int32[...]`` (:func:`epsilon_greedy_probs`).

    With probability ``epsilon`` a uniformly random action among all ``A`` (it may be the
    greedy one), otherwise :func:`argmax_random_ties`. The key is split in three (tie noise,
    explore coin, random action) as in ``rmjax.agents.qlearning.act``, which this reproduces
    bit for bit.
    """
    q = jnp.asarray(q)
    k_tie, k_eps, k_rand = jax.random.split(key, 3)
    greedy = argmax_random_ties(q, k_tie)
    rand = jax.random.randint(k_rand, greedy.shape, 0, q.shape[-1], jnp.int32)
    eps = jnp.clip(_f32(epsilon), 0.0, 1.0)
    explore_now = jax.random.uniform(k_eps, greedy.shape) < eps
    return jnp.where(explore_now, rand, greedy)


def softmax_probs(q: jax.Array, temperature: float | jax.Array) -> jax.Array:
    """Boltzmann distribution ``P(a) = exp(Q(a) / T) / sum_b exp(Q(b) / T)``, ``f32[..., A]``.

    Computed as ``exp((Q(a) - max Q) / T)`` normalised: every exponent is ``<= 0`` and the
    maximum's is 0, so there is no overflow and the sum is at least 1, whatever the magnitude
    of Q or T (both are halved first, so ``Q(a) - max Q`` stays finite). ``T`` must be
    positive; ``T / 2`` is floored at the smallest normal float32 (a traced ``T <= 0`` cannot
    raise), where the distribution is the greedy one; ``T`` above about ``1e38`` acts as
    infinite (uniform).
    """
    q = _f32(q)
    # Halved (exactly) so that Q(a) - max Q cannot overflow when Q spans the float32 range.
    half_t = jnp.maximum(0.5 * _row_param(temperature), _TINY)
    z = jnp.exp((0.5 * q - 0.5 * jnp.max(q, axis=-1, keepdims=True)) / half_t)
    return z / jnp.sum(z, axis=-1, keepdims=True)


def softmax(q: jax.Array, key: jax.Array, temperature: float | jax.Array) -> jax.Array:
    """A Boltzmann action per row, ``int32[...]`` (distribution: :func:`softmax_probs`)."""
    return _categorical(key, softmax_probs(q, temperature))


def shifted_multinomial_probs(q: jax.Array, baseline: float | jax.Array | None = None
                              ) -> jax.Array:
    """Seed 001 equations 6-7, ``f32[..., A]``: ``P(a) = (Q(a) - m) / sum_b (Q(b) - m)``.

    The shift is ``m = min(baseline, min_a Q(a))`` with ``baseline`` the running average of
    the per-state minimum (:func:`update_average_minimum`), or ``m = min_a Q(a)`` when
    ``baseline`` is ``None``. When every ``Q(a) = m`` the distribution is uniform. ``Q`` and
    ``m`` are rescaled by ``2**-64`` (``2**64``) before subtracting when their magnitude is
    above ``2**64`` (below ``2**-64``); equation 7 is scale invariant, and no value
    overflows. See the module docstring for this reading. ``baseline``
    must be finite.
    """
    q = _f32(q)
    qmin = jnp.min(q, axis=-1, keepdims=True)
    m = qmin if baseline is None else jnp.minimum(_row_param(baseline), qmin)
    # Rescale by an exact power of two (never divide by a huge number: XLA turns a division
    # by a broadcast value into a multiplication by its reciprocal, which flushes to zero).
    big = jnp.maximum(jnp.max(jnp.abs(q), axis=-1, keepdims=True), jnp.abs(m))
    factor = jnp.where(big > _TWO64, 1.0 / _TWO64, jnp.where(big < 1.0 / _TWO64, _TWO64, 1.0))
    shifted = q * factor - m * factor  # >= 0 (q >= m) and <= 2**65: the sum cannot overflow
    total = jnp.sum(shifted, axis=-1, keepdims=True)
    uniform = jnp.full_like(q, 1.0 / q.shape[-1])
    return jnp.where(total > 0, shifted / jnp.where(total > 0, total, 1.0), uniform)


def shifted_multinomial(q: jax.Array, key: jax.Array,
                        baseline: float | jax.Array | None = None) -> jax.Array:
    """A shifted-multinomial action per row, ``int32[...]`` (:func:`shifted_multinomial_probs`)."""
    return _categorical(key, shifted_multinomial_probs(q, baseline))


def update_average_minimum(average: float | jax.Array, q: jax.Array,
                           decay: float | jax.Array = DEFAULT_BASELINE_DECAY) -> jax.Array:
    """The running average of the minimum Q-value, the shifted multinomial's ``baseline``.

    ``average' = decay * average + (1 - decay) * min_a Q(a)``, of shape
    ``broadcast(average, q.shape[:-1])``: pass one average per environment, or reduce
    ``min_a Q`` yourself for one shared average. The original agent starts from
    ``average = 0`` with ``decay = 0.95`` and updates before each choice, i.e.
    ``baseline = update_average_minimum(baseline, q); a = shifted_multinomial(q, key,
    baseline)``. The baseline is per-learner acting state (the learner's ``actor_state``).
    """
    return _f32(decay) * _f32(average) + (1.0 - _f32(decay)) * jnp.min(_f32(q), axis=-1)


# ---------------------------------------------------------------------------------------------
# One entry point


@struct.dataclass
class ExplorationConfig:
    """Which exploration policy, and the schedule of its parameter.

    - ``name`` (static): ``"epsilon-greedy"``, ``"softmax"`` or ``"shifted-multinomial"``.
    - ``schedule``: the :class:`ScheduleConfig` of the policy's parameter, ``epsilon`` for
      epsilon-greedy (default constant 0.1) or ``temperature`` for softmax (default constant
      1.0), as a function of the training step. ``None`` means the default. The shifted
      multinomial has no parameter: its schedule must be ``None``.
    - ``baseline_decay``: the shifted multinomial's running-average factor for
      :func:`update_average_minimum` (default 0.95; used by the learner that keeps the
      baseline, not by ``select``).
    """

    name: str = struct.field(pytree_node=False, default="epsilon-greedy")
    schedule: ScheduleConfig | None = None
    baseline_decay: Any = DEFAULT_BASELINE_DECAY

    @classmethod
    def from_dict(cls, table: Mapping[str, Any]) -> "ExplorationConfig":
        """From a config table: ``name``, ``schedule`` (a number or a schedule table),
        ``baseline_decay``; the parameter's own name (``epsilon`` / ``temperature``) is
        accepted for ``schedule``. Validated as :func:`validate`; raises ``ValueError``.
        """
        table = dict(table)
        name = table.pop("name", "epsilon-greedy")
        _check_name(name)
        param = PARAMETERS[name]
        if param is not None and param in table:
            if "schedule" in table:
                raise ValueError(f"give either schedule or {param}, not both")
            table["schedule"] = table.pop(param)
        valid = ("name", "schedule", "baseline_decay") + ((param,) if param else ())
        unknown = sorted(set(table) - set(valid))
        if unknown:
            raise ValueError(f"unknown exploration field(s) {', '.join(map(repr, unknown))} "
                             f"for {name!r}; valid fields: {', '.join(valid)}")
        schedule = table.get("schedule")
        cfg = cls(name=name,
                  schedule=None if schedule is None else ScheduleConfig.from_value(schedule),
                  baseline_decay=table.get("baseline_decay", DEFAULT_BASELINE_DECAY))
        validate(cfg)
        return cfg


def _check_name(name) -> None:
    if name not in POLICIES:
        raise ValueError(f"unknown exploration policy {name!r}; valid policies: "
                         f"{', '.join(POLICIES)}")


def parameter_schedule(cfg: ExplorationConfig) -> Schedule | None:
    """The schedule of ``cfg``'s parameter (its default when ``cfg.schedule`` is ``None``), or
    ``None`` for the shifted multinomial (it has no parameter)."""
    _check_name(cfg.name)
    if PARAMETERS[cfg.name] is None:
        return None
    if cfg.schedule is None:
        return constant(DEFAULT_PARAMETER[cfg.name])
    return make_schedule(cfg.schedule)


def validate(cfg: ExplorationConfig) -> ExplorationConfig:
    """Check a config; raises ``ValueError`` naming what is wrong and the valid choices.

    Concrete values are range-checked (epsilon in ``[0, 1]``, temperature ``> 0`` at the
    schedule's ``start`` and ``end``, ``baseline_decay`` in ``[0, 1]``); traced ones cannot be
    and are clipped/floored where used.
    """
    _check_name(cfg.name)
    param = PARAMETERS[cfg.name]
    if param is None and cfg.schedule is not None:
        raise ValueError(f"{cfg.name!r} has no parameter to schedule; remove its schedule")
    bd = _concrete(cfg.baseline_decay)
    if bd is not None and not 0.0 <= bd <= 1.0:
        raise ValueError(f"baseline_decay must be in [0, 1], got {bd}")
    if cfg.schedule is None or param is None:
        return cfg
    make_schedule(cfg.schedule)  # kind and steps_or_rate
    ends = [cfg.schedule.start] + ([] if cfg.schedule.kind == "constant"
                                   or cfg.schedule.end is None else [cfg.schedule.end])
    for v in map(_concrete, ends):
        if v is None or not math.isfinite(v):
            if v is not None:
                raise ValueError(f"{param} must be finite, got {v}")
            continue
        if param == "epsilon" and not 0.0 <= v <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {v}")
        if param == "temperature" and not v > 0.0:
            raise ValueError(f"temperature must be > 0, got {v}")
    return cfg


def select_action(cfg: ExplorationConfig, q: jax.Array, key: jax.Array,
                  step: int | jax.Array = 0, explore: bool | jax.Array = True,
                  baseline: float | jax.Array | None = None) -> jax.Array:
    """One action per row of ``q [..., A]``, ``int32[...]``, by the policy ``cfg`` describes.

    ``explore`` (a bool, possibly traced) selects the exploring policy with its parameter at
    ``step``; ``explore=False`` gives the greedy action with random ties. For every policy
    the key is split in three as in :func:`epsilon_greedy` and the greedy action comes from
    the first part, so greedy actions agree across policies for the same key (and with
    ``rmjax.agents.qlearning.act``). ``baseline`` is the shifted multinomial's (see
    :func:`update_average_minimum`) and is ignored by the other policies. Does not validate
    ``cfg`` (call :func:`validate`, or build through :func:`make_policy`).
    """
    q = jnp.asarray(q)
    _check_name(cfg.name)
    if cfg.name == "epsilon-greedy":
        eps = parameter_schedule(cfg)(step)
        return epsilon_greedy(q, key, jnp.where(jnp.asarray(explore), eps, 0.0))
    k_tie, _, k_sample = jax.random.split(key, 3)
    greedy = argmax_random_ties(q, k_tie)
    if explore is False:
        return greedy
    if cfg.name == "softmax":
        sampled = softmax(q, k_sample, parameter_schedule(cfg)(step))
    else:
        sampled = shifted_multinomial(q, k_sample, baseline)
    return jnp.where(jnp.asarray(explore), sampled, greedy)


def make_policy(config: ExplorationConfig | Mapping | str = "epsilon-greedy", /,
                **params) -> Callable[..., jax.Array]:
    """``select(q, key, step=0, explore=True, baseline=None) -> int32[...]`` for a policy.

    ``config`` is an :class:`ExplorationConfig`, a config mapping
    (:meth:`ExplorationConfig.from_dict`), or a policy name with its parameter as a keyword:
    ``make_policy("epsilon-greedy", epsilon=0.1)``, ``make_policy("softmax",
    temperature={"kind": "exponential", "start": 5.0, "end": 0.1, "steps_or_rate": 0.999})``,
    ``make_policy("shifted-multinomial")``; the parameter is a number (constant), a schedule
    table or a :class:`ScheduleConfig`. The config is validated here (``ValueError`` with the
    valid names). ``select`` is :func:`select_action` with the config bound: pure, jittable,
    vmappable over ``q``/``key``/``step``/``explore``/``baseline``.
    """
    if isinstance(config, str):
        cfg = ExplorationConfig.from_dict({"name": config, **params})
    elif params:
        raise ValueError("keyword parameters go with a policy name, not with a config")
    elif isinstance(config, Mapping):
        cfg = ExplorationConfig.from_dict(config)
    else:
        cfg = validate(config)

    def select(q, key, step=0, explore=True, baseline=None):
        return select_action(cfg, q, key, step, explore, baseline)

    select.config = cfg
    return select
