"""The DQN family in pure JAX: DQN with a target network, Double DQN, dueling heads and
prioritized replay, each a switch of :class:`DQNConfig` (``double``, ``dueling``,
``prioritized``), independent and combinable. Registered as ``dqn`` and ``ddqn`` (the same
module and ``dqn`` table, ``double=True`` by default).

Everything is a pure function of a :class:`DQNState` pytree (jit, scan and vmap over seeds).
The learner acts on and learns from the network input the experience layer builds and knows
nothing of reward machines. It follows OpenAI Baselines' ``deepq``, the code the RM paper
ran; its defaults are the RM code's ``water_environment()``. The network, target, loss,
schedules, defaults and every deviation from Baselines: docs/learners.md, "Module notes: dqn".
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from rmjax.agents import exploration as xp
from rmjax.agents.base import (TD_ABS_KEY, Learner, LearnerSpec, PrioritySpec, Sizes,
                               Transition, all_finite)
from rmjax.agents.common import adam, adam_step, check_activation, check_matmul_dtype, hard_update
from rmjax.agents.networks import ACTIVATIONS, matmul_in, orthogonal

LOSSES = ("huber", "mse")


# -- config -------------------------------------------------------------------------------------
def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _layers(name: str, value, allow_empty: bool) -> tuple[int, ...]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
        raise ValueError(f"{name} must be a list of layer widths, got {value!r}")
    widths = tuple(value)
    if not all(_is_int(w) and w > 0 for w in widths):
        raise ValueError(f"{name} must be a list of positive integers, got {list(widths)!r}")
    if not widths and not allow_empty:
        raise ValueError(f"{name} must have at least one layer")
    return widths


@dataclasses.dataclass(frozen=True)
class DQNConfig:
    """The ``dqn`` config table (see the module doc); invalid values raise ``ValueError``."""

    # network
    hidden: tuple[int, ...] = (1024, 1024, 1024)
    activation: str = "relu"
    layer_norm: bool = False
    head_hidden: tuple[int, ...] = ()  # Baselines' build_q_func ``hiddens`` ([256] there)
    dueling: bool = False
    matmul_dtype: str = "float32"
    # a conv torso before the hidden layers, for frame observations: an
    # rmjax.agents.conv.ConvConfig table (frame_shape, byte_inputs, convs, dense; "kind" =
    # "nature", the only one); None: the MLP alone
    torso: dict | None = None
    # learning
    double: bool = False
    loss: str = "huber"
    huber_delta: float = 1.0
    lr: float = 1e-5
    gamma: float = 0.9
    reward_scale: float = 1.0  # multiplies the reward in the TD target (module doc)
    batch_size: int = 32  # per real transition (the replay scales it by U under CRM)
    target_update_every: int = 100  # updates
    learning_starts: int = 1000  # environment steps
    grad_norm_clip: float | None = 10.0
    # prioritized replay
    prioritized: bool = False
    alpha: float = 0.6
    beta0: float = 0.4
    eps: float = 1e-6
    # exploration
    exploration: dict | None = None  # an rmjax.agents.exploration config table
    exploration_fraction: float = 0.1
    exploration_initial_eps: float = 1.0
    exploration_final_eps: float = 0.01

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen)
        set_("hidden", _layers("hidden", self.hidden, allow_empty=True))
        set_("head_hidden", _layers("head_hidden", self.head_hidden, allow_empty=True))
        check_activation(self.activation)
        check_matmul_dtype(self.matmul_dtype)
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        for k in ("layer_norm", "dueling", "double", "prioritized"):
            if not isinstance(getattr(self, k), bool):
                raise ValueError(f"{k} must be true or false, got {getattr(self, k)!r}")
        for k in ("batch_size", "target_update_every"):
            if not (_is_int(getattr(self, k)) and getattr(self, k) >= 1):
                raise ValueError(f"{k} must be an integer >= 1, got {getattr(self, k)!r}")
        if not (_is_int(self.learning_starts) and self.learning_starts >= 0):
            raise ValueError(f"learning_starts must be an integer >= 0, got "
                             f"{self.learning_starts!r}")
        positive = {"lr": self.lr, "huber_delta": self.huber_delta, "eps": self.eps,
                    "reward_scale": self.reward_scale}
        for k, v in positive.items():
            if not (_is_number(v) and v > 0):
                raise ValueError(f"{k} must be a number > 0, got {v!r}")
        if self.grad_norm_clip is not None and not (_is_number(self.grad_norm_clip)
                                                    and self.grad_norm_clip > 0):
            raise ValueError(f"grad_norm_clip must be a number > 0 (or absent: no clipping), "
                             f"got {self.grad_norm_clip!r}")
        if not (_is_number(self.gamma) and 0 <= self.gamma <= 1):
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma!r}")
        if not (_is_number(self.alpha) and self.alpha >= 0):
            raise ValueError(f"alpha must be a number >= 0, got {self.alpha!r}")
        unit = {"beta0": self.beta0, "exploration_fraction": self.exploration_fraction,
                "exploration_initial_eps": self.exploration_initial_eps,
                "exploration_final_eps": self.exploration_final_eps}
        for k, v in unit.items():
            if not (_is_number(v) and 0 <= v <= 1):
                raise ValueError(f"{k} must be in [0, 1], got {v!r}")
        if self.torso is not None:
            self.torso_config()  # ValueError naming the bad field
        if self.exploration is not None:
            if not isinstance(self.exploration, dict):
                raise ValueError(f"exploration must be a table (name, epsilon/temperature or "
                                 f"schedule, baseline_decay), got {self.exploration!r}")
            xp.ExplorationConfig.from_dict(self.exploration)  # ValueError naming the choices

    def torso_config(self):
        """The conv torso's :class:`rmjax.agents.conv.ConvConfig` (``None`` without one)."""
        from rmjax.agents import conv

        return conv.parse_torso(self.torso)

    @classmethod
    def from_options(cls, options: dict) -> "DQNConfig":
        return cls(**dict(options))

    def exploration_config(self, total_steps: int | None) -> xp.ExplorationConfig:
        """The exploration policy; epsilon-greedy without a schedule gets the linear default
        over ``exploration_fraction * total_steps`` steps."""
        cfg = xp.ExplorationConfig.from_dict(self.exploration or {})
        if cfg.name == "epsilon-greedy" and cfg.schedule is None:
            if total_steps is None:
                raise ValueError("the default epsilon schedule needs the run's total steps")
            cfg = cfg.replace(schedule=xp.ScheduleConfig(
                kind="linear", start=float(self.exploration_initial_eps),
                end=float(self.exploration_final_eps),
                steps_or_rate=int(self.exploration_fraction * total_steps)))
        return xp.validate(cfg)


