"""Deterministic grid worlds (office, craft): a cell index stepped through a next-cell table.

:class:`GridEnv` is the brax-style environment both worlds share: the state is the cell, the
observation its one-hot (so the RM product wrapper can append the RM one-hot and network
learners can use it as-is), actions are integers ``0 .. num_actions - 1``, the environment's
own reward is 0 (the RM pays) and it never terminates itself. :func:`cell_label_fn` turns a
per-cell label table into a task's labelling function.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State


class GridEnv(Env):
    """``next_cell[cell, action]`` from a fixed start cell; see the module docstring."""

    discrete_actions = True

    def __init__(self, next_cell: np.ndarray, start_cell: int):
        self.num_cells, self.num_actions = (int(n) for n in np.shape(next_cell))
        self.start_cell = int(start_cell)
        self._next = jnp.asarray(next_cell)

    def _obs(self, cell: jax.Array) -> jax.Array:
        return jax.nn.one_hot(cell, self.num_cells, dtype=jnp.float32)

    def reset(self, rng: jax.Array) -> State:
        del rng  # deterministic start
        cell = jnp.int32(self.start_cell)
        return State(pipeline_state=cell, obs=self._obs(cell), reward=jnp.float32(0),
                     done=jnp.float32(0), metrics={}, info={})

    def step(self, state: State, action: jax.Array) -> State:
        a = jnp.clip(jnp.reshape(jnp.asarray(action), ()).astype(jnp.int32), 0,
                     self.num_actions - 1)
        cell = self._next[state.pipeline_state, a]
        return state.replace(pipeline_state=cell, obs=self._obs(cell), reward=jnp.float32(0),
                             done=jnp.float32(0))

    @property
    def observation_size(self) -> int:
        return self.num_cells

    @property
    def action_size(self) -> int:
        return 1  # one integer component (brax's size of the action vector)

    @property
    def backend(self) -> str:
        return "jax"


def cell_label_fn(label_table: np.ndarray):
    """A task's ``label_fn``: the propositions true on the cell the step reached."""
    labels = jnp.asarray(label_table)

    def label_fn(state: State, action: jax.Array, next_state: State) -> jax.Array:
        return labels[next_state.pipeline_state]

    return label_fn


def no_features(state, action, next_state):
    """A task's ``feature_fn`` when its RMs use no reward features."""
    return {}
