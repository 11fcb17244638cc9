"""PPO, the clipped-surrogate actor-critic, in pure JAX in the PureJaxRL style: one rollout
per iteration, GAE, then several epochs of shuffled minibatches, all inside the jitted loop
and vmapped over seeds.

Everything is a pure function of a :class:`PPOState` pytree. It runs on the ``on-policy``
driver (:func:`rmjax.train.drivers.make_on_policy`), which hands :func:`update` the whole
rollout of one iteration (``[K, N]``, time-ordered, with ``ended`` and ``terminal``). The
update, the policies (Gaussian or categorical), the defaults (CleanRL's MuJoCo ones) and the
choices made: docs/learners.md, "Module notes: ppo" and "PPO: the on-policy driver".
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct
from jax.scipy.special import log_ndtr

from rmjax.agents.base import (LearnerSpec, Learner, Sizes, Transition, all_finite,
                               config_from_table)
from rmjax.agents.common import (RunningMeanStd, adam, as_leaves, check_activation, check_int,
                                 check_matmul_dtype, check_number, init_rms)
from rmjax.agents.ddpg import CONTINUOUS_RUN_DEFAULTS, normalize_obs, update_obs_normaliser
from rmjax.agents.networks import MLP

LOG_2PI = math.log(2.0 * math.pi)


def _torso_config(value):
    """The ``torso`` table as a :class:`rmjax.agents.conv.ConvConfig` (``None`` stays ``None``)."""
    from rmjax.agents import conv

    return conv.parse_torso(value)


def config_table(cfg) -> dict:
    """An on-policy config (PPO's, A2C's) as its table (JSON-able: the torso as a table)."""
    out = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    if cfg.torso is not None:
        out["torso"] = {"kind": "nature", **dataclasses.asdict(cfg.torso)}
    return out


def check_policy_network(cfg, flags: tuple[str, ...]) -> None:
    """The network fields an on-policy config shares (PPO's, A2C's): ``hidden``, ``torso``,
    ``activation``, ``matmul_dtype``, the true/false ``flags``; parses the torso in place."""
    hidden = cfg.hidden
    if (not isinstance(hidden, tuple)
            or not all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in hidden)):
        raise ValueError(f"hidden must be a list of positive layer widths, got {hidden!r}")
    if not hidden and cfg.torso is None:
        raise ValueError("hidden must not be empty without a conv torso")
    check_activation(cfg.activation)
    check_matmul_dtype(cfg.matmul_dtype)
    for name in flags:
        if not isinstance(getattr(cfg, name), bool):
            raise ValueError(f"{name} must be true or false, got {getattr(cfg, name)!r}")
    object.__setattr__(cfg, "torso", _torso_config(cfg.torso))
    if cfg.torso is not None and cfg.normalize_obs:
        raise ValueError("normalize_obs must be false with a conv torso (the torso scales "
                         "the frame bytes itself)")


@struct.dataclass
class PPOConfig:
    """PPO hyperparameters (defaults and their source: the module doc). Static (shape- or
    code-changing) fields are hashable metadata; the rest are array leaves a sweep may vmap."""

    # -- static -------------------------------------------------------------------------------
    hidden: tuple[int, ...] = struct.field(pytree_node=False, default=(64, 64))
    activation: str = struct.field(pytree_node=False, default="tanh")
    layer_norm: bool = struct.field(pytree_node=False, default=False)
    matmul_dtype: str = struct.field(pytree_node=False, default="float32")
    # the Nature conv torso for frame inputs (an rmjax.agents.conv.ConvConfig table), shared by
    # the actor and the critic; None: the MLPs alone
    torso: Any = struct.field(pytree_node=False, default=None)
    epochs: int = struct.field(pytree_node=False, default=10)  # passes over each rollout
    minibatches: int = struct.field(pytree_node=False, default=32)  # per pass
    normalize_obs: bool = struct.field(pytree_node=False, default=True)
    normalize_reward: bool = struct.field(pytree_node=False, default=True)
    normalize_advantages: bool = struct.field(pytree_node=False, default=True)
    clip_value_loss: bool = struct.field(pytree_node=False, default=True)
    anneal_lr: bool = struct.field(pytree_node=False, default=True)
    # -- array leaves -------------------------------------------------------------------------
    lr: Any = 3e-4
    gamma: Any = 0.99
    gae_lambda: Any = 0.95
    clip_eps: Any = 0.2  # the surrogate's ratio clip (and the value clip)
    vf_coef: Any = 0.5
    ent_coef: Any = 0.0
    max_grad_norm: Any = 0.5
    init_log_std: Any = 0.0  # continuous actions: the log-std vector's initial value
    obs_clip: Any = 10.0  # normalised inputs are clipped to [-obs_clip, obs_clip]
    reward_clip: Any = 10.0  # normalised rewards are clipped to [-reward_clip, reward_clip]

    def __post_init__(self):
        check_policy_network(self, ("layer_norm", "normalize_obs", "normalize_reward",
                                    "normalize_advantages", "clip_value_loss", "anneal_lr"))
        check_int("epochs", self.epochs, 1)
        check_int("minibatches", self.minibatches, 1)
        check_number("lr", self.lr, 0.0, low_open=True)
        check_number("gamma", self.gamma, 0.0, 1.0)
        check_number("gae_lambda", self.gae_lambda, 0.0, 1.0)
        check_number("clip_eps", self.clip_eps, 0.0, low_open=True)
        for name in ("vf_coef", "ent_coef"):
            check_number(name, getattr(self, name), 0.0)
        for name in ("max_grad_norm", "obs_clip", "reward_clip"):
            check_number(name, getattr(self, name), 0.0, low_open=True)
        check_number("init_log_std", self.init_log_std)

    def table(self) -> dict:
        return config_table(self)


@struct.dataclass
class PPOState:
    params: Any  # {"net": actor-critic parameters, "log_std": f32[A] (continuous only)}
    opt_state: Any
    obs_rms: RunningMeanStd  # the network input's (normalize_obs)
    ret_rms: RunningMeanStd  # the discounted return's, scalars (normalize_reward)
    returns: jax.Array  # f32[N]: each environment's discounted return so far
    steps: jax.Array  # f32: environment steps trained on (the lr schedule)
    config: PPOConfig
    obs_size: int = struct.field(pytree_node=False, default=0)
    action_size: int = struct.field(pytree_node=False, default=0)
    num_actions: int | None = struct.field(pytree_node=False, default=None)  # discrete
    total_steps: int | None = struct.field(pytree_node=False, default=None)

    @property
    def discrete(self) -> bool:
        return self.num_actions is not None


# -- networks ---------------------------------------------------------------------------------
class ActorCritic(nn.Module):
    """``(policy outputs [..., outputs], V [...])``: separate actor and critic towers over an
    optional shared torso."""

    hidden: tuple[int, ...]
    outputs: int
    activation: str = "tanh"
    layer_norm: bool = False
    matmul_dtype: str = "float32"
    torso: Any = None

    @nn.compact
    def __call__(self, x: jax.Array):
        if self.torso is not None:
            x = self.torso(x)
        # Separate towers with CleanRL's output gains: 0.01 for the policy, 1 for the value.
        out = MLP(self.hidden, self.outputs, self.activation, self.layer_norm,
                  matmul_dtype=self.matmul_dtype, out_orthogonal_gain=0.01, name="actor")(x)
        value = MLP(self.hidden, 1, self.activation, self.layer_norm,
                    matmul_dtype=self.matmul_dtype, out_orthogonal_gain=1.0, name="critic")(x)
        return out, value[..., 0]


def make_net(config: PPOConfig, outputs: int) -> ActorCritic:
    torso = None
    if config.torso is not None:
        from rmjax.agents import conv

        torso = conv.make_torso(config.torso)
    return ActorCritic(tuple(config.hidden), outputs, config.activation, config.layer_norm,
                       config.matmul_dtype, torso)


def _outputs(state: PPOState) -> int:
    return state.num_actions if state.discrete else state.action_size


def forward(state: PPOState, params, obs: jax.Array):
    """``(policy outputs, V)`` for network inputs ``obs`` (normalised inside)."""
    x = normalize_obs(state, jnp.asarray(obs, jnp.float32))
    return make_net(state.config, _outputs(state)).apply(params["net"], x)


# -- distributions ------------------------------------------------------------------------------
def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    """Log-likelihood of ``action`` (already clipped to ``[-1, 1]``) under ``N(mean, std)``
    clipped to the bounds, summed over the last axis: the density inside, ``log P(x >= 1)``
    at 1 and ``log P(x <= -1)`` at -1 (see the module doc)."""
    std = jnp.exp(log_std)
    z = (action - mean) / std
    inside = -0.5 * jnp.square(z) - log_std - 0.5 * LOG_2PI
    upper = log_ndtr((mean - 1.0) / std)  # P(x >= 1) = Phi((mean - 1) / std)
    lower = log_ndtr((-1.0 - mean) / std)  # P(x <= -1)
    lp = jnp.where(action >= 1.0, upper, jnp.where(action <= -1.0, lower, inside))
    return jnp.sum(lp, axis=-1)


def log_prob(state: PPOState, params, out: jax.Array, action: jax.Array) -> jax.Array:
    if state.discrete:
        logp = jax.nn.log_softmax(out, axis=-1)
        a = jnp.reshape(action, out.shape[:-1]).astype(jnp.int32)
        return jnp.take_along_axis(logp, a[..., None], axis=-1)[..., 0]
    log_std = jnp.broadcast_to(params["log_std"], out.shape)
    return gaussian_log_prob(out, log_std, jnp.asarray(action, jnp.float32))


def entropy(state: PPOState, params, out: jax.Array) -> jax.Array:
    """The policy's entropy per row (continuous: the unclipped Gaussian's)."""
    if state.discrete:
        logp = jax.nn.log_softmax(out, axis=-1)
        return -jnp.sum(jnp.exp(logp) * logp, axis=-1)
    per_dim = params["log_std"] + 0.5 * (LOG_2PI + 1.0)
    return jnp.broadcast_to(jnp.sum(per_dim), out.shape[:-1])


# -- init and acting ----------------------------------------------------------------------------
def _adam():
    """Adam's direction (CleanRL and PureJaxRL: eps 1e-5); lr applied by the caller."""
    return adam(eps=1e-5)


