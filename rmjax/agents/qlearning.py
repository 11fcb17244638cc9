"""Tabular Q-learning over (environment cell, RM state), pure JAX and vmappable.

The Q-table is ``f32[num_obs, U, num_actions]`` (``num_obs`` environment cells, ``U``
non-terminal RM states). Observations are either the integer cell index or a one-hot float
vector (the office env's ``obs_env``); :func:`obs_index` takes the argmax of the latter.

API (SPEC 2.3 defaults: optimistic init 2.0, lr 0.5, epsilon 0.1, gamma 0.9):

- ``init(key, spec, config=None) -> QState``; ``spec`` (:class:`TabularSpec`) holds the static
  sizes, ``config`` (:class:`QConfig`) the scalar hyperparameters as array leaves (so seeds
  or sweeps can vmap over them).
- ``act(state, obs_env, rm_state, key, explore) -> int32 action``: epsilon-greedy when
  ``explore`` (a bool, may be traced), greedy otherwise; ties between maximal actions broken
  uniformly at random. Batched inputs are handled (``obs_env [..., O]``, ``rm_state [...]``).
- ``update(state, batch, key) -> (state, metrics)``: the Q-learning update
  ``Q[s,u,a] += lr * (r + gamma * (1 - terminal) * max_a' Q[s',u',a'] - Q[s,u,a])`` for every
  row of ``batch`` (any leading shape, flattened in C order). Rows are applied
  *sequentially* (a ``lax.scan``), exactly as the original code loops over its experiences,
  so rows hitting the same entry, or a row reading an entry an earlier row wrote (a CRM step
  into a wall with an RM self-loop), are handled exactly. ``TabularSpec(sequential=False)``
  instead applies all rows at once (targets from the old table, one scatter-add); that is
  exact when the rows' entries are distinct and no row bootstraps from another row's entry.
- ``greedy_policy(state) -> int32[num_obs, U]``: the first maximal action of each entry.

Which rows to train on is the algorithm (built by ``rmjax.agents.experience``; see
:func:`make_rows`): ``cpb`` the real row, ``crm`` the U counterfactual rows, ``rs`` the real
row with RM-potential shaping, ``crm-rs`` the counterfactual rows with shaping.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from rmjax.agents.experience import Batch, counterfactual_rows, real_row, shape_rewards
from rmjax.errors import UserError
from rmjax.rm.compiled import CompiledRM

ALGORITHMS = ("cpb", "crm", "rs", "crm-rs")


@struct.dataclass
class TabularSpec:
    """Static sizes (shape-changing, never traced)."""

    num_obs: int = struct.field(pytree_node=False)
    num_rm_states: int = struct.field(pytree_node=False)
    num_actions: int = struct.field(pytree_node=False, default=4)
    sequential: bool = struct.field(pytree_node=False, default=True)

    @classmethod
    def from_env(cls, env, **kw) -> "TabularSpec":
        """From a product env (``RMProductEnv``) over a discrete tabular env (office)."""
        return cls(num_obs=int(env.env_observation_size), num_rm_states=int(env.num_rm_states),
                   num_actions=int(env.unwrapped.num_actions), **kw)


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
    q: jax.Array  # f32[num_obs, U, num_actions]
    config: QConfig
    updates: jax.Array  # int32: rows applied so far
    spec: TabularSpec = struct.field(pytree_node=False)


class Metrics(NamedTuple):
    td_abs_mean: jax.Array
    q_mean: jax.Array


def obs_index(obs_env: jax.Array) -> jax.Array:
    """Integer cell of an observation: itself if integer, else argmax over the last axis."""
    obs_env = jnp.asarray(obs_env)
    if jnp.issubdtype(obs_env.dtype, jnp.integer):
        return obs_env.astype(jnp.int32)
    return jnp.argmax(obs_env, axis=-1).astype(jnp.int32)


def init(key: jax.Array, spec: TabularSpec, config: QConfig | None = None) -> QState:
    del key  # deterministic (optimistic constant) initialisation
    config = QConfig.make() if config is None else config
    shape = (spec.num_obs, spec.num_rm_states, spec.num_actions)
    q = jnp.full(shape, 1.0, jnp.float32) * jnp.asarray(config.init_value, jnp.float32)
    return QState(q=q, config=config, updates=jnp.int32(0), spec=spec)


def _argmax_random_ties(q_row: jax.Array, key: jax.Array) -> jax.Array:
    """Uniformly random index among the maxima of the last axis."""
    best = q_row >= jnp.max(q_row, axis=-1, keepdims=True)
    noise = jax.random.uniform(key, q_row.shape)
    return jnp.argmax(jnp.where(best, noise, -1.0), axis=-1).astype(jnp.int32)


def act(state: QState, obs_env: jax.Array, rm_state: jax.Array, key: jax.Array,
        explore: jax.Array | bool = True) -> jax.Array:
    """Epsilon-greedy (``explore``) or greedy action(s), random tie-breaking."""
    s = obs_index(obs_env)
    u = jnp.asarray(rm_state, jnp.int32)
    # The terminal index U has no row; it only occurs transiently (never acted upon).
    q_row = state.q[s, jnp.minimum(u, state.spec.num_rm_states - 1)]
    k_tie, k_eps, k_rand = jax.random.split(key, 3)
    greedy = _argmax_random_ties(q_row, k_tie)
    rand = jax.random.randint(k_rand, greedy.shape, 0, state.spec.num_actions, jnp.int32)
    eps = jnp.where(jnp.asarray(explore), state.config.epsilon, 0.0)
    explore_now = jax.random.uniform(k_eps, greedy.shape) < eps
    return jnp.where(explore_now, rand, greedy)


def _flatten(batch: Batch):
    s = obs_index(batch.obs_env).reshape(-1)
    s2 = obs_index(batch.next_obs_env).reshape(-1)
    n = s.shape[0]
    return (s, jnp.asarray(batch.rm_state, jnp.int32).reshape(n),
            jnp.asarray(batch.action).astype(jnp.int32).reshape(n),
            jnp.asarray(batch.reward, jnp.float32).reshape(n), s2,
            jnp.asarray(batch.next_rm_state, jnp.int32).reshape(n),
            jnp.asarray(batch.terminal).astype(bool).reshape(n))


def _target(q, cfg, r, s2, u2, term, U):
    nxt = jnp.max(q[s2, jnp.minimum(u2, U - 1)], axis=-1)
    return r + cfg.gamma * jnp.where(term | (u2 >= U), 0.0, nxt)


def update(state: QState, batch: Batch, key: jax.Array | None = None) -> tuple[QState, Metrics]:
    """Apply the Q-learning update to every row of ``batch`` (see the module docstring)."""
    del key
    spec, cfg = state.spec, state.config
    U = spec.num_rm_states
    s, u, a, r, s2, u2, term = _flatten(batch)
    if spec.sequential:
        def body(q, row):
            s_, u_, a_, r_, s2_, u2_, t_ = row
            td = _target(q, cfg, r_, s2_, u2_, t_, U) - q[s_, u_, a_]
            return q.at[s_, u_, a_].add(cfg.lr * td), td

        q, td = jax.lax.scan(body, state.q, (s, u, a, r, s2, u2, term))
    else:
        td = _target(state.q, cfg, r, s2, u2, term, U) - state.q[s, u, a]
        q = state.q.at[s, u, a].add(cfg.lr * td)
    new = state.replace(q=q, updates=state.updates + s.shape[0])
    return new, Metrics(td_abs_mean=jnp.mean(jnp.abs(td)), q_mean=jnp.mean(q))


def greedy_policy(state: QState) -> jax.Array:
    """int32[num_obs, U]: the first maximal action of every (cell, RM state)."""
    return jnp.argmax(state.q, axis=-1).astype(jnp.int32)


def make_rows(algorithm: str, transition: dict, crm: dict, action: jax.Array,
              reward: jax.Array, rm: CompiledRM, gamma: float | jax.Array = 0.9) -> Batch:
    """The rows one environment step contributes under ``algorithm`` (see :data:`ALGORITHMS`).

    ``transition`` and ``crm`` are the product wrapper's ``info["transition"]`` and
    ``info["crm"]``; ``reward`` its RM reward. ``cpb``/``rs`` give one row, ``crm``/``crm-rs``
    a ``[U]`` batch. Rows are built by ``rmjax.agents.experience``.
    """
    if algorithm in ("cpb", "rs"):
        rows = real_row(transition, action, reward)
    elif algorithm in ("crm", "crm-rs"):
        rows = counterfactual_rows(transition, crm, action)
    else:
        raise UserError(f"unknown algorithm '{algorithm}': expected one of {list(ALGORITHMS)}")
    if algorithm in ("rs", "crm-rs"):
        rows = shape_rewards(rows, rm.potential, gamma)
    return rows
