"""TD3 (Fujimoto, van Hoof and Meger 2018) in pure JAX, following the authors' reference code
(``sfujim/TD3``, ``TD3.py``): twin critics, target policy smoothing, delayed policy updates.

Everything is a pure function of a :class:`TD3State` pytree (jit, scan and vmap it over seeds
and over the array-valued hyperparameters of :class:`TD3Config`). The shared pieces (Adam,
target updates, the continuous learner's build) are :mod:`rmjax.agents.common`. The algorithm
step by step, the defaults and the choices made: docs/learners.md, "Module notes: td3" (TD3 is
also the worked example of "Adding a learner").
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from rmjax.agents.base import LearnerSpec, Learner, Sizes, Transition, config_from_table
from rmjax.agents.common import (RunningMeanStd, adam, adam_step, as_leaves, check_int,
                                 check_networks, check_number, init_rms,
                                 off_policy_actor_critic, soft_update)
from rmjax.agents.ddpg import (CONTINUOUS_RUN_DEFAULTS, critic_l2_penalty, normalize_obs,
                               update_obs_normaliser)
from rmjax.agents.networks import Actor, Critic


@struct.dataclass
class TD3Config:
    """TD3 hyperparameters. Static (shape- or code-changing) fields are hashable metadata;
    the rest are array leaves that a sweep may vmap over."""

    # -- static -------------------------------------------------------------------------------
    hidden: tuple[int, ...] = struct.field(pytree_node=False, default=(256, 256))
    activation: str = struct.field(pytree_node=False, default="relu")
    layer_norm: bool = struct.field(pytree_node=False, default=False)
    batch_size: int = struct.field(pytree_node=False, default=100)  # for the replay
    policy_delay: int = struct.field(pytree_node=False, default=2)  # critic updates per actor's
    normalize_obs: bool = struct.field(pytree_node=False, default=False)
    matmul_dtype: str = struct.field(pytree_node=False, default="float32")
    # the driver makes no update until this many environment steps are stored (0: from the
    # first iteration, as DDPG here)
    learning_starts: int = struct.field(pytree_node=False, default=0)
    # -- array leaves -------------------------------------------------------------------------
    actor_lr: Any = 1e-3
    critic_lr: Any = 1e-3
    tau: Any = 0.005
    gamma: Any = 0.99
    exploration_noise: Any = 0.1  # Gaussian action noise stddev while collecting
    policy_noise: Any = 0.2  # target policy smoothing stddev
    noise_clip: Any = 0.5  # ... clipped to [-noise_clip, noise_clip]
    critic_l2: Any = 0.0
    obs_clip: Any = 5.0  # normalised inputs are clipped to [-obs_clip, obs_clip]

    def __post_init__(self):
        check_networks(self)
        check_int("learning_starts", self.learning_starts, 0)
        check_int("policy_delay", self.policy_delay, 1)
        for name in ("actor_lr", "critic_lr"):
            check_number(name, getattr(self, name), 0.0, low_open=True)
        check_number("tau", self.tau, 0.0, 1.0, low_open=True)
        check_number("gamma", self.gamma, 0.0, 1.0)
        for name in ("exploration_noise", "policy_noise", "noise_clip", "critic_l2"):
            check_number(name, getattr(self, name), 0.0)
        check_number("obs_clip", self.obs_clip, 0.0, low_open=True)


@struct.dataclass
class TD3State:
    actor_params: Any
    critic_params: Any  # the twin critics, stacked: every leaf has a leading axis of 2
    target_actor_params: Any
    target_critic_params: Any
    actor_opt_state: Any
    critic_opt_state: Any
    obs_rms: RunningMeanStd
    step: jax.Array  # number of update() calls
    actor_loss: jax.Array  # the loss of the last actor update (0 before the first)
    config: TD3Config
    obs_size: int = struct.field(pytree_node=False, default=0)
    action_size: int = struct.field(pytree_node=False, default=0)


# -- networks (the twin critics are shared with rmjax.agents.sac) --------------------------------
def _actor(config, action_size: int) -> Actor:
    return Actor(tuple(config.hidden), action_size, config.activation, config.layer_norm,
                 config.matmul_dtype)


def critic_net(config) -> Critic:
    return Critic(tuple(config.hidden), config.activation, config.layer_norm, config.matmul_dtype)


def init_twin_critics(critic: Critic, key: jax.Array, obs: jax.Array, action: jax.Array):
    """Two independently initialised critics, stacked on a leading axis of 2."""
    return jax.vmap(lambda k: critic.init(k, obs, action))(jax.random.split(key, 2))


def apply_twin_critics(critic: Critic, params, obs: jax.Array, action: jax.Array) -> jax.Array:
    """``[Q1(s, a), Q2(s, a)]``: shape ``[2, ...]`` for inputs ``[..., D]`` and ``[..., A]``."""
    return jax.vmap(lambda p: critic.apply(p, obs, action))(params)


def first_critic(params):
    """``Q1``'s parameters out of the stacked pair."""
    return jax.tree.map(lambda x: x[0], params)