def init(key: jax.Array, config: PPOConfig, obs_size: int, action_size: int,
         num_actions: int | None = None, num_envs: int = 1,
         total_steps: int | None = None) -> PPOState:
    """Fresh learner; ``obs_size`` is the network input size (env obs + U)."""
    config = as_leaves(config)
    outputs = num_actions if num_actions is not None else action_size
    net_params = make_net(config, outputs).init(key, jnp.zeros((1, obs_size), jnp.float32))
    params = {"net": net_params}
    if num_actions is None:
        params["log_std"] = jnp.full((action_size,), config.init_log_std, jnp.float32)
    scalar = RunningMeanStd(mean=jnp.float32(0.0), var=jnp.float32(1.0),
                            count=jnp.float32(1e-4))  # gymnasium's RunningMeanStd start
    return PPOState(params=params, opt_state=_adam().init(params), obs_rms=init_rms(obs_size),
                    ret_rms=scalar, returns=jnp.zeros((num_envs,), jnp.float32),
                    steps=jnp.float32(0.0), config=config, obs_size=obs_size,
                    action_size=action_size, num_actions=num_actions, total_steps=total_steps)


def act(state: PPOState, obs: jax.Array, key: jax.Array, explore: bool | jax.Array) -> jax.Array:
    """Actions for network inputs ``obs [N, D]``: sampled from the policy when exploring,
    else greedy (the mean, clipped; the argmax). ``explore`` may be a Python or traced bool."""
    out, _ = forward(state, state.params, obs)
    if state.discrete:
        greedy = jnp.argmax(out, axis=-1).astype(jnp.int32)
        sample = (None if explore is False
                  else jax.random.categorical(key, out, axis=-1).astype(jnp.int32))
    else:
        greedy = jnp.clip(out, -1.0, 1.0)
        std = jnp.exp(state.params["log_std"])
        sample = (None if explore is False else
                  jnp.clip(out + std * jax.random.normal(key, out.shape, out.dtype), -1.0, 1.0))
    if explore is False:
        return greedy
    if explore is True:
        return sample
    return jnp.where(explore, sample, greedy)


