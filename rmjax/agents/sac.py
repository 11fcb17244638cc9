"""SAC (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and Applications": twin Q, no value
network, automatic entropy tuning) in pure JAX.

Everything is a pure function of a :class:`SACState` pytree (jit, scan and vmap it over seeds
and over the array-valued hyperparameters of :class:`SACConfig`): a tanh-squashed Gaussian
policy (:func:`squashed_gaussian_log_prob`), twin critics with target copies
(:func:`soft_target`), a learned temperature, one Adam step on each per update in the
paper's order. Defaults are the paper's (Table 1), with DDPG's initialisation and
observation normalisation, and DDPG's and TD3's schedule here (100 steps, 50 updates per
iteration). The losses, the temperature's sign convention and the defaults:
docs/learners.md, "Module notes: sac".
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from rmjax.agents.base import LearnerSpec, Learner, Sizes, Transition, config_from_table
from rmjax.agents.common import (RunningMeanStd, adam, adam_step, as_leaves, check_int,
                                 check_networks, check_number, init_rms,
                                 off_policy_actor_critic, soft_update)
from rmjax.agents.ddpg import CONTINUOUS_RUN_DEFAULTS, normalize_obs, update_obs_normaliser
from rmjax.agents.networks import MLP
from rmjax.agents.td3 import apply_twin_critics, critic_net, init_twin_critics

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


@struct.dataclass
class SACConfig:
    """SAC hyperparameters. Static (shape- or code-changing) fields are hashable metadata;
    the rest are array leaves that a sweep may vmap over."""

    # -- static -------------------------------------------------------------------------------
    hidden: tuple[int, ...] = struct.field(pytree_node=False, default=(256, 256))
    activation: str = struct.field(pytree_node=False, default="relu")
    layer_norm: bool = struct.field(pytree_node=False, default=False)
    batch_size: int = struct.field(pytree_node=False, default=256)  # for the replay
    auto_alpha: bool = struct.field(pytree_node=False, default=True)  # learn the temperature
    normalize_obs: bool = struct.field(pytree_node=False, default=False)
    matmul_dtype: str = struct.field(pytree_node=False, default="float32")
    # the driver makes no update until this many environment steps are stored (0: from the
    # first iteration, as DDPG here)
    learning_starts: int = struct.field(pytree_node=False, default=0)
    # -- array leaves -------------------------------------------------------------------------
    actor_lr: Any = 3e-4
    critic_lr: Any = 3e-4
    alpha_lr: Any = 3e-4
    tau: Any = 0.005
    gamma: Any = 0.99
    init_alpha: Any = 1.0
    target_entropy: Any = None  # None: -action_size
    obs_clip: Any = 5.0

    def __post_init__(self):
        check_networks(self)
        check_int("learning_starts", self.learning_starts, 0)
        if not isinstance(self.auto_alpha, bool):
            raise ValueError(f"auto_alpha must be true or false, got {self.auto_alpha!r}")
        for name in ("actor_lr", "critic_lr", "alpha_lr", "init_alpha", "obs_clip"):
            check_number(name, getattr(self, name), 0.0, low_open=True)
        check_number("tau", self.tau, 0.0, 1.0, low_open=True)
        check_number("gamma", self.gamma, 0.0, 1.0)
        if self.target_entropy is not None:
            check_number("target_entropy", self.target_entropy)


@struct.dataclass
class SACState:
    actor_params: Any
    critic_params: Any  # the twin critics, stacked: every leaf has a leading axis of 2
    target_critic_params: Any
    log_alpha: jax.Array
    actor_opt_state: Any
    critic_opt_state: Any
    alpha_opt_state: Any
    obs_rms: RunningMeanStd
    step: jax.Array  # number of update() calls
    config: SACConfig
    obs_size: int = struct.field(pytree_node=False, default=0)
    action_size: int = struct.field(pytree_node=False, default=0)


class GaussianActor(nn.Module):
    """``(mean, log_std)`` of the pre-squash Gaussian, ``log_std`` clipped to ``[-20, 2]``."""

    hidden: tuple[int, ...]
    action_size: int
    activation: str = "relu"
    layer_norm: bool = False
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = MLP(self.hidden, 2 * self.action_size, self.activation, self.layer_norm,
                matmul_dtype=self.matmul_dtype, name="mlp")(obs)
        mean, log_std = jnp.split(x, 2, axis=-1)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


def _actor(config, action_size: int) -> GaussianActor:
    return GaussianActor(tuple(config.hidden), action_size, config.activation, config.layer_norm,
                         config.matmul_dtype)


def init(key: jax.Array, config: SACConfig, obs_size: int, action_size: int) -> SACState:
    """Fresh learner; ``obs_size`` is the network input size (env obs + U)."""
    config = as_leaves(config)
    k_actor, k_critic = jax.random.split(key)
    obs = jnp.zeros((1, obs_size), jnp.float32)
    act = jnp.zeros((1, action_size), jnp.float32)
    actor_params = _actor(config, action_size).init(k_actor, obs)
    critic_params = init_twin_critics(critic_net(config), k_critic, obs, act)
    log_alpha = jnp.log(jnp.asarray(config.init_alpha, jnp.float32))
    return SACState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=critic_params,
        log_alpha=log_alpha,
        actor_opt_state=adam().init(actor_params),
        critic_opt_state=adam().init(critic_params),
        alpha_opt_state=adam().init(log_alpha),
        obs_rms=init_rms(obs_size),
        step=jnp.asarray(0, jnp.int32),
        config=config,
        obs_size=obs_size,
        action_size=action_size,
    )


def target_entropy(state: SACState) -> jax.Array:
    t = state.config.target_entropy
    return jnp.float32(-state.action_size) if t is None else jnp.asarray(t, jnp.float32)


# -- the squashed Gaussian --------------------------------------------------------------------
def log_one_minus_tanh_sq(u: jax.Array) -> jax.Array:
    """``log(1 - tanh(u)^2)`` computed as ``2 (log 2 - u - softplus(-2u))``."""
    return 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))


def squashed_gaussian_log_prob(u: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """``log pi(tanh(u))`` for the pre-squash sample ``u`` of ``N(mean, exp(log_std))``,
    summed over the last (action) axis."""
    z = (u - mean) * jnp.exp(-log_std)
    log_normal = -0.5 * jnp.square(z) - log_std - 0.5 * math.log(2.0 * math.pi)
    return jnp.sum(log_normal - log_one_minus_tanh_sq(u), axis=-1)


def distribution(state: SACState, obs: jax.Array, params=None):
    """``(mean, log_std)`` of the pre-squash Gaussian for network inputs ``obs``."""
    params = state.actor_params if params is None else params
    return _actor(state.config, state.action_size).apply(params, normalize_obs(state, obs))


def sample_action(state: SACState, obs: jax.Array, key: jax.Array, params=None):
    """``(a, log pi(a|s))``: a reparameterised sample ``a = tanh(mean + std * eps)``."""
    mean, log_std = distribution(state, obs, params)
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    return jnp.tanh(u), squashed_gaussian_log_prob(u, mean, log_std)


def policy(state: SACState, obs: jax.Array, params=None) -> jax.Array:
    """The greedy action ``tanh(mean(s))``."""
    return jnp.tanh(distribution(state, obs, params)[0])


def twin_q(state: SACState, obs: jax.Array, action: jax.Array, params=None) -> jax.Array:
    """``[Q1(s, a), Q2(s, a)]`` (``[2, ...]``) for network inputs ``obs``."""
    params = state.critic_params if params is None else params
    return apply_twin_critics(critic_net(state.config), params, normalize_obs(state, obs), action)


def act(state: SACState, obs: jax.Array, key: jax.Array, explore: bool | jax.Array) -> jax.Array:
    """A policy sample when exploring, else ``tanh(mean)``; ``explore`` may be traced."""
    if explore is False:
        return policy(state, obs)
    mean, log_std = distribution(state, obs)
    sample = jnp.tanh(mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype))
    if explore is True:
        return sample
    return jnp.where(explore, sample, jnp.tanh(mean))


# -- learning ---------------------------------------------------------------------------------
def alpha(state: SACState) -> jax.Array:
    return jnp.exp(state.log_alpha)


def soft_target(state: SACState, reward, next_obs, terminal, key) -> jax.Array:
    """``y = r + gamma * (1 - terminal) * (min_i Q_i'(s', a') - alpha log pi(a'|s'))`` with
    ``a' = sample_action(state, s', key)``."""
    cfg = state.config
    next_action, next_log_prob = sample_action(state, next_obs, key)
    q_next = jnp.min(twin_q(state, next_obs, next_action, state.target_critic_params), axis=0)
    soft_v = q_next - alpha(state) * next_log_prob
    y = reward + cfg.gamma * (1.0 - terminal.astype(jnp.float32)) * soft_v
    return jax.lax.stop_gradient(y)


def alpha_loss(log_alpha: jax.Array, log_prob: jax.Array, entropy_target) -> jax.Array:
    """``-mean(log_alpha * (log pi + target_entropy))`` (``log_prob`` treated as constant)."""
    return -jnp.mean(log_alpha * jax.lax.stop_gradient(log_prob + entropy_target))


def update(state: SACState, batch: Transition,
           key: jax.Array) -> tuple[SACState, dict[str, jax.Array]]:
    """One SAC gradient step on critics, actor and temperature, then the target update.
    ``key`` draws the next-state actions of the target and the actor step's actions."""
    cfg = state.config
    k_target, k_actor = jax.random.split(key)
    obs = batch.obs.astype(jnp.float32)
    next_obs = batch.next_obs.astype(jnp.float32)
    action = batch.action.astype(jnp.float32)
    y = soft_target(state, batch.reward.astype(jnp.float32), next_obs, batch.terminal, k_target)

    def critic_loss_fn(critic_params):
        q = twin_q(state, obs, action, critic_params)  # [2, B]
        return jnp.sum(0.5 * jnp.mean(jnp.square(q - y), axis=-1)), q

    (critic_loss, q), critic_grads = jax.value_and_grad(critic_loss_fn, has_aux=True)(
        state.critic_params)
    critic_params, critic_opt_state = adam_step(state.critic_params, critic_grads,
                                                state.critic_opt_state, cfg.critic_lr)
    a_coef = alpha(state)

    def actor_loss_fn(actor_params):
        a, log_prob = sample_action(state, obs, k_actor, actor_params)
        q_pi = jnp.min(twin_q(state, obs, a, critic_params), axis=0)
        return jnp.mean(a_coef * log_prob - q_pi), log_prob

    (actor_loss, log_prob), actor_grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(
        state.actor_params)
    actor_params, actor_opt_state = adam_step(state.actor_params, actor_grads,
                                              state.actor_opt_state, cfg.actor_lr)

    entropy_target = target_entropy(state)
    t_loss, t_grad = jax.value_and_grad(alpha_loss)(state.log_alpha, log_prob, entropy_target)
    if cfg.auto_alpha:
        log_alpha, alpha_opt_state = adam_step(state.log_alpha, t_grad, state.alpha_opt_state,
                                               cfg.alpha_lr)
    else:
        log_alpha, alpha_opt_state = state.log_alpha, state.alpha_opt_state

    new_state = state.replace(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=soft_update(state.target_critic_params, critic_params, cfg.tau),
        log_alpha=log_alpha,
        actor_opt_state=actor_opt_state,
        critic_opt_state=critic_opt_state,
        alpha_opt_state=alpha_opt_state,
        step=state.step + 1,
    )
    metrics = {
        "critic_loss": critic_loss,
        "actor_loss": actor_loss,
        "alpha": a_coef,
        "alpha_loss": t_loss,
        "entropy": -jnp.mean(log_prob),
        "q_mean": jnp.mean(q),
        "target_mean": jnp.mean(y),
    }
    return new_state, metrics


# -- the learner as the registry knows it -------------------------------------------------------
def config_from_options(options: dict) -> SACConfig:
    """The ``sac`` config table (the ``SACConfig`` fields; ``hidden`` as a list)."""
    return config_from_table(SACConfig, options)


def build(options: dict, sizes: Sizes) -> Learner:
    """SAC for network inputs of ``sizes.obs_size`` and ``sizes.action_size`` actions."""
    return off_policy_actor_critic(
        "sac", config_from_options(options), sizes, init=init, act=act, update=update,
        observe=update_obs_normaliser,
        params=lambda s: (s.actor_params, s.critic_params, s.log_alpha))


def export(state, info: dict, num_actions, action_size: int):
    """``rmjax export``: the Gaussian actor's mean (``tanh-mean``)."""
    from rmjax.agents.export_ops import continuous_actor

    return continuous_actor(state, "tanh-mean", action_size)


LEARNER = LearnerSpec(
    name="sac", table="sac", config_cls=SACConfig, build=build, export=export,
    action_spaces=("continuous",), driver="off-policy",
    schedule=(100, 50),
    task_defaults=dict(CONTINUOUS_RUN_DEFAULTS))
