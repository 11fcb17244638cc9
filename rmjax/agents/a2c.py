"""A2C: the synchronous form of A3C (Mnih et al. 2016, "Asynchronous Methods for Deep
Reinforcement Learning"), seed 000's learner for its Doom agents. It runs on the ``on-policy``
driver (:func:`rmjax.train.drivers.make_on_policy`): each iteration's rollout of
``steps_per_iteration`` (A3C's ``t_max``) steps of ``num_envs`` environments, collected with
the current policy, gets **one** gradient step (:func:`update`):

    R_t  = r_t + gamma (1 - terminal_t) [V(s'_t) if the episode ended at t or t is the
           rollout's last step, else R_{t+1}]                     (n-step returns, no GAE)
    loss = -mean(log pi(a_t|s_t) A_t) + vf_coef mean((R_t - V(s_t))^2) - ent_coef mean(H_t)
    A_t  = R_t - V(s_t) (no gradient through it; not normalised); no ratio, no clipping

RMSProp (decay 0.99, eps 1e-5 inside the root) or Adam; the gradient's global norm is clipped
only when ``max_grad_norm > 0`` (off by default: seed 000 gives no clip). The returns are
:func:`rmjax.agents.ppo.gae` with lambda 1 (:func:`returns`); the actor-critic network, its
policies (categorical, or the clipped Gaussian), acting and the observation normaliser are
PPO's, read through a state with the same fields. Defaults and their sources: docs/learners.md
(a2c).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from rmjax.agents import ppo
from rmjax.agents.base import LearnerSpec, Learner, Sizes, Transition, all_finite, config_from_table
from rmjax.agents.common import RunningMeanStd, adam, as_leaves, check_number, init_rms
from rmjax.agents.ddpg import CONTINUOUS_RUN_DEFAULTS, update_obs_normaliser

OPTIMIZERS = ("rmsprop", "adam")


@struct.dataclass
class A2CConfig:
    """A2C hyperparameters (sources: docs/learners.md). Static fields are hashable metadata;
    the rest are array leaves a sweep may vmap."""

    # -- static -------------------------------------------------------------------------------
    hidden: tuple[int, ...] = struct.field(pytree_node=False, default=(64, 64))
    activation: str = struct.field(pytree_node=False, default="tanh")
    layer_norm: bool = struct.field(pytree_node=False, default=False)
    matmul_dtype: str = struct.field(pytree_node=False, default="float32")
    # the Nature conv torso (an rmjax.agents.conv.ConvConfig table) shared by both heads
    torso: Any = struct.field(pytree_node=False, default=None)
    optimizer: str = struct.field(pytree_node=False, default="rmsprop")
    normalize_obs: bool = struct.field(pytree_node=False, default=False)
    anneal_lr: bool = struct.field(pytree_node=False, default=False)
    # -- array leaves -------------------------------------------------------------------------
    lr: Any = 1e-4  # seed 000
    gamma: Any = 0.99  # seed 000
    vf_coef: Any = 0.5
    ent_coef: Any = 0.01
    max_grad_norm: Any = 0.0  # 0: no clip
    rms_decay: Any = 0.99
    rms_eps: Any = 1e-5
    reward_scale: Any = 1.0  # rewards are multiplied by it before the returns
    init_log_std: Any = 0.0  # continuous actions: the log-std vector's initial value
    obs_clip: Any = 10.0  # normalize_obs: inputs clipped to [-obs_clip, obs_clip]

    def __post_init__(self):
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        ppo.check_policy_network(self, ("layer_norm", "normalize_obs", "anneal_lr"))
        check_number("lr", self.lr, 0.0, low_open=True)
        check_number("gamma", self.gamma, 0.0, 1.0)
        for name in ("vf_coef", "ent_coef", "max_grad_norm"):
            check_number(name, getattr(self, name), 0.0)
        check_number("rms_decay", self.rms_decay, 0.0, 1.0, high_open=True)
        for name in ("rms_eps", "reward_scale", "obs_clip"):
            check_number(name, getattr(self, name), 0.0, low_open=True)
        check_number("init_log_std", self.init_log_std)

    def table(self) -> dict:
        return ppo.config_table(self)


@struct.dataclass
class A2CState:
    """The fields :mod:`rmjax.agents.ppo`'s network, policy and acting functions read, plus
    the update count."""

    params: Any  # {"net": actor-critic parameters, "log_std": f32[A] (continuous only)}
    opt_state: Any
    obs_rms: RunningMeanStd  # the network input's (normalize_obs)
    steps: jax.Array  # f32: environment steps trained on (the lr schedule)
    updates: jax.Array  # int32: gradient steps taken (one per rollout)
    config: A2CConfig
    obs_size: int = struct.field(pytree_node=False, default=0)
    action_size: int = struct.field(pytree_node=False, default=0)
    num_actions: int | None = struct.field(pytree_node=False, default=None)  # discrete
    total_steps: int | None = struct.field(pytree_node=False, default=None)

    @property
    def discrete(self) -> bool:
        return self.num_actions is not None


def _optimizer(config: A2CConfig):
    """The update direction (lr applied by the caller): RMSProp as A3C (TF's form, eps inside
    the root, as OpenAI Baselines' A2C) or Adam."""
    if config.optimizer == "adam":
        return adam(eps=1e-5)
    return optax.scale_by_rms(decay=config.rms_decay, eps=config.rms_eps, eps_in_sqrt=True)


def init(key: jax.Array, config: A2CConfig, obs_size: int, action_size: int,
         num_actions: int | None = None, total_steps: int | None = None) -> A2CState:
    """Fresh learner; ``obs_size`` is the network input size (env obs + U)."""
    config = as_leaves(config)
    outputs = num_actions if num_actions is not None else action_size
    net_params = ppo.make_net(config, outputs).init(key, jnp.zeros((1, obs_size), jnp.float32))
    params = {"net": net_params}
    if num_actions is None:
        params["log_std"] = jnp.full((action_size,), config.init_log_std, jnp.float32)
    return A2CState(params=params, opt_state=_optimizer(config).init(params),
                    obs_rms=init_rms(obs_size), steps=jnp.float32(0.0),
                    updates=jnp.int32(0), config=config, obs_size=obs_size,
                    action_size=action_size, num_actions=num_actions,
                    total_steps=total_steps)


# -- the update ---------------------------------------------------------------------------------
def returns(reward, value, next_value, terminal, ended, gamma, valid=None):
    """n-step bootstrapped returns ``R [K, N]`` over a rollout in time order (module doc):
    PPO's GAE with lambda 1, whose advantages telescope to ``R_t - V(s_t)`` because a row's
    next state is the next row's state until its episode ends. A truncated episode and the
    rollout's last step bootstrap from ``V(s'_t)``; ``valid`` as in :func:`ppo.gae`."""
    _, target = ppo.gae(reward, value, next_value, terminal, ended, gamma, 1.0, valid)
    return target


def loss(state: A2CState, params, obs, action, target, mask=None):
    """The A2C loss of one rollout's rows and its parts (module doc); ``mask`` (bool rows,
    ``None``: all) leaves out a host env's dropped steps."""
    cfg = state.config
    out, value = ppo.forward(state, params, obs)
    logp = ppo.log_prob(state, params, out, action)
    advantage = jax.lax.stop_gradient(target - value)
    policy_loss = -ppo.masked_mean(logp * advantage, mask)
    value_loss = ppo.masked_mean(jnp.square(target - value), mask)
    ent = ppo.masked_mean(ppo.entropy(state, params, out), mask)
    total = policy_loss + cfg.vf_coef * value_loss - cfg.ent_coef * ent
    return total, {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": ent,
                   "advantage_mean": ppo.masked_mean(advantage, mask)}


def update(state: A2CState, rollout: Transition,
           key: jax.Array) -> tuple[A2CState, dict[str, jax.Array]]:
    """One A2C gradient step on one rollout (``[K, N]`` rows in time order)."""
    del key  # the update is deterministic given the rollout
    cfg = state.config
    f32 = jnp.float32
    obs = rollout.obs.astype(f32)
    K, N = rollout.reward.shape[:2]
    terminal = rollout.terminal.astype(bool)
    ended = terminal if rollout.ended is None else (rollout.ended.astype(bool) | terminal)
    action = rollout.action.astype(jnp.int32) if state.discrete else rollout.action.astype(f32)
    if state.discrete:
        action = jnp.reshape(action, (K, N))
    valid = None if rollout.weight is None else jnp.reshape(rollout.weight, (K, N)) > 0

    _, value = ppo.forward(state, state.params, obs)
    _, next_value = ppo.forward(state, state.params, rollout.next_obs.astype(f32))
    reward = rollout.reward.astype(f32) * cfg.reward_scale
    target = jax.lax.stop_gradient(
        returns(reward, value, next_value, terminal, ended, cfg.gamma, valid))

    (total, parts), grads = jax.value_and_grad(
        lambda p: loss(state, p, obs, action, target, valid), has_aux=True)(state.params)
    norm = jnp.sqrt(sum(jnp.sum(jnp.square(g)) for g in jax.tree.leaves(grads)))
    clip = cfg.max_grad_norm > 0
    scale = jnp.where(clip & (norm > cfg.max_grad_norm),
                      cfg.max_grad_norm / jnp.maximum(norm, 1e-12), 1.0)
    grads = jax.tree.map(lambda g: g * scale, grads)
    lr = ppo.current_lr(state)
    updates, opt_state = _optimizer(cfg).update(grads, state.opt_state)
    params = jax.tree.map(lambda p, u: p - lr * u, state.params, updates)
    metrics = dict(parts, loss=total, grad_norm=norm, lr=lr, value_mean=jnp.mean(value),
                   return_mean=jnp.mean(target))
    new = state.replace(params=params, opt_state=opt_state, steps=state.steps + f32(K * N),
                        updates=state.updates + 1)
    return update_obs_normaliser(new, obs, valid), metrics


def diagnostics(state: A2CState, actor_state) -> dict:
    out = {"lr": ppo.current_lr(state), "updates": state.updates.astype(jnp.float32)}
    if not state.discrete:
        out["log_std_mean"] = jnp.mean(state.params["log_std"])
    return out


# -- the learner as the registry knows it -------------------------------------------------------
def build(options: dict, sizes: Sizes) -> Learner:
    """A2C for network inputs of ``sizes.obs_size``: a categorical over ``sizes.num_actions``
    discrete actions, or PPO's clipped Gaussian over ``sizes.action_size`` continuous ones."""
    cfg = config_from_table(A2CConfig, options)

    def init_fn(key):
        return init(key, cfg, sizes.obs_size, sizes.action_size, sizes.num_actions,
                    sizes.total_steps)

    def act_fn(state, obs, actor_state, key, explore):
        return ppo.act(state, obs, key, explore), actor_state

    return Learner(init=init_fn, act=act_fn, update=update, gamma=cfg.gamma,
                   is_finite=lambda s: all_finite(s.params), diagnostics=diagnostics,
                   info={"a2c": cfg.table()})


# On-policy: a rollout of t_max = 5 steps per environment (A3C's), then one gradient step.
LEARNER = LearnerSpec(
    name="a2c", table="a2c", config_cls=A2CConfig, build=build,
    action_spaces=("discrete", "continuous"), driver="on-policy", schedule=(5, 1),
    task_defaults={**CONTINUOUS_RUN_DEFAULTS, "steps_per_iteration": 5,
                   "updates_per_iteration": 1})