# -- the update ---------------------------------------------------------------------------------
def gae(reward, value, next_value, terminal, ended, gamma, lam, valid=None):
    """GAE(lambda) over a rollout with leading axes ``[K, N]`` in time order (module doc):
    ``(advantages, value targets)``. ``next_value`` is ``V`` of each step's own next state;
    ``terminal`` stops the bootstrap, ``ended`` (terminal or truncated) the sum. ``valid``
    (bool, ``None``: all): a step that is not (a host env's dropped step, which also ends its
    episode) has a zero TD error, so the step before it keeps its one-step estimate."""
    f32 = jnp.float32
    not_term = 1.0 - jnp.asarray(terminal, f32)
    not_end = 1.0 - jnp.asarray(ended, f32)
    delta = reward + gamma * not_term * next_value - value
    if valid is not None:
        delta = jnp.where(valid, delta, 0.0)

    def back(adv_next, x):
        d, cont = x
        adv = d + gamma * lam * cont * adv_next
        return adv, adv

    _, adv = jax.lax.scan(back, jnp.zeros_like(delta[0]), (delta, not_end), reverse=True)
    return adv, adv + value


def _rms_update(rms: RunningMeanStd, x: jax.Array) -> RunningMeanStd:
    """Fold the samples ``x`` (any shape) into scalar running statistics."""
    x = jnp.reshape(x, (-1,)).astype(jnp.float32)
    n = jnp.float32(x.shape[0])
    b_mean = jnp.mean(x)
    b_var = jnp.mean(jnp.square(x - b_mean))
    total = rms.count + n
    delta = b_mean - rms.mean
    mean = rms.mean + delta * n / total
    m2 = rms.var * rms.count + b_var * n + jnp.square(delta) * rms.count * n / total
    return RunningMeanStd(mean=mean, var=m2 / total, count=total)