def init(key: jax.Array, config: TD3Config, obs_size: int, action_size: int) -> TD3State:
    """Fresh learner; ``obs_size`` is the network input size (env obs + U)."""
    config = as_leaves(config)
    k_actor, k_critic = jax.random.split(key)
    obs = jnp.zeros((1, obs_size), jnp.float32)
    act = jnp.zeros((1, action_size), jnp.float32)
    actor_params = _actor(config, action_size).init(k_actor, obs)
    critic_params = init_twin_critics(critic_net(config), k_critic, obs, act)
    return TD3State(
        actor_params=actor_params,
        critic_params=critic_params,
        target_actor_params=actor_params,
        target_critic_params=critic_params,
        actor_opt_state=adam().init(actor_params),
        critic_opt_state=adam().init(critic_params),
        obs_rms=init_rms(obs_size),
        step=jnp.asarray(0, jnp.int32),
        actor_loss=jnp.asarray(0.0, jnp.float32),
        config=config,
        obs_size=obs_size,
        action_size=action_size,
    )


# -- acting -----------------------------------------------------------------------------------
def policy(state: TD3State, obs: jax.Array, params=None) -> jax.Array:
    """``mu(s)`` for network inputs ``obs`` (normalised inside), no noise."""
    params = state.actor_params if params is None else params
    return _actor(state.config, state.action_size).apply(params, normalize_obs(state, obs))


def twin_q(state: TD3State, obs: jax.Array, action: jax.Array, params=None) -> jax.Array:
    """``[Q1(s, a), Q2(s, a)]`` (``[2, ...]``) for network inputs ``obs``."""
    params = state.critic_params if params is None else params
    return apply_twin_critics(critic_net(state.config), params, normalize_obs(state, obs), action)


def act(state: TD3State, obs: jax.Array, key: jax.Array, explore: bool | jax.Array) -> jax.Array:
    """Action in ``[-1, 1]^A``: ``mu(s)``, plus Gaussian noise of stddev ``exploration_noise``
    (then clipped) when exploring. ``explore`` may be a Python bool or a traced bool."""
    greedy = policy(state, obs)
    if explore is False:
        return greedy
    noise = state.config.exploration_noise * jax.random.normal(key, greedy.shape, greedy.dtype)
    noisy = jnp.clip(greedy + noise, -1.0, 1.0)
    if explore is True:
        return noisy
    return jnp.where(explore, noisy, greedy)


# -- learning ---------------------------------------------------------------------------------
def smoothing_noise(config: TD3Config, key: jax.Array, shape) -> jax.Array:
    """Target policy smoothing: ``clip(policy_noise * N(key, shape), -noise_clip, noise_clip)``."""
    eps = config.policy_noise * jax.random.normal(key, shape, jnp.float32)
    return jnp.clip(eps, -config.noise_clip, config.noise_clip)


def td_target(state: TD3State, reward, next_obs, terminal, key) -> jax.Array:
    """``y = r + gamma * (1 - terminal) * min_i Q_i'(s', clip(mu'(s') + eps, -1, 1))``, with the
    smoothing noise ``eps`` of :func:`smoothing_noise` drawn from ``key``."""
    cfg = state.config
    next_mu = policy(state, next_obs, state.target_actor_params)
    next_action = jnp.clip(next_mu + smoothing_noise(cfg, key, next_mu.shape), -1.0, 1.0)
    q_next = jnp.min(twin_q(state, next_obs, next_action, state.target_critic_params), axis=0)
    y = reward + cfg.gamma * (1.0 - terminal.astype(jnp.float32)) * q_next
    return jax.lax.stop_gradient(y)


