"""Experiences for learners: the real row, the counterfactual (CRM) rows, and RS shaping.

A :class:`Batch` keeps the environment observation and the RM state apart; the learner's view
of it (a network input or a product-state index) is built by :mod:`rmjax.experience`. ``terminal`` marks rows whose target must not bootstrap: the RM
reached its terminal (goal or fall-off) or the environment terminated. A time-limit
truncation is *not* terminal.

Counterfactual rows come from one gather over all RM states (``CompiledRM.step_all``, already
computed by the product wrapper as ``info["crm"]``), never a Python loop over states. This
module builds them all: a step's U rows (:func:`counterfactual_rows`), the rows of sampled
(step, RM state) pairs rebuilt from a stored ground transition (:func:`ground_rows`), and the
reachable filter (:func:`reachable`, recorded by the product wrapper as ``crm_valid``;
:func:`crm_rows_kept` for a replay, :func:`row_weights` for an online learner).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp

from rmjax.rm.compiled import CompiledRM

VALID = "crm_valid"  # transition field: bool[U], the reachable counterfactual rows (reachable)
TAGS = "tags"  # ground replay field: the stored rows' tags (rmjax.experience.replay)


class Transition(NamedTuple):
    """A batch of experiences as a learner sees them (any leading shape)."""

    obs: jax.Array  # f32[..., D] network input, or int32[...] state index
    action: jax.Array  # f32[..., A], or int32[...] for discrete actions
    reward: jax.Array  # f32[...]
    next_obs: jax.Array
    terminal: jax.Array  # bool[...]: the target must not bootstrap
    # f32[...] importance-sampling weights of the rows (prioritized replay); from the online
    # and on-policy drivers, 0 on a host env's dropped steps (not to be applied); None: all 1
    weight: jax.Array | None = None
    # bool[...]: on-policy rollouts ([K, N] in time order): the episode ended after this row
    # (terminal, or truncated by the time limit); None elsewhere
    ended: jax.Array | None = None


class Batch(NamedTuple):
    obs_env: jax.Array  # [..., O] (or int cell index for tabular envs)
    rm_state: jax.Array  # int32[...]
    action: jax.Array  # [..., A] float, or int32[...] for discrete actions
    reward: jax.Array  # f32[...]
    next_obs_env: jax.Array
    next_rm_state: jax.Array  # int32[...]
    terminal: jax.Array  # bool[...]: no bootstrap
    # Per-row values that ride along through the replay (None: none). Abstract-MDP shaping
    # stores each row's abstract states and action category here
    # (:class:`rmjax.experience.abstract.RowTags`) to shape the row when it is sampled.
    tags: Any = None


def real_row(transition: dict, action: jax.Array, reward: jax.Array) -> Batch:
    """The experience the agent actually had (CPB trains on this row only)."""
    return Batch(
        obs_env=transition["obs_env"],
        rm_state=transition["rm_state"],
        action=action,
        reward=reward,
        next_obs_env=transition["next_obs_env"],
        next_rm_state=transition["next_rm_state"],
        terminal=transition["terminated"],
    )


def counterfactual_rows(transition: dict, crm: dict, action: jax.Array) -> Batch:
    """All U counterfactual rows of one step (row ``u`` pretends the RM was in state ``u``).

    ``crm`` is the wrapper's ``info["crm"]`` (``step_all`` of this step's label). Shapes gain a
    leading ``[U]`` axis; vmap over steps for a batch of transitions.
    """
    num_states = crm["next_state"].shape[-1]
    chex.assert_shape([crm["reward"], crm["done"]], (num_states,))  # one step, every RM state
    tile = lambda x: jnp.broadcast_to(x, (num_states,) + jnp.shape(x))  # noqa: E731
    return Batch(
        obs_env=tile(transition["obs_env"]),
        rm_state=jnp.arange(num_states, dtype=jnp.int32),
        action=tile(action),
        reward=crm["reward"],
        next_obs_env=tile(transition["next_obs_env"]),
        next_rm_state=crm["next_state"],
        terminal=crm["done"] | transition["env_terminated"],
    )


def expand_ground(rm: CompiledRM, rm_state: jax.Array, obs_env, action, next_obs_env,
                  label, features, env_terminated) -> Batch:
    """Rebuild a row for RM state ``rm_state`` from a stored ground transition (one gather)."""
    step = rm.step(rm_state, label, features)
    return Batch(
        obs_env=obs_env,
        rm_state=rm_state,
        action=action,
        reward=step.reward,
        next_obs_env=next_obs_env,
        next_rm_state=step.next_state,
        terminal=step.done | env_terminated,
    )


def ground_rows(rm: CompiledRM, u: jax.Array, g: dict, counterfactual: bool) -> Batch:
    """The rows for RM states ``u`` of gathered ground replay slots ``g`` (with their tags:
    under CRM ``g`` holds one per RM state, and the drawn state's is returned)."""
    batch = expand_ground(rm, u, g["obs_env"], g["action"], g["next_obs_env"], g["label"],
                          g["features"], g["env_terminated"])
    if TAGS not in g:
        return batch
    tags = g[TAGS]
    if counterfactual:  # [n, U, ...]: the drawn RM state's
        tags = jax.tree.map(lambda x: jax.vmap(lambda row, i: row[i])(x, u), tags)
    return batch._replace(tags=tags)


# -- the reachable filter (the original's RewardMachineWrapper) ----------------------------------
def reachable(rm: CompiledRM, prev_label: jax.Array, first_step: jax.Array) -> jax.Array:
    """bool[U]: the counterfactual rows of a step that the original code keeps, recorded as
    ``transition["crm_valid"]``: the row for state ``u`` only if some RM state moves to ``u``
    under the *previous* step's label (so that ``u`` could be the RM state now); every state
    on an episode's first step. The real row is always among them."""
    return first_step | rm.reachable(prev_label)


def real_steps(transitions: dict) -> jax.Array | None:
    """bool[...]: the steps that are real transitions, ``None`` when all are (no
    ``crm_valid`` recorded). A real step always has a valid counterfactual row (its own RM
    state is reached by the previous one's); a host environment's dropped step (its worker
    failed, ``rmjax.hostenv.task``) has none, and no algorithm learns from it."""
    if VALID not in transitions:
        return None
    return jnp.any(transitions[VALID], axis=-1)


def crm_rows_kept(transitions: dict, real: jax.Array | None,
                  reachable_only: bool) -> jax.Array | None:
    """bool[n * U]: which of the flattened steps' U counterfactual rows a replay stores
    (``None``: all): the reachable ones (``crm_valid``) with the filter, else every row of a
    real step."""
    if reachable_only:
        return jnp.reshape(transitions[VALID], (-1,))
    if real is None:
        return None
    U = transitions[VALID].shape[-1]
    return jnp.repeat(real, U)


def row_weights(transition: dict, *, counterfactual: bool, reachable_only: bool,
                drops_steps: bool) -> jax.Array | None:
    """f32 weights of the rows an online or on-policy learner is given from ``transition``
    (leading axes as its, ``[..., U]`` when ``counterfactual``; weight 0: not applied), or
    ``None`` (every row counts, the learner's arithmetic unchanged):

    - counterfactual rows with ``reachable_only``: the reachable filter (``crm_valid``: every
      state on an episode's first step, none on a dropped step);
    - ``drops_steps`` (a host env): 1 on a real step's rows, 0 on a dropped step's (its
      worker failed: no transition exists);
    - otherwise ``None``, as where no ``crm_valid`` is recorded."""
    if counterfactual and reachable_only:
        return None if VALID not in transition else transition[VALID].astype(jnp.float32)
    real = real_steps(transition) if drops_steps else None
    if real is None:
        return None
    w = real.astype(jnp.float32)
    if counterfactual:
        w = jnp.broadcast_to(w[..., None], w.shape + (transition[VALID].shape[-1],))
    return w


def shape_rewards(batch: Batch, potential: jax.Array, gamma: float | jax.Array) -> Batch:
    """Potential-based shaping over the RM (RS): ``r + gamma * Phi(u') - Phi(u)``.

    ``Phi(u') = 0`` when the row is terminal (Ng et al. 1999), so shaping never changes which
    policy is optimal. ``potential`` is ``CompiledRM.potential`` (``Phi = V``, see SPEC 1.2).
    """
    phi = potential[batch.rm_state]
    phi_next = jnp.where(batch.terminal, 0.0, potential[batch.next_rm_state])
    return batch._replace(reward=batch.reward + gamma * phi_next - phi)
