"""The compiled reward machine: dense arrays that every other layer steps with one gather.

Index conventions (shared by the whole code base):
- Non-terminal RM states are numbered ``0 .. U-1`` (``CompiledRM.num_states == U``).
- Index ``U`` is the single absorbing *terminal* state: every terminal state of the source
  RM and every fall-off (a label that matches no edge) goes there. ``next_state[U, :] == U``
  and every reward out of ``U`` is 0, so stepping never needs a branch.
- A label is an int32 bitmask over ``CompiledRM.props`` (bit ``i`` set iff ``props[i]``
  holds), so the label axis has ``2**P`` entries.
- Rewards are ``reward_const[u, l] + reward_weights[u, l] @ features`` where ``features`` is
  a float32 vector ordered as ``CompiledRM.feature_names`` (e.g. ``("control", "forward")``),
  supplied by the environment for each step.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

MAX_PROPS = 16  # beyond this a dense [U, 2^P] table stops being sensible


class RMStep(NamedTuple):
    """Result of stepping an RM (scalars from ``step``, ``[U]`` arrays from ``step_all``)."""

    next_state: jax.Array  # int32
    reward: jax.Array  # float32
    done: jax.Array  # bool: the RM reached its terminal (goal or fall-off)
    fell_off: jax.Array  # bool: no edge matched the label


@struct.dataclass
class CompiledRM:
    next_state: jax.Array  # int32[U+1, 2^P]
    reward_const: jax.Array  # float32[U+1, 2^P]
    reward_weights: jax.Array  # float32[U+1, 2^P, F]
    falls_off: jax.Array  # bool[U+1, 2^P]
    is_terminal: jax.Array  # bool[U+1]
    potential: jax.Array  # float32[U+1], RS potential Phi(u) = V(u) (0 at the terminal)
    initial_states: jax.Array  # int32[T]: one initial state per task (T=1 for a single RM)
    # Static metadata (not traced).
    props: tuple[str, ...] = struct.field(pytree_node=False, default=())
    state_names: tuple[str, ...] = struct.field(pytree_node=False, default=())  # len U
    feature_names: tuple[str, ...] = struct.field(pytree_node=False, default=())

    @property
    def num_states(self) -> int:
        """U: the number of non-terminal states (the size of the one-hot observation)."""
        return self.next_state.shape[0] - 1

    @property
    def terminal_index(self) -> int:
        return self.num_states

    @property
    def num_labels(self) -> int:
        return self.next_state.shape[1]

    @property
    def initial_state(self) -> jax.Array:
        return self.initial_states[0]

    def reward_of(self, u: jax.Array, label: jax.Array, features: jax.Array | None) -> jax.Array:
        r = self.reward_const[u, label]
        if features is not None and self.reward_weights.shape[-1] > 0:
            r = r + jnp.sum(self.reward_weights[u, label] * features, axis=-1)
        return r

    def step(self, u: jax.Array, label: jax.Array, features: jax.Array | None = None) -> RMStep:
        """One RM transition for the visited state ``u`` (scalar or batched, same shapes)."""
        nxt = self.next_state[u, label]
        return RMStep(
            next_state=nxt,
            reward=self.reward_of(u, label, features),
            done=self.is_terminal[nxt],
            fell_off=self.falls_off[u, label],
        )

    def step_all(self, label: jax.Array, features: jax.Array | None = None) -> RMStep:
        """The transition of every non-terminal state ``0..U-1`` for one label: the CRM rows.

        ``label`` is a scalar; results have shape ``[U]``. vmap it for a batch of labels.
        """
        us = jnp.arange(self.num_states)
        return self.step(us, jnp.broadcast_to(label, us.shape), features)

    def reachable(self, label: jax.Array) -> jax.Array:
        """bool[U]: the non-terminal states that some non-terminal state moves to under
        ``label`` (scalar; vmap it for a batch). One gather plus a ``[U, U]`` comparison."""
        U = self.num_states
        successors = self.next_state[:U, label]
        return jnp.any(successors[:, None] == jnp.arange(U), axis=0)

    def one_hot(self, u: jax.Array) -> jax.Array:
        """One-hot of ``u`` over the U non-terminal states (all zeros at the terminal)."""
        return jax.nn.one_hot(u, self.num_states, dtype=jnp.float32)
