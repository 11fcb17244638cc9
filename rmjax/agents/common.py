"""What the network learners share (DDPG, TD3, SAC, DQN, PPO, A2C): the Adam direction and
its step, config fields as float32 leaves, target-network updates (Polyak and hard), the
observation statistics (:class:`RunningMeanStd`) and their start, the checks of their
common config fields, and the :class:`~rmjax.agents.base.Learner` of an actor-critic
off-policy learner that keeps no acting state (TD3, SAC: :func:`off_policy_actor_critic`).
A new learner starts here and keeps only its own algorithm in its file.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from rmjax.agents.base import Learner, all_finite, config_table
from rmjax.agents.networks import ACTIVATIONS, MATMUL_DTYPES


# -- optimiser and targets ------------------------------------------------------------------
def adam(eps: float = 1e-8) -> optax.GradientTransformation:
    """Adam's direction (lr applied by the caller, so learning rates can be array leaves);
    ``eps`` 1e-8 as Baselines, 1e-5 as CleanRL and PureJaxRL (PPO, A2C)."""
    return optax.scale_by_adam(b1=0.9, b2=0.999, eps=eps)


def adam_step(params, grads, opt_state, lr):
    updates, opt_state = adam().update(grads, opt_state)
    return jax.tree.map(lambda p, u: p - lr * u, params, updates), opt_state


def as_leaves(config):
    """A config's numeric fields as float32 arrays (a sweep may vmap over them)."""
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), config)


def soft_update(target, online, tau):
    """Polyak averaging: ``target <- (1 - tau) target + tau online``."""
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def hard_update(target, online, refresh):
    """``online`` where ``refresh`` (a traced bool), else ``target``."""
    return jax.tree.map(lambda o, t: jnp.where(refresh, o, t), online, target)


class RunningMeanStd(NamedTuple):
    """Running mean/variance of the network input (parallel-combination form of Baselines'
    sum/sumsq/count statistics, which start at count = sumsq = 1e-2)."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array


def init_rms(obs_size: int) -> RunningMeanStd:
    """DDPG's initial observation statistics (Baselines: count 1e-2)."""
    return RunningMeanStd(mean=jnp.zeros((obs_size,), jnp.float32),
                          var=jnp.ones((obs_size,), jnp.float32),
                          count=jnp.asarray(1e-2, jnp.float32))


# -- config checks --------------------------------------------------------------------------
def check_choice(name: str, value, choices) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")


def check_activation(value) -> None:
    check_choice("activation", value, ACTIVATIONS)


def check_matmul_dtype(value) -> None:
    check_choice("matmul_dtype", value, MATMUL_DTYPES)


def check_int(name: str, value, low: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


def check_number(name: str, value, low: float = -math.inf, high: float = math.inf, *,
                 low_open: bool = False, high_open: bool = False) -> None:
    """Range check of a numeric leaf given as a Python number (arrays and tracers, as in a
    sweep or inside a transformation, are left alone: a pytree rebuild re-runs the check)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        if isinstance(value, str):
            raise ValueError(f"{name} must be a number, got {value!r}")
        return
    too_low = value <= low if low_open else value < low
    too_high = value >= high if high_open else value > high
    if math.isnan(value) or too_low or too_high:
        lo = "(" if low_open else "["
        hi = ")" if high_open else "]"
        raise ValueError(f"{name} must be in {lo}{low}, {high}{hi}, got {value!r}")


def check_networks(config) -> None:
    """The static network fields every actor-critic config here has."""
    hidden = config.hidden
    if (not isinstance(hidden, tuple) or not hidden
            or not all(isinstance(h, int) and not isinstance(h, bool) and h > 0
                       for h in hidden)):
        raise ValueError(f"hidden must be a non-empty list of positive layer widths, "
                         f"got {hidden!r}")
    check_activation(config.activation)
    check_matmul_dtype(config.matmul_dtype)
    check_int("batch_size", config.batch_size, 1)
    for name in ("layer_norm", "normalize_obs"):
        if not isinstance(getattr(config, name), bool):
            raise ValueError(f"{name} must be true or false, got {getattr(config, name)!r}")


# -- build ----------------------------------------------------------------------------------
def off_policy_actor_critic(table: str, cfg, sizes, *, init, act, update, observe,
                            params) -> Learner:
    """The :class:`Learner` of an actor-critic off-policy learner with no acting state:
    ``init(key, cfg, obs_size, action_size)``, ``act(state, obs, key, explore)``,
    ``update``, ``observe`` (the normaliser's update, used with ``cfg.normalize_obs``) and
    ``params(state)``: the parameters whose finiteness is checked; its run record is
    ``{table: cfg's fields}``."""

    def init_fn(key):
        return init(key, cfg, sizes.obs_size, sizes.action_size)

    def act_fn(state, obs, actor_state, key, explore):
        return act(state, obs, key, explore), actor_state

    return Learner(
        init=init_fn, act=act_fn, update=update, batch_size=cfg.batch_size, gamma=cfg.gamma,
        learning_starts=cfg.learning_starts,
        is_finite=lambda s: all_finite(params(s)),
        observe=observe if cfg.normalize_obs else None,
        info={table: config_table(cfg)})
