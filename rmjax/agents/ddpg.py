"""DDPG (Lillicrap et al. 2016) in pure JAX, following OpenAI Baselines' ``ddpg_learner``, the
code the RM paper ran.

Everything is a pure function of a :class:`DDPGState` pytree, so it can be jitted, scanned
and vmapped over seeds and over the array-valued hyperparameters of :class:`DDPGConfig`:
actor and critic networks, targets, Adam, observation normalisation and parameter-space
noise (adapted by the driver's ``adapt`` hook). What follows Baselines, the defaults the RM
code used and every deviation: docs/learners.md, "Module notes: ddpg".
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from rmjax.agents.base import LearnerSpec, Learner, Sizes, Transition, all_finite, config_table
from rmjax.agents.common import (RunningMeanStd, adam, as_leaves, check_activation,
                                 check_matmul_dtype, soft_update)
from rmjax.agents.networks import Actor, Critic, path_names

NOISE_TYPES = ("normal", "adaptive-param", "none")


@struct.dataclass
class DDPGConfig:
    """DDPG hyperparameters. Static (shape- or code-changing) fields are hashable metadata;
    the rest are array leaves that a sweep may vmap over."""

    # -- static -------------------------------------------------------------------------------
    hidden: tuple[int, ...] = struct.field(pytree_node=False, default=(256, 256))
    activation: str = struct.field(pytree_node=False, default="relu")
    layer_norm: bool = struct.field(pytree_node=False, default=False)
    batch_size: int = struct.field(pytree_node=False, default=64)  # for the loop / replay
    noise_type: str = struct.field(pytree_node=False, default="normal")
    normalize_obs: bool = struct.field(pytree_node=False, default=True)
    clip_returns: bool = struct.field(pytree_node=False, default=False)
    # "float32", or "bfloat16": matmul inputs in bfloat16 with float32 accumulation (params,
    # optimiser, biases and activations stay float32); see rmjax.agents.networks.
    matmul_dtype: str = struct.field(pytree_node=False, default="float32")
    # -- array leaves -------------------------------------------------------------------------
    actor_lr: Any = 1e-4
    critic_lr: Any = 1e-3
    tau: Any = 0.01
    gamma: Any = 0.99
    critic_l2: Any = 1e-2
    reward_scale: Any = 1.0
    noise_stddev: Any = 0.2  # Gaussian action noise stddev, and the initial param-noise stddev
    param_noise_desired_stddev: Any = 0.2
    param_noise_adoption: Any = 1.01
    obs_clip: Any = 5.0
    return_min: Any = -math.inf
    return_max: Any = math.inf

    def __post_init__(self):
        if self.noise_type not in NOISE_TYPES:
            raise ValueError(f"noise_type must be one of {NOISE_TYPES}, got {self.noise_type!r}")
        check_activation(self.activation)
        check_matmul_dtype(self.matmul_dtype)

    @classmethod
    def from_noise_string(cls, noise: str, **kwargs) -> "DDPGConfig":
        """Baselines' ``--noise_type``: ``"normal_0.2"``, ``"adaptive-param_0.2"`` or ``"none"``.

        As Baselines, ``adaptive-param_x`` sets both the initial and the desired stddev to x.
        """
        noise = noise.strip()
        if noise == "none":
            return cls(noise_type="none", **kwargs)
        kind, _, value = noise.rpartition("_")
        if kind not in ("normal", "adaptive-param") or not value:
            raise ValueError(f"unknown noise type {noise!r} (normal_X, adaptive-param_X, none)")
        extra = {"noise_stddev": float(value)}
        if kind == "adaptive-param":
            extra["param_noise_desired_stddev"] = float(value)
        extra.update(kwargs)
        return cls(noise_type=kind, **extra)


@struct.dataclass
class DDPGState:
    actor_params: Any
    critic_params: Any
    target_actor_params: Any
    target_critic_params: Any
    actor_opt_state: Any
    critic_opt_state: Any
    param_noise_stddev: jax.Array  # stddev the next perturbed actors are drawn with
    obs_rms: RunningMeanStd
    step: jax.Array  # number of update() calls
    config: DDPGConfig
    obs_size: int = struct.field(pytree_node=False, default=0)
    action_size: int = struct.field(pytree_node=False, default=0)


# -- networks ---------------------------------------------------------------------------------
def _actor(config: DDPGConfig, action_size: int) -> Actor:
    return Actor(tuple(config.hidden), action_size, config.activation, config.layer_norm,
                 config.matmul_dtype)


def _critic(config: DDPGConfig) -> Critic:
    return Critic(tuple(config.hidden), config.activation, config.layer_norm, config.matmul_dtype)


def init(key: jax.Array, config: DDPGConfig, obs_size: int, action_size: int) -> DDPGState:
    """Fresh learner; ``obs_size`` is the network input size (env obs + U)."""
    config = as_leaves(config)
    k_actor, k_critic = jax.random.split(key)
    obs = jnp.zeros((1, obs_size), jnp.float32)
    act = jnp.zeros((1, action_size), jnp.float32)
    actor_params = _actor(config, action_size).init(k_actor, obs)
    critic_params = _critic(config).init(k_critic, obs, act)
    opt = adam()
    state = DDPGState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_actor_params=actor_params,
        target_critic_params=critic_params,
        actor_opt_state=opt.init(actor_params),
        critic_opt_state=opt.init(critic_params),
        param_noise_stddev=jnp.asarray(config.noise_stddev, jnp.float32),
        obs_rms=RunningMeanStd(mean=jnp.zeros((obs_size,), jnp.float32),
                               var=jnp.ones((obs_size,), jnp.float32),
                               count=jnp.asarray(1e-2, jnp.float32)),
        step=jnp.asarray(0, jnp.int32),
        config=config,
        obs_size=obs_size,
        action_size=action_size,
    )
    return state


# -- observation normalisation ------------------------------------------------------------------
def normalize_obs(state: DDPGState, obs: jax.Array) -> jax.Array:
    cfg = state.config
    if not cfg.normalize_obs:
        return obs
    rms = state.obs_rms
    std = jnp.sqrt(jnp.maximum(rms.var, 1e-2))
    return jnp.clip((obs - rms.mean) / std, -cfg.obs_clip, cfg.obs_clip)


def update_obs_normaliser(state: DDPGState, obs: jax.Array,
                          mask: jax.Array | None = None) -> DDPGState:
    """Fold a batch of network inputs ``[..., obs_size]`` into the running statistics; with
    ``mask`` (bool ``[...]``) only the rows where it is true."""
    if not state.config.normalize_obs:
        return state
    x = jnp.reshape(obs, (-1, state.obs_size)).astype(jnp.float32)
    w = jnp.ones(x.shape[:1]) if mask is None else jnp.reshape(mask, (-1,)).astype(jnp.float32)
    n = jnp.sum(w)
    b_mean = jnp.sum(w[:, None] * x, axis=0) / jnp.maximum(n, 1.0)
    b_var = jnp.sum(w[:, None] * jnp.square(x - b_mean), axis=0) / jnp.maximum(n, 1.0)
    rms = state.obs_rms
    total = rms.count + n
    delta = b_mean - rms.mean
    mean = rms.mean + delta * n / total
    m2 = rms.var * rms.count + b_var * n + jnp.square(delta) * rms.count * n / total
    return state.replace(obs_rms=RunningMeanStd(mean=mean, var=m2 / total, count=total))


def network_input(state: DDPGState, obs: jax.Array) -> jax.Array:
    """What DDPG's networks see: ``obs`` normalised (with ``normalize_obs``), then clipped to
    ``[-obs_clip, obs_clip]`` in either case, as Baselines' ``observation_range`` clips even
    the unnormalised inputs (the half-cheetah's root x and fast joint velocities saturate)."""
    cfg = state.config
    if cfg.normalize_obs:
        return normalize_obs(state, obs)
    return jnp.clip(obs, -cfg.obs_clip, cfg.obs_clip)


# -- acting -----------------------------------------------------------------------------------
def policy(state: DDPGState, obs: jax.Array, params=None) -> jax.Array:
    """``mu(s)`` for network inputs ``obs`` (normalised and clipped inside), no noise."""
    params = state.actor_params if params is None else params
    return _actor(state.config, state.action_size).apply(params, network_input(state, obs))


def q_value(state: DDPGState, obs: jax.Array, action: jax.Array, params=None) -> jax.Array:
    params = state.critic_params if params is None else params
    return _critic(state.config).apply(params, network_input(state, obs), action)


def act(state: DDPGState, obs: jax.Array, key: jax.Array, explore: bool | jax.Array,
        perturbed: "PerturbedActors | None" = None) -> jax.Array:
    """Action in ``[-1, 1]^A`` for network inputs ``obs`` (``[..., obs_size]``).

    ``explore`` may be a Python bool (static) or a traced bool. Exploration uses the
    configured noise: Gaussian action noise, or (adaptive-param) the perturbed actors
    ``perturbed``, one per row of ``obs`` (``[N, obs_size]``).
    """
    cfg = state.config
    greedy = policy(state, obs)
    if cfg.noise_type == "none" or explore is False:
        return greedy
    if cfg.noise_type == "normal":
        noisy = greedy + cfg.noise_stddev * jax.random.normal(key, greedy.shape, greedy.dtype)
    else:  # adaptive-param
        if perturbed is None:
            raise ValueError("adaptive-param exploration needs the perturbed actors")
        noisy = jax.vmap(lambda p, x: policy(state, x, p))(perturbed.params, obs)
    noisy = jnp.clip(noisy, -1.0, 1.0)
    if explore is True:
        return noisy
    return jnp.where(explore, noisy, greedy)


# -- parameter noise --------------------------------------------------------------------------
def _perturb(params, stddev: jax.Array, key: jax.Array):
    """``params + N(0, stddev)`` on every leaf except layer norms (Baselines' perturbable vars)."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(params)
    keys = jax.random.split(key, len(leaves))
    out = []
    for (path, leaf), k in zip(leaves, keys):
        if any(name.startswith("layer_norm") for name in path_names(path)):
            out.append(leaf)
        else:
            out.append(leaf + stddev * jax.random.normal(k, leaf.shape, leaf.dtype))
    return jax.tree_util.tree_unflatten(treedef, out)


def perturbed_actor(state: DDPGState, key: jax.Array):
    """A fresh exploration actor's parameters: the current actor plus noise of the current
    stddev (Baselines' ``agent.reset()``)."""
    return _perturb(state.actor_params, state.param_noise_stddev, key)


class PerturbedActors(NamedTuple):
    """One exploration actor per environment, kept from the start of its episode to the end
    (Baselines with one env resamples at every episode end). The parameters themselves are
    kept, not a key to rebuild them: drawing ~70k Gaussians per step would cost more than the
    actor's forward pass, and the perturbation is of the actor as it was at the episode start.
    ``key`` feeds the redraws, so they need no key from the caller."""

    params: Any  # actor parameters with a leading [num_envs] axis
    key: jax.Array


def _draw_actors(state: DDPGState, key: jax.Array, num_envs: int):
    return jax.vmap(lambda k: perturbed_actor(state, k))(jax.random.split(key, num_envs))


def init_perturbed_actors(state: DDPGState, key: jax.Array, num_envs: int) -> PerturbedActors:
    k_draw, k_next = jax.random.split(key)
    return PerturbedActors(_draw_actors(state, k_draw, num_envs), k_next)


def redraw_perturbed_actors(state: DDPGState, actors: PerturbedActors,
                            ended: jax.Array) -> PerturbedActors:
    """A fresh perturbed actor for every environment whose episode ``ended`` (bool[N])."""
    num_envs = ended.shape[0]

    def redraw(carry):
        params, key, _ = carry
        key, k_draw = jax.random.split(key)
        fresh = _draw_actors(state, k_draw, num_envs)
        pick = lambda f, p: jnp.where(ended.reshape((-1,) + (1,) * (p.ndim - 1)), f, p)  # noqa
        return jax.tree.map(pick, fresh, params), key, jnp.bool_(False)

    # A loop of zero or one trips rather than a cond: under vmap (over seeds) a cond would
    # draw on every step; a batched while loop only runs while some seed needs a draw.
    params, key, _ = jax.lax.while_loop(lambda c: c[2], redraw,
                                        (actors.params, actors.key, jnp.any(ended)))
    return PerturbedActors(params, key)


def adapt_param_noise(state: DDPGState, obs_batch: jax.Array,
                      key: jax.Array) -> tuple[DDPGState, jax.Array]:
    """One Baselines ``adapt_param_noise``: perturb a copy with the current stddev, measure the
    action-space distance on ``obs_batch`` (network inputs), scale the stddev by 1/1.01 when
    the distance is above the desired stddev and by 1.01 otherwise. Returns the distance too.
    """
    cfg = state.config
    adaptive = _perturb(state.actor_params, state.param_noise_stddev, key)
    a = policy(state, obs_batch)
    a_tilde = policy(state, obs_batch, adaptive)
    distance = jnp.sqrt(jnp.mean(jnp.square(a - a_tilde)))
    stddev = jnp.where(distance > cfg.param_noise_desired_stddev,
                       state.param_noise_stddev / cfg.param_noise_adoption,
                       state.param_noise_stddev * cfg.param_noise_adoption)
    return state.replace(param_noise_stddev=stddev.astype(jnp.float32)), distance


# -- learning ---------------------------------------------------------------------------------
def critic_l2_penalty(critic_params, coefficient) -> jax.Array:
    """``coefficient * sum ||w||^2 / 2`` over the hidden-layer kernels (tf l2_regularizer)."""
    total = jnp.float32(0)
    for path, leaf in jax.tree_util.tree_flatten_with_path(critic_params)[0]:
        names = path_names(path)
        if names[-1] == "kernel" and any(n.startswith("hidden_") for n in names):
            total = total + jnp.sum(jnp.square(leaf))
    return coefficient * 0.5 * total


def td_target(state: DDPGState, reward, next_obs, terminal) -> jax.Array:
    """``y = r * reward_scale + gamma * (1 - terminal) * Q'(s', mu'(s'))`` (optionally clipped)."""
    cfg = state.config
    next_action = policy(state, next_obs, state.target_actor_params)
    q_next = q_value(state, next_obs, next_action, state.target_critic_params)
    y = reward * cfg.reward_scale + cfg.gamma * (1.0 - terminal.astype(jnp.float32)) * q_next
    if cfg.clip_returns:
        y = jnp.clip(y, cfg.return_min, cfg.return_max)
    return jax.lax.stop_gradient(y)


def update(state: DDPGState, batch: Transition,
           key: jax.Array) -> tuple[DDPGState, dict[str, jax.Array]]:
    """One Baselines ``train()`` + ``update_target_net()`` on ``batch`` (rows of any leading
    size; ``obs``/``next_obs`` are network inputs)."""
    del key  # deterministic; kept for the common learner signature
    cfg = state.config
    obs = batch.obs.astype(jnp.float32)
    next_obs = batch.next_obs.astype(jnp.float32)
    action = batch.action.astype(jnp.float32)
    y = td_target(state, batch.reward.astype(jnp.float32), next_obs, batch.terminal)

    def critic_loss_fn(critic_params):
        q = q_value(state, obs, action, critic_params)
        td = jnp.mean(jnp.square(q - y))
        return td + critic_l2_penalty(critic_params, cfg.critic_l2), (td, q)

    def actor_loss_fn(actor_params):
        return -jnp.mean(q_value(state, obs, policy(state, obs, actor_params)))

    (critic_loss, (td_loss, q)), critic_grads = jax.value_and_grad(
        critic_loss_fn, has_aux=True)(state.critic_params)
    actor_loss, actor_grads = jax.value_and_grad(actor_loss_fn)(state.actor_params)

    opt = adam()
    c_upd, critic_opt_state = opt.update(critic_grads, state.critic_opt_state)
    a_upd, actor_opt_state = opt.update(actor_grads, state.actor_opt_state)
    critic_params = jax.tree.map(lambda p, u: p - cfg.critic_lr * u, state.critic_params, c_upd)
    actor_params = jax.tree.map(lambda p, u: p - cfg.actor_lr * u, state.actor_params, a_upd)

    new_state = state.replace(
        actor_params=actor_params,
        critic_params=critic_params,
        target_actor_params=soft_update(state.target_actor_params, actor_params, cfg.tau),
        target_critic_params=soft_update(state.target_critic_params, critic_params, cfg.tau),
        actor_opt_state=actor_opt_state,
        critic_opt_state=critic_opt_state,
        step=state.step + 1,
    )
    metrics = {
        "critic_loss": critic_loss,
        "td_loss": td_loss,
        "actor_loss": actor_loss,
        "q_mean": jnp.mean(q),
        "target_mean": jnp.mean(y),
    }
    return new_state, metrics


# -- the learner as the registry knows it -------------------------------------------------------
def config_from_options(options: dict) -> DDPGConfig:
    """The ``ddpg`` config table (``DDPGConfig`` fields plus Baselines' ``noise`` string)."""
    opts = dict(options)
    noise = opts.pop("noise", None)
    if "hidden" in opts:
        opts["hidden"] = tuple(opts["hidden"])
    if noise is not None:
        return DDPGConfig.from_noise_string(str(noise), **opts)
    return DDPGConfig(**opts)


def build(options: dict, sizes: Sizes) -> Learner:
    """DDPG for network inputs of ``sizes.obs_size`` and ``sizes.action_size`` actions."""
    cfg = config_from_options(options)
    param_noise = cfg.noise_type == "adaptive-param"

    def init_fn(key):
        return init(key, cfg, sizes.obs_size, sizes.action_size)

    def init_actor_state(state, key, num_envs):
        return init_perturbed_actors(state, key, num_envs) if param_noise else ()

    def act_fn(state, obs, actor_state, key, explore):
        perturbed = actor_state if (param_noise and explore is not False) else None
        return act(state, obs, key, explore, perturbed), actor_state

    def end_episodes(state, actor_state, ended):
        return redraw_perturbed_actors(state, actor_state, ended) if param_noise else actor_state

    def adapt(state, obs, key):
        return adapt_param_noise(state, obs, key)[0]

    def diagnostics(state, actor_state):
        # Gaussian action noise keeps its configured stddev: nothing to track.
        return {"param_noise_stddev": state.param_noise_stddev} if param_noise else {}

    return Learner(
        init=init_fn, act=act_fn, update=update, batch_size=cfg.batch_size, gamma=cfg.gamma,
        is_finite=lambda s: all_finite((s.actor_params, s.critic_params)),
        init_actor_state=init_actor_state, end_episodes=end_episodes,
        observe=update_obs_normaliser if cfg.normalize_obs else None,
        adapt=adapt if param_noise else None, diagnostics=diagnostics,
        info={"ddpg": config_table(cfg)})


# The continuous tasks' run settings (SPEC 2.1: 3M steps; Baselines' schedule of 50 updates
# per 100 steps), shared by the learners that run them as DDPG does (TD3, SAC). Evaluation is
# fine enough to show a success around 100k steps, with a greedy evaluation of several
# episodes at every point (batched, so not several times slower).
CONTINUOUS_RUN_DEFAULTS = {
    "steps": 3_000_000,
    "steps_per_iteration": 100,
    "updates_per_iteration": 50,
    "eval_every": 10_000,
    "eval_episodes": 5,
    "stats_window": 10,
}

# SPEC 2.1: 2 x 256, gamma 0.99, batch 64. The reward_machines code runs Baselines' DDPG with
# its defaults: adaptive parameter noise 0.2 and observation normalisation.
def export(state, info: dict, num_actions, action_size: int):
    """``rmjax export``: the actor ``tanh``."""
    from rmjax.agents.export_ops import continuous_actor

    spec, arrays = continuous_actor(state, "tanh", action_size)
    if not state.config.normalize_obs:  # network_input clips the raw inputs too
        spec["input_clip"] = float(jnp.asarray(state.config.obs_clip))
    return spec, arrays


LEARNER = LearnerSpec(
    name="ddpg", table="ddpg", config_cls=DDPGConfig, build=build, export=export,
    action_spaces=("continuous",), driver="off-policy", extra_keys=("noise",),
    schedule=(100, 50),
    task_defaults={**CONTINUOUS_RUN_DEFAULTS, "ddpg": {"noise": "adaptive-param_0.2"}})
