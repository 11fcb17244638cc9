"""Schedules: a (possibly traced) integer step to a float32 parameter value.

:func:`constant`, :func:`linear` and :func:`exponential`, small pure functions in the style of
optax's schedules. Exploration (epsilon, temperature; :mod:`rmjax.agents.exploration`) and
prioritized replay's importance-sampling exponent (:mod:`rmjax.experience.prioritized`) use
them; :class:`rmjax.agents.exploration.ScheduleConfig` reads one from a config table.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

Schedule = Callable[[jax.Array | int], jax.Array]


def _f32(x) -> jax.Array:
    return jnp.asarray(x, jnp.float32)


def constant(value: float | jax.Array) -> Schedule:
    """The schedule ``step -> value`` (float32), for every step."""
    value = _f32(value)

    def schedule(step):
        return jnp.broadcast_to(value, jnp.shape(step) + value.shape)

    return schedule


def linear(start: float | jax.Array, end: float | jax.Array,
           steps: int | jax.Array) -> Schedule:
    """Linear interpolation from ``start`` (step 0) to ``end`` (step ``steps``), then ``end``.

    ``value(t) = start + (end - start) * clip(t / steps, 0, 1)``; ``steps <= 0`` gives ``end``
    at every step. This is the original code's linearly annealed epsilon (the Doom agent
    subtracts ``(start - end) / steps`` after each action until it reaches ``end``) and
    OpenAI Baselines' ``LinearSchedule`` over the first ``exploration_fraction`` of training
    (pass ``steps = fraction * total_steps``).
    """
    start, end, steps = _f32(start), _f32(end), _f32(steps)

    def schedule(step):
        positive = steps > 0
        frac = jnp.clip(_f32(step) / jnp.where(positive, steps, 1.0), 0.0, 1.0)
        frac = jnp.where(positive, frac, 1.0)
        return start * (1.0 - frac) + end * frac  # exactly start at 0, exactly end from steps

    return schedule


def exponential(start: float | jax.Array, end: float | jax.Array,
                decay: float | jax.Array) -> Schedule:
    """Exponential decay from ``start`` towards ``end`` by the factor ``decay`` per step.

    ``value(t) = end + (start - end) * decay ** t`` for ``t >= 0`` (``t < 0`` is treated as
    0), with ``0 <= decay <= 1``: ``value(0) = start``, the gap to ``end`` shrinks by
    ``decay`` each step, ``decay = 1`` is constant ``start`` and ``decay = 0`` jumps to
    ``end`` after step 0. The common form ``end + (start - end) * exp(-t / tau)`` (e.g. the
    PyTorch DQN tutorial) is ``decay = exp(-1 / tau)``; a half-life of ``h`` steps is
    ``decay = 0.5 ** (1 / h)``.
    """
    start, end, decay = _f32(start), _f32(end), _f32(decay)

    def schedule(step):
        d = jnp.power(decay, jnp.maximum(_f32(step), 0.0))
        return start * d + end * (1.0 - d)  # = end + (start - end) * d, exact at both ends

    return schedule