# -- network ------------------------------------------------------------------------------------
class QNetwork(nn.Module):
    """``Q(s, .)``: an MLP trunk and a Q head (optionally dueling); see the module doc.
    Parameter names: trunk ``hidden_{i}`` (``layer_norm_{i}``), head
    ``action_value_hidden_{j}`` / ``action_value_out``, dueling ``state_value_*``."""

    hidden: tuple[int, ...]
    num_actions: int
    activation: str = "relu"
    layer_norm: bool = False
    head_hidden: tuple[int, ...] = ()
    dueling: bool = False
    matmul_dtype: str = "float32"
    torso: Any = None  # an optional module applied first (the conv torso over frames)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = ACTIVATIONS[self.activation]
        dot = matmul_in(self.matmul_dtype)
        if self.torso is not None:
            x = self.torso(x)
        for i, width in enumerate(self.hidden):
            x = nn.Dense(width, kernel_init=orthogonal(math.sqrt(2.0)),
                         bias_init=nn.initializers.zeros, dot_general=dot,
                         name=f"hidden_{i}")(x)
            if self.layer_norm:
                x = nn.LayerNorm(name=f"layer_norm_{i}")(x)
            x = act(x)

        def head(h, out, prefix):
            for j, width in enumerate(self.head_hidden):
                h = nn.Dense(width, kernel_init=nn.initializers.glorot_uniform(),
                             bias_init=nn.initializers.zeros, dot_general=dot,
                             name=f"{prefix}_hidden_{j}")(h)
                if self.layer_norm:
                    h = nn.LayerNorm(name=f"{prefix}_layer_norm_{j}")(h)
                h = nn.relu(h)  # Baselines' head is ReLU whatever the trunk's activation
            return nn.Dense(out, kernel_init=nn.initializers.glorot_uniform(),
                            bias_init=nn.initializers.zeros, dot_general=dot,
                            name=f"{prefix}_out")(h)

        advantage = head(x, self.num_actions, "action_value")
        if not self.dueling:
            return advantage
        value = head(x, 1, "state_value")
        return dueling_combine(value, advantage)


