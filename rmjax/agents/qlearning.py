"""Tabular Q-learning, pure JAX and vmappable.

The Q-table is ``f32[num_states, num_actions]``; under an RM its states are the product
states ``cell * U + rm_state`` the experience layer builds (the original's ``Q[cell][u][a]``
laid out flat). ``init(key, spec, config)``, ``act`` (epsilon-greedy, ties broken uniformly
at random) and ``update`` (the Q-learning update for every row of a batch, applied in order
as the original loops over its experiences; ``TabularSpec(sequential=False)`` applies them at
once) with SPEC 2.3's defaults (optimistic init 2.0, lr 0.5, epsilon 0.1, gamma 0.9). The
API in full and when the parallel update is exact: docs/learners.md, "Module notes:
qlearning".
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from rmjax.agents.base import Learner, LearnerSpec, Sizes, Transition, all_finite


@struct.dataclass
class TabularSpec:
    """Static sizes (shape-changing, never traced)."""

    num_states: int = struct.field(pytree_node=False)
    num_actions: int = struct.field(pytree_node=False, default=4)
    sequential: bool = struct.field(pytree_node=False, default=True)


@struct.dataclass
class QConfig:
    """Scalar hyperparameters (array leaves)."""

    lr: jax.Array = 0.5
    epsilon: jax.Array = 0.1
    gamma: jax.Array = 0.9
    init_value: jax.Array = 2.0

    @classmethod
    def make(cls, lr=0.5, epsilon=0.1, gamma=0.9, init_value=2.0) -> "QConfig":
        f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return cls(lr=f(lr), epsilon=f(epsilon), gamma=f(gamma), init_value=f(init_value))


@struct.dataclass
class QState:
    q: jax.Array  # f32[num_states, num_actions]
    config: QConfig
    updates: jax.Array  # int32: rows applied so far
    spec: TabularSpec = struct.field(pytree_node=False)


class Metrics(NamedTuple):
    td_abs_mean: jax.Array
    q_mean: jax.Array


def init(key: jax.Array, spec: TabularSpec, config: QConfig | None = None) -> QState:
    del key  # deterministic (optimistic constant) initialisation
    config = QConfig.make() if config is None else config
    shape = (spec.num_states, spec.num_actions)
    q = jnp.full(shape, 1.0, jnp.float32) * jnp.asarray(config.init_value, jnp.float32)
    return QState(q=q, config=config, updates=jnp.int32(0), spec=spec)


def _argmax_random_ties(q_row: jax.Array, key: jax.Array) -> jax.Array:
    """Uniformly random index among the maxima of the last axis."""
    best = q_row >= jnp.max(q_row, axis=-1, keepdims=True)
    noise = jax.random.uniform(key, q_row.shape)
    return jnp.argmax(jnp.where(best, noise, -1.0), axis=-1).astype(jnp.int32)


def act(state: QState, obs: jax.Array, key: jax.Array,
        explore: jax.Array | bool = True) -> jax.Array:
    """Epsilon-greedy (``explore``) or greedy action(s), random tie-breaking."""
    q_row = state.q[jnp.asarray(obs, jnp.int32)]
    k_tie, k_eps, k_rand = jax.random.split(key, 3)
    greedy = _argmax_random_ties(q_row, k_tie)
    rand = jax.random.randint(k_rand, greedy.shape, 0, state.spec.num_actions, jnp.int32)
    eps = jnp.where(jnp.asarray(explore), state.config.epsilon, 0.0)
    explore_now = jax.random.uniform(k_eps, greedy.shape) < eps
    return jnp.where(explore_now, rand, greedy)


def _flatten(batch: Transition):
    s = jnp.asarray(batch.obs, jnp.int32).reshape(-1)
    n = s.shape[0]
    return (s, jnp.asarray(batch.action).astype(jnp.int32).reshape(n),
            jnp.asarray(batch.reward, jnp.float32).reshape(n),
            jnp.asarray(batch.next_obs, jnp.int32).reshape(n),
            jnp.asarray(batch.terminal).astype(bool).reshape(n))


def _target(q, cfg, r, s2, term):
    return r + cfg.gamma * jnp.where(term, 0.0, jnp.max(q[s2], axis=-1))


def update(state: QState, batch: Transition,
           key: jax.Array | None = None) -> tuple[QState, Metrics]:
    """Apply the Q-learning update to every row of ``batch`` (see the module docstring)."""
    del key
    cfg = state.config
    s, a, r, s2, term = _flatten(batch)
    # batch.weight: 0 for rows not to apply (a host env's dropped step); None: all 1
    w = (jnp.ones_like(r) if batch.weight is None
         else jnp.asarray(batch.weight, jnp.float32).reshape(r.shape))
    if state.spec.sequential:
        def body(q, row):
            s_, a_, r_, s2_, t_, w_ = row
            td = _target(q, cfg, r_, s2_, t_) - q[s_, a_]
            return q.at[s_, a_].add(cfg.lr * w_ * td), td

        q, td = jax.lax.scan(body, state.q, (s, a, r, s2, term, w))
    else:
        td = _target(state.q, cfg, r, s2, term) - state.q[s, a]
        q = state.q.at[s, a].add(cfg.lr * w * td)
    applied = jnp.sum(w > 0)
    new = state.replace(q=q, updates=state.updates + applied)
    td_abs = jnp.sum(jnp.where(w > 0, jnp.abs(td), 0.0)) / jnp.maximum(applied, 1)
    return new, Metrics(td_abs_mean=td_abs, q_mean=jnp.mean(q))


def greedy_policy(state: QState) -> jax.Array:
    """int32[num_states]: the first maximal action of every state."""
    return jnp.argmax(state.q, axis=-1).astype(jnp.int32)


# -- the learner as the registry knows it -------------------------------------------------------
class ActingState(NamedTuple):
    """Per-environment acting state when an exploration policy is configured."""

    step: jax.Array  # int32[N]: exploring steps taken (the schedule's clock)
    baseline: jax.Array  # f32[N]: the shifted multinomial's running minimum-Q average


def build(options: dict, sizes: Sizes) -> Learner:
    """Q-learning over ``sizes.obs_size`` discrete states and ``sizes.num_actions`` actions.

    ``options`` are :class:`QConfig`'s fields plus ``exploration``: a table for
    :class:`rmjax.agents.exploration.ExplorationConfig` (``name`` = ``epsilon-greedy``,
    ``softmax`` or ``shifted-multinomial``, and its parameter's schedule). Without it acting
    is epsilon-greedy with the constant ``epsilon`` (the original code).
    """
    from rmjax.agents import exploration

    options = dict(options)
    table = options.pop("exploration", None)
    qcfg = QConfig.make(**options)
    spec = TabularSpec(num_states=int(sizes.obs_size), num_actions=int(sizes.num_actions))
    policy = None
    if table is not None:
        if not isinstance(table, dict):
            raise ValueError(f"exploration must be a table, got {table!r}")
        policy = exploration.ExplorationConfig.from_dict(table)

    def act_fn(state, obs, actor_state, key, explore):
        keys = jax.random.split(key, obs.shape[0])
        if policy is None:
            return jax.vmap(lambda o, k: act(state, o, k, explore))(obs, keys), actor_state
        q_rows = state.q[jnp.asarray(obs, jnp.int32)]  # [N, A]
        if explore is False:
            return jax.vmap(lambda q, k: exploration.select_action(policy, q, k, 0, False))(
                q_rows, keys), actor_state
        baseline = exploration.update_average_minimum(actor_state.baseline, q_rows,
                                                      policy.baseline_decay)
        actions = jax.vmap(lambda q, k, t, b: exploration.select_action(
            policy, q, k, t, explore, b))(q_rows, keys, actor_state.step, baseline)
        return actions, ActingState(actor_state.step + 1, baseline)

    def init_actor_state(state, key, num_envs):
        if policy is None:
            return ()
        return ActingState(jnp.zeros(num_envs, jnp.int32), jnp.zeros(num_envs, jnp.float32))

    def update_fn(state, batch, key):
        state, metrics = update(state, batch, key)
        # The table's mean is read once per chunk (diagnostics), not after every step.
        return state, {"td_abs_mean": metrics.td_abs_mean}

    schedule = None if policy is None else exploration.parameter_schedule(policy)
    param = None if policy is None else exploration.PARAMETERS[policy.name]

    def diagnostics(state, actor_state):
        out = {"q_mean": jnp.mean(state.q)}
        if policy is None:
            out["epsilon"] = state.config.epsilon
        elif schedule is not None:  # every env has taken the same number of steps
            out[param] = schedule(jnp.max(actor_state.step))
        return out

    return Learner(init=lambda key: init(key, spec, qcfg), act=act_fn, update=update_fn,
                   gamma=qcfg.gamma, init_actor_state=init_actor_state,
                   diagnostics=diagnostics,
                   is_finite=lambda s: all_finite(s.q),
                   info={"qlearning": {**{k: float(getattr(qcfg, k)) for k in
                                          ("lr", "epsilon", "gamma", "init_value")},
                                       "exploration": table}})


# The tabular tasks' run settings (also HRM's on them).
TABULAR_RUN_DEFAULTS = {
    "steps": 100_000,
    "steps_per_iteration": 1,
    "updates_per_iteration": 1,
    "eval_points": 50,
    "eval_episodes": 1,
    "stats_window": 100,
    "replay_capacity": 1,
}

def export(state, info: dict, num_actions, action_size: int):
    """``rmjax export``: the Q-table over product states ``cell * U + u``, greedy argmax."""
    from rmjax.agents.export_ops import to_numpy

    q = to_numpy(state.q).astype("float32")
    spec = {"kind": "discrete", "table": {"states": int(q.shape[0]), "actions": int(q.shape[1])},
            "action": {"num_actions": int(q.shape[1])}, "normaliser": None}
    return spec, {"q": q}


LEARNER = LearnerSpec(
    name="qlearning", table="qlearning", config_cls=QConfig, build=build,
    export=export,
    action_spaces=("discrete",), driver="online", obs_kind="index", schedule=(1, 1),
    extra_keys=("exploration",),
    # SPEC 2.3: lr 0.5, epsilon 0.1, optimistic 2.0, gamma 0.9, 1e5 steps; training curves
    # use a running mean over the last 100 episodes (400 for the office round robin).
    task_defaults={**TABULAR_RUN_DEFAULTS, "qlearning": {}})