def update(state: TD3State, batch: Transition,
           key: jax.Array) -> tuple[TD3State, dict[str, jax.Array]]:
    """One reference ``train()`` on ``batch`` (rows of any leading size; ``obs``/``next_obs``
    are network inputs); ``key`` draws the target smoothing noise."""
    cfg = state.config
    obs = batch.obs.astype(jnp.float32)
    next_obs = batch.next_obs.astype(jnp.float32)
    action = batch.action.astype(jnp.float32)
    y = td_target(state, batch.reward.astype(jnp.float32), next_obs, batch.terminal, key)

    def critic_loss_fn(critic_params):
        q = twin_q(state, obs, action, critic_params)  # [2, B]
        td = jnp.sum(jnp.mean(jnp.square(q - y), axis=-1))
        return td + critic_l2_penalty(critic_params, cfg.critic_l2), (td, q)

    (critic_loss, (td_loss, q)), critic_grads = jax.value_and_grad(
        critic_loss_fn, has_aux=True)(state.critic_params)
    critic_params, critic_opt_state = adam_step(state.critic_params, critic_grads,
                                                state.critic_opt_state, cfg.critic_lr)
    step = state.step + 1
    q1_params = first_critic(critic_params)

    def actor_and_targets(_):
        # The actor learns against the critic it just updated (as the reference).
        def actor_loss_fn(actor_params):
            a = policy(state, obs, actor_params)
            q1 = critic_net(cfg).apply(q1_params, normalize_obs(state, obs), a)
            return -jnp.mean(q1)

        loss, grads = jax.value_and_grad(actor_loss_fn)(state.actor_params)
        actor_params, actor_opt_state = adam_step(state.actor_params, grads,
                                                  state.actor_opt_state, cfg.actor_lr)
        return (actor_params, actor_opt_state,
                soft_update(state.target_actor_params, actor_params, cfg.tau),
                soft_update(state.target_critic_params, critic_params, cfg.tau),
                loss.astype(jnp.float32))

    def unchanged(_):
        return (state.actor_params, state.actor_opt_state, state.target_actor_params,
                state.target_critic_params, state.actor_loss)

    delayed = step % cfg.policy_delay == 0
    actor_params, actor_opt_state, target_actor, target_critic, actor_loss = jax.lax.cond(
        delayed, actor_and_targets, unchanged, None)

    new_state = state.replace(
        actor_params=actor_params,
        critic_params=critic_params,
        target_actor_params=target_actor,
        target_critic_params=target_critic,
        actor_opt_state=actor_opt_state,
        critic_opt_state=critic_opt_state,
        step=step,
        actor_loss=actor_loss,
    )
    metrics = {
        "critic_loss": critic_loss,
        "td_loss": td_loss,
        "actor_loss": actor_loss,  # the last actor update's
        "q_mean": jnp.mean(q),
        "target_mean": jnp.mean(y),
    }
    return new_state, metrics


# -- the learner as the registry knows it -------------------------------------------------------
def config_from_options(options: dict) -> TD3Config:
    """The ``td3`` config table (the ``TD3Config`` fields; ``hidden`` as a list)."""
    return config_from_table(TD3Config, options)


def build(options: dict, sizes: Sizes) -> Learner:
    """TD3 for network inputs of ``sizes.obs_size`` and ``sizes.action_size`` actions."""
    return off_policy_actor_critic(
        "td3", config_from_options(options), sizes, init=init, act=act, update=update,
        observe=update_obs_normaliser,
        params=lambda s: (s.actor_params, s.critic_params))


def export(state, info: dict, num_actions, action_size: int):
    """``rmjax export``: the actor ``tanh``."""
    from rmjax.agents.export_ops import continuous_actor

    return continuous_actor(state, "tanh", action_size)


LEARNER = LearnerSpec(
    name="td3", table="td3", config_cls=TD3Config, build=build, export=export,
    action_spaces=("continuous",), driver="off-policy",
    schedule=(100, 50),
    task_defaults=dict(CONTINUOUS_RUN_DEFAULTS))