def scale_rewards(state: PPOState, reward: jax.Array, ended: jax.Array):
    """gymnasium's ``NormalizeReward`` over a rollout ``[K, N]`` (module doc): ``(scaled
    rewards, ret_rms, returns)``."""
    cfg = state.config
    if reward.shape[1:] != state.returns.shape:
        raise ValueError(f"ppo: a rollout of {reward.shape[1:]} environments, but the learner "
                         f"was built for {state.returns.shape} (Sizes.num_envs)")

    def step(g, x):
        r, end = x
        g = cfg.gamma * g + r
        return jnp.where(end, 0.0, g), g

    returns, seen = jax.lax.scan(step, state.returns, (reward, ended))
    ret_rms = _rms_update(state.ret_rms, seen)
    scaled = jnp.clip(reward / jnp.sqrt(ret_rms.var + 1e-8), -cfg.reward_clip, cfg.reward_clip)
    return scaled, ret_rms, returns


def masked_mean(x, mask=None) -> jax.Array:
    """The mean of ``x``, over the rows where ``mask`` (``None``: all) is true."""
    if mask is None:
        return jnp.mean(x)
    m = mask.astype(x.dtype)
    return jnp.sum(x * m) / jnp.maximum(jnp.sum(m), 1.0)


def clipped_surrogate_loss(ratio, advantage, clip_eps, mask=None) -> jax.Array:
    """``-mean(min(rho A, clip(rho, 1 - eps, 1 + eps) A))`` (over ``mask``'s rows)."""
    clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps)
    return -masked_mean(jnp.minimum(ratio * advantage, clipped * advantage), mask)


def value_loss_fn(value, value_old, target, clip_eps, clip: bool = True,
                  mask=None) -> jax.Array:
    """``0.5 mean(max((V - R)^2, (V_clip - R)^2))`` with ``V_clip = V_old + clip(V - V_old,
    -eps, eps)``; ``0.5 mean((V - R)^2)`` when not ``clip`` (over ``mask``'s rows)."""
    if not clip:
        return 0.5 * masked_mean(jnp.square(value - target), mask)
    v_clip = value_old + jnp.clip(value - value_old, -clip_eps, clip_eps)
    return 0.5 * masked_mean(jnp.maximum(jnp.square(value - target), jnp.square(v_clip - target)),
                       mask)


