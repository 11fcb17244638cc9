"""Experiences for learners: the real row, the counterfactual (CRM) rows, and RS shaping.

A :class:`Batch` keeps the environment observation and the RM state apart; the learner's view
of it (a network input or a product-state index) is built by :mod:`rmjax.experience`. ``terminal`` marks rows whose target must not bootstrap: the RM
reached its terminal (goal or fall-off) or the environment terminated. A time-limit
truncation is *not* terminal.

Counterfactual rows come from one gather over all RM states (``CompiledRM.step_all``, already
computed by the product wrapper as ``info["crm"]``), never a Python loop over states.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp

from rmjax.rm.compiled import CompiledRM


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


def shape_rewards(batch: Batch, potential: jax.Array, gamma: float | jax.Array) -> Batch:
    """Potential-based shaping over the RM (RS): ``r + gamma * Phi(u') - Phi(u)``.

    ``Phi(u') = 0`` when the row is terminal (Ng et al. 1999), so shaping never changes which
    policy is optimal. ``potential`` is ``CompiledRM.potential`` (``Phi = V``, see SPEC 1.2).
    """
    phi = potential[batch.rm_state]
    phi_next = jnp.where(batch.terminal, 0.0, potential[batch.next_rm_state])
    return batch._replace(reward=batch.reward + gamma * phi_next - phi)