def dueling_combine(value: jax.Array, advantage: jax.Array) -> jax.Array:
    """``V(s) + A(s, a) - mean_b A(s, b)`` (``value [..., 1]``, ``advantage [..., A]``)."""
    return value + advantage - jnp.mean(advantage, axis=-1, keepdims=True)


def make_network(cfg: DQNConfig, num_actions: int) -> QNetwork:
    from rmjax.agents import conv

    tcfg = cfg.torso_config()
    torso = None if tcfg is None else conv.make_torso(tcfg)
    return QNetwork(tuple(cfg.hidden), int(num_actions), cfg.activation, cfg.layer_norm,
                    tuple(cfg.head_hidden), cfg.dueling, cfg.matmul_dtype, torso)


# -- state --------------------------------------------------------------------------------------
class DQNState(NamedTuple):
    params: Any
    target_params: Any
    opt_state: Any
    updates: jax.Array  # int32: update() calls
    env_steps: jax.Array  # int32: environment steps collected (the exploration schedule's t)


def init(key: jax.Array, cfg: DQNConfig, obs_size: int, num_actions: int) -> DQNState:
    params = make_network(cfg, num_actions).init(key, jnp.zeros((1, obs_size), jnp.float32))
    return DQNState(params=params, target_params=params, opt_state=adam().init(params),
                    updates=jnp.int32(0), env_steps=jnp.int32(0))


# -- learning -----------------------------------------------------------------------------------
def huber(x: jax.Array, delta: float = 1.0) -> jax.Array:
    """Baselines' ``huber_loss``: ``0.5 x^2`` where ``|x| < delta``, else
    ``delta * (|x| - delta / 2)``."""
    ax = jnp.abs(x)
    return jnp.where(ax < delta, 0.5 * jnp.square(x), delta * (ax - 0.5 * delta))


def row_loss(td: jax.Array, cfg: DQNConfig) -> jax.Array:
    return huber(td, cfg.huber_delta) if cfg.loss == "huber" else jnp.square(td)


def td_target(cfg: DQNConfig, net: QNetwork, params, target_params, reward, next_obs,
              terminal) -> jax.Array:
    """``reward_scale * r + gamma * (1 - terminal) * Q'(s', a*)``: ``a*`` the target network's
    greedy action (DQN) or the online network's (``double``); no gradient."""
    q_next_target = net.apply(target_params, next_obs)
    if cfg.double:
        best = jnp.argmax(net.apply(params, next_obs), axis=-1)
        q_next = jnp.take_along_axis(q_next_target, best[..., None], axis=-1)[..., 0]
    else:
        q_next = jnp.max(q_next_target, axis=-1)
    y = cfg.reward_scale * reward + cfg.gamma * (1.0 - terminal.astype(jnp.float32)) * q_next
    return jax.lax.stop_gradient(y)


def clip_by_norm(grads, max_norm):
    """Each leaf scaled to norm at most ``max_norm`` (``tf.clip_by_norm`` per variable)."""
    def clip(g):
        norm = jnp.sqrt(jnp.sum(jnp.square(g)))
        return g * (max_norm / jnp.maximum(norm, max_norm))

    return jax.tree.map(clip, grads)