def loss(state: PPOState, params, obs, action, logp_old, value_old, advantage, target,
         mask=None):
    """The PPO loss of one minibatch and its parts (module doc, step 4); ``mask`` (bool
    rows, ``None``: all) leaves out a host env's dropped steps."""
    cfg = state.config
    out, value = forward(state, params, obs)
    logp = log_prob(state, params, out, action)
    log_ratio = logp - logp_old
    ratio = jnp.exp(log_ratio)
    adv = advantage
    if cfg.normalize_advantages:
        mean = masked_mean(adv, mask)
        std = jnp.sqrt(masked_mean(jnp.square(adv - mean), mask))
        adv = (adv - mean) / (std + 1e-8)
    policy_loss = clipped_surrogate_loss(ratio, adv, cfg.clip_eps, mask)
    value_loss = value_loss_fn(value, value_old, target, cfg.clip_eps, cfg.clip_value_loss,
                               mask)
    ent = masked_mean(entropy(state, params, out), mask)
    total = policy_loss + cfg.vf_coef * value_loss - cfg.ent_coef * ent
    parts = {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": ent,
             "approx_kl": masked_mean((ratio - 1.0) - log_ratio, mask),
             "clip_fraction": masked_mean((jnp.abs(ratio - 1.0) > cfg.clip_eps)
                                    .astype(jnp.float32), mask)}
    return total, parts


def current_lr(state: PPOState) -> jax.Array:
    """``lr``, annealed linearly to 0 over the run's environment steps when ``anneal_lr``."""
    cfg = state.config
    if not cfg.anneal_lr or not state.total_steps:
        return jnp.asarray(cfg.lr, jnp.float32)
    frac = jnp.clip(1.0 - state.steps / float(state.total_steps), 0.0, 1.0)
    return (cfg.lr * frac).astype(jnp.float32)


def minibatch_step(state: PPOState, params, opt_state, lr, batch):
    """One Adam step on one minibatch: ``(params, opt_state, metrics)``."""
    cfg = state.config
    (total, parts), grads = jax.value_and_grad(
        lambda p: loss(state, p, *batch), has_aux=True)(params)
    norm = jnp.sqrt(sum(jnp.sum(jnp.square(g)) for g in jax.tree.leaves(grads)))
    scale = jnp.where(norm < cfg.max_grad_norm, 1.0, cfg.max_grad_norm / norm)
    grads = jax.tree.map(lambda g: g * scale, grads)
    updates, opt_state = _adam().update(grads, opt_state)
    params = jax.tree.map(lambda p, u: p - lr * u, params, updates)
    return params, opt_state, dict(parts, loss=total, grad_norm=norm)


def update(state: PPOState, rollout: Transition,
           key: jax.Array) -> tuple[PPOState, dict[str, jax.Array]]:
    """One PPO update on one rollout (``[K, N]`` rows in time order; see the module doc)."""
    cfg = state.config
    f32 = jnp.float32
    obs = rollout.obs.astype(f32)
    K, N = rollout.reward.shape[:2]
    terminal = rollout.terminal.astype(bool)
    ended = terminal if rollout.ended is None else (rollout.ended.astype(bool) | terminal)
    action = rollout.action.astype(jnp.int32) if state.discrete else rollout.action.astype(f32)
    if state.discrete:
        action = jnp.reshape(action, (K, N))

    # 1. what the policy that collected the rollout says about it
    out_old, value_old = forward(state, state.params, obs)
    _, next_value = forward(state, state.params, rollout.next_obs.astype(f32))
    logp_old = log_prob(state, state.params, out_old, action)
    # 2. reward scaling, 3. advantages
    reward = rollout.reward.astype(f32)
    ret_rms, returns = state.ret_rms, state.returns
    if cfg.normalize_reward:
        reward, ret_rms, returns = scale_rewards(state, reward, ended)
    # rows of a host env's dropped steps (weight 0) take no part (gae, the losses, the
    # normaliser)
    valid = None if rollout.weight is None else jnp.reshape(rollout.weight, (K, N)) > 0
    advantage, target = gae(reward, value_old, next_value, terminal, ended, cfg.gamma,
                            cfg.gae_lambda, valid)
    # 4. epochs of shuffled minibatches
    B = K * N
    size = max(1, B // cfg.minibatches)
    count = B // size
    columns = (obs, action, logp_old, value_old, advantage, target)
    if valid is not None:
        columns += (valid,)
    flat = jax.tree.map(lambda x: jnp.reshape(x, (B,) + x.shape[2:]), columns)
    flat = jax.lax.stop_gradient(flat)
    lr = current_lr(state)

    def epoch(carry, k):
        perm = jax.random.permutation(k, B)[:count * size].reshape(count, size)
        batches = jax.tree.map(lambda x: x[perm], flat)

        def one(c, batch):
            params, opt_state, m = minibatch_step(state, c[0], c[1], lr, batch)
            return (params, opt_state), m

        return jax.lax.scan(one, carry, batches)

    (params, opt_state), metrics = jax.lax.scan(
        epoch, (state.params, state.opt_state), jax.random.split(key, cfg.epochs))
    metrics = {k: jnp.mean(v) for k, v in metrics.items()}
    metrics.update(lr=lr, value_mean=jnp.mean(value_old), advantage_mean=jnp.mean(advantage))
    new = state.replace(params=params, opt_state=opt_state, ret_rms=ret_rms, returns=returns,
                        steps=state.steps + f32(B))
    # 5. the normaliser learns the rollout's inputs for the next one
    new = update_obs_normaliser(new, obs, valid)
    return new, metrics


def diagnostics(state: PPOState, actor_state) -> dict:
    out = {"lr": current_lr(state)}
    if not state.discrete:
        out["log_std_mean"] = jnp.mean(state.params["log_std"])
    return out


# -- the learner as the registry knows it -------------------------------------------------------
def config_from_options(options: dict) -> PPOConfig:
    """The ``ppo`` config table (the ``PPOConfig`` fields; ``hidden`` as a list)."""
    return config_from_table(PPOConfig, options)


def build(options: dict, sizes: Sizes) -> Learner:
    """PPO for network inputs of ``sizes.obs_size``: a Gaussian over ``sizes.action_size``
    continuous actions, or a categorical over ``sizes.num_actions`` discrete ones."""
    cfg = config_from_options(options)
    num_envs = int(getattr(sizes, "num_envs", None) or 1)

    def init_fn(key):
        return init(key, cfg, sizes.obs_size, sizes.action_size, sizes.num_actions, num_envs,
                    sizes.total_steps)

    def act_fn(state, obs, actor_state, key, explore):
        return act(state, obs, key, explore), actor_state

    return Learner(
        init=init_fn, act=act_fn, update=update, gamma=cfg.gamma,
        is_finite=lambda s: all_finite(s.params), diagnostics=diagnostics,
        info={"ppo": cfg.table()})


# On-policy: one rollout of ``steps_per_iteration`` steps per environment, then one update
# (its epochs and minibatches are the table's); the DDPG tasks' run settings otherwise.
def export(state, info: dict, num_actions, action_size: int):
    """``rmjax export``: the policy tower (continuous: the Gaussian's mean clipped to
    ``[-1, 1]``; discrete: the argmax of the logits), a conv torso first as DQN's."""
    from rmjax.agents import export_ops as ops

    arrays: dict = {}
    spec: dict = {}
    cfg = state.config
    net = state.params["net"]["params"]
    trunk = ops.torso_ops(net, arrays, cfg.torso) + ops.trunk(
        net["actor"], arrays, len(cfg.hidden), bool(cfg.layer_norm), cfg.activation, "output")
    spec["network"] = {"trunk": trunk, "hidden": list(cfg.hidden),
                       "activation": cfg.activation, "layer_norm": bool(cfg.layer_norm)}
    if state.discrete:
        spec["kind"] = "discrete"
        spec["network"]["output"] = "logits"
        spec["action"] = {"num_actions": int(state.num_actions)}
    else:
        spec["kind"] = "continuous"
        spec["network"]["output"] = "clip"
        spec["action"] = {"size": int(action_size), "low": -1.0, "high": 1.0}
    spec["normaliser"] = ops.normaliser(state, arrays)
    spec["matmul_dtype"] = cfg.matmul_dtype
    return spec, arrays


LEARNER = LearnerSpec(
    name="ppo", table="ppo", config_cls=PPOConfig, build=build, export=export,
    action_spaces=("continuous", "discrete"), driver="on-policy",
    schedule=(2048, 1),
    task_defaults={**CONTINUOUS_RUN_DEFAULTS, "steps_per_iteration": 2048,
                   "updates_per_iteration": 1})