def _batch(batch: Transition):
    obs = jnp.asarray(batch.obs, jnp.float32)
    lead = obs.shape[:-1]
    n = math.prod(lead)
    obs = obs.reshape(n, obs.shape[-1])
    next_obs = jnp.asarray(batch.next_obs, jnp.float32).reshape(n, -1)
    action = jnp.asarray(batch.action).astype(jnp.int32).reshape(n)
    reward = jnp.asarray(batch.reward, jnp.float32).reshape(n)
    terminal = jnp.asarray(batch.terminal).astype(bool).reshape(n)
    weight = (jnp.ones((n,), jnp.float32) if batch.weight is None
              else jnp.asarray(batch.weight, jnp.float32).reshape(n))
    return obs, action, reward, next_obs, terminal, weight


def update(state: DQNState, batch: Transition, cfg: DQNConfig,
           net: QNetwork) -> tuple[DQNState, dict]:
    """One gradient step on ``batch`` (rows of any leading shape, flattened), then the hard
    target update when ``updates % target_update_every == 0``."""
    obs, action, reward, next_obs, terminal, weight = _batch(batch)
    y = td_target(cfg, net, state.params, state.target_params, reward, next_obs, terminal)

    def loss_fn(params):
        q = net.apply(params, obs)
        q_sa = jnp.take_along_axis(q, action[:, None], axis=-1)[:, 0]
        td = q_sa - y
        return jnp.mean(weight * row_loss(td, cfg)), (td, q_sa)

    (loss, (td, q_sa)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    if cfg.grad_norm_clip is not None:
        grads = clip_by_norm(grads, cfg.grad_norm_clip)
    params, opt_state = adam_step(state.params, grads, state.opt_state, cfg.lr)
    updates = state.updates + 1
    target = hard_update(state.target_params, params, updates % cfg.target_update_every == 0)
    new = state._replace(params=params, target_params=target, opt_state=opt_state,
                         updates=updates)
    metrics = {"loss": loss, "td_abs_mean": jnp.mean(jnp.abs(td)), "q_mean": jnp.mean(q_sa),
               "target_mean": jnp.mean(y)}
    if cfg.prioritized:
        metrics[TD_ABS_KEY] = jnp.abs(td)
    return new, metrics


# -- acting -------------------------------------------------------------------------------------
def q_values(state: DQNState, obs: jax.Array, net: QNetwork) -> jax.Array:
    return net.apply(state.params, jnp.asarray(obs, jnp.float32))


# -- the learner as the registry knows it -------------------------------------------------------
def build(options: dict, sizes: Sizes) -> Learner:
    """DQN over network inputs of ``sizes.obs_size`` and ``sizes.num_actions`` actions."""
    cfg = DQNConfig.from_options(options)
    if not sizes.num_actions:
        raise ValueError("DQN needs a discrete action space")
    net = make_network(cfg, sizes.num_actions)
    xcfg = cfg.exploration_config(sizes.total_steps)
    select = xp.make_policy(xcfg)
    shifted = xcfg.name == "shifted-multinomial"

    def init_fn(key):
        return init(key, cfg, sizes.obs_size, sizes.num_actions)

    def init_actor_state(state, key, num_envs):
        # The shifted multinomial's running average of the minimum Q, per environment, from 0.
        return jnp.zeros((num_envs,), jnp.float32) if shifted else ()

    def act_fn(state, obs, actor_state, key, explore):
        q = q_values(state, obs, net)
        if explore is False:
            return select(q, key, state.env_steps, False), actor_state
        baseline = None
        if shifted:
            baseline = xp.update_average_minimum(actor_state, q, xcfg.baseline_decay)
            if explore is not True:
                baseline = jnp.where(explore, baseline, actor_state)
            actor_state = baseline
        return select(q, key, state.env_steps, explore, baseline), actor_state

    def count_steps(state, n):
        return state._replace(env_steps=state.env_steps + n)

    param = xp.PARAMETERS[xcfg.name]
    param_schedule = xp.parameter_schedule(xcfg)

    def diagnostics(state, actor_state):
        # The exploration parameter acting uses now (epsilon, or softmax's temperature).
        return {} if param is None else {param: param_schedule(state.env_steps)}

    info = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    info["exploration_policy"] = xcfg.name
    return Learner(
        init=init_fn, act=act_fn, update=lambda s, b, k: update(s, b, cfg, net),
        is_finite=lambda s: all_finite(s.params), batch_size=cfg.batch_size, gamma=cfg.gamma,
        init_actor_state=init_actor_state, count_steps=count_steps,
        learning_starts=cfg.learning_starts, diagnostics=diagnostics,
        priorities=(PrioritySpec(cfg.alpha, cfg.beta0, cfg.eps) if cfg.prioritized else None),
        info={"dqn": info})


# The RM code's water_environment() for deepq (see the module doc); the water tasks run it.
WATER = {
    "hidden": [1024, 1024, 1024],
    "activation": "relu",
    "lr": 1e-5,
    "batch_size": 32,
    "learning_starts": 1000,
    "target_update_every": 100,
    "gamma": 0.9,
    "exploration_fraction": 0.1,
    "exploration_final_eps": 0.01,
    "prioritized": False,
}

def export(state, info: dict, num_actions, action_size: int):
    """``rmjax export``: the Q-network (trunk, Q head, the dueling value head), greedy argmax;
    with a conv torso (ViZDoom's frames) its convolutions and dense layer come first."""
    from rmjax.agents import export_ops as ops

    arrays: dict = {}
    cfg = info["dqn"]
    params = state.params["params"]
    trunk = ops.torso_ops(params, arrays, cfg.get("torso")) + ops.trunk(
        params, arrays, len(cfg["hidden"]), bool(cfg["layer_norm"]), cfg["activation"], None)
    heads = {}
    for prefix in ("action_value", "state_value") if cfg["dueling"] else ("action_value",):
        names = [(f"{prefix}_hidden_{j}", f"{prefix}_layer_norm_{j}" if cfg["layer_norm"] else None)
                 for j in range(len(cfg["head_hidden"]))] + [(f"{prefix}_out", None)]
        heads[prefix] = ops.mlp_ops(params, arrays, names, None, "relu")  # Baselines' ReLU head
    spec = {"kind": "discrete",
            "network": {"trunk": trunk, "heads": heads,
                        "output": "dueling-q" if cfg["dueling"] else "q",
                        "hidden": list(cfg["hidden"]), "activation": cfg["activation"],
                        "layer_norm": bool(cfg["layer_norm"]),
                        "head_hidden": list(cfg["head_hidden"]), "dueling": cfg["dueling"]},
            "action": {"num_actions": int(num_actions)}, "normaliser": None,
            "matmul_dtype": cfg["matmul_dtype"]}
    return spec, arrays


LEARNER = LearnerSpec(
    name="dqn", table="dqn", config_cls=DQNConfig, build=build, export=export,
    action_spaces=("discrete",), driver="off-policy", obs_kind="vector", schedule=(1, 1),
    task_defaults={
        # SPEC 2.4 / the RM code's run_water.sh: 2M steps, gamma 0.9; one update per step;
        # replay 50k steps (times U under CRM, scale_with_rm_states).
        "steps": 2_000_000,
        "steps_per_iteration": 1,
        "updates_per_iteration": 1,
        "replay_capacity": 50_000,
        # Water episodes are 600 steps and start from the map's state every time: one greedy
        # episode per evaluation point is the policy's return (ties aside), every 10k steps
        # (200 points). The training curve averages the last 100 episodes (Baselines'
        # "mean 100 episode reward"; the round robin cycles its 10 tasks within them).
        "eval_every": 10_000,
        "eval_episodes": 1,
        "stats_window": 100,
        "dqn": dict(WATER),
    })
