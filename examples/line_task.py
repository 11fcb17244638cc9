"""A user task in one file: an agent on a line of cells and a reward machine over two labels.

rmjax loads it by import path, without registering anything::

    rmjax env show examples/line_task.py:make_task
    rmjax train examples/line_task.py:make_task --algo crm --seeds 2 --steps 20000
    rmjax train examples/line_task.py:make_task --set env_options.length=11 \\
        --set env_options.rm=my_other.rm

and in an experiment file, ``env = "examples/line_task.py:make_task"`` (see docs/tasks.md).

What a task is (:class:`rmjax.envs.Task`): a brax-style environment (``reset(rng)`` and
``step(state, action)`` returning a ``brax.envs.base.State``, pure JAX so that it jits and
vmaps), a labelling function (which propositions hold after a step), a feature function
(reward terms an RM may weight; none here), the compiled RM and the episode length. The RM
pays the reward; the environment's own reward is ignored.

- Cells ``0 .. length-1``; the agent starts in the middle. Actions: discrete, ``0`` left,
  ``1`` right (a move off the end stays put). Observation: the one-hot of the cell (tabular
  learners read the cell back with ``argmax``).
- Labels: ``left`` on cell 0, ``right`` on the last cell.
- RM: ``line_task.rm`` next to this file (walk right, then back left, reward 1), or any RM
  over ``left`` and ``right`` given as option ``rm`` (a file in either format, or a list of
  files for a round robin).
"""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from rmjax.envs import Task, task_options

HERE = pathlib.Path(__file__).resolve().parent
RM_FILE = HERE / "line_task.rm"
PROP_NAMES = ("left", "right")
LENGTH = 7
EPISODE_LENGTH = 50


class LineEnv(Env):
    """The line of cells; ``State.pipeline_state`` is the int32 cell."""

    num_actions = 2  # discrete actions: rmjax's learners for discrete actions apply
    discrete_actions = True

    def __init__(self, length: int = LENGTH):
        self.length = int(length)
        self.start = self.length // 2

    def _obs(self, cell):
        return jax.nn.one_hot(cell, self.length, dtype=jnp.float32)

    def reset(self, rng: jax.Array) -> State:
        cell = jnp.int32(self.start)
        return State(pipeline_state=cell, obs=self._obs(cell), reward=jnp.float32(0),
                     done=jnp.float32(0), metrics={}, info={})

    def step(self, state: State, action: jax.Array) -> State:
        a = jnp.clip(jnp.reshape(jnp.asarray(action), ()).astype(jnp.int32), 0, 1)
        cell = jnp.clip(state.pipeline_state + 2 * a - 1, 0, self.length - 1)
        return state.replace(pipeline_state=cell, obs=self._obs(cell), reward=jnp.float32(0),
                             done=jnp.float32(0))

    @property
    def observation_size(self) -> int:
        return self.length

    @property
    def action_size(self) -> int:
        return 1  # one integer component

    @property
    def backend(self) -> str:
        return "jax"


def make_label_fn(length: int):
    def label_fn(state: State, action: jax.Array, next_state: State) -> jax.Array:
        cell = next_state.pipeline_state
        return jnp.stack([cell == 0, cell == length - 1])  # in PROP_NAMES order

    return label_fn


def feature_fn(state: State, action: jax.Array, next_state: State):
    return {}  # no environment-dependent reward terms: the RM's rewards are constants


def make_task(rm=None, length: int = LENGTH, episode_length: int = EPISODE_LENGTH) -> Task:
    """The line task; the keywords are its ``env_options``."""
    if isinstance(length, bool) or not isinstance(length, int) or length < 3:
        raise ValueError(f"length must be an integer >= 3, got {length!r}")
    # The rm option as every built-in task reads it: a file (either format), a list of files
    # (a round robin), or None for the default file; checked against the labels.
    compiled, sources = task_options.task_rm("line", rm if rm is not None else str(RM_FILE),
                                             (), PROP_NAMES, "the line task")
    return Task(
        name="line",
        env=LineEnv(length),
        prop_names=PROP_NAMES,
        label_fn=make_label_fn(length),
        feature_fn=feature_fn,
        rm=compiled,
        episode_length=int(episode_length),
        description=f"a line of {length} cells, RM {', '.join(sources)}",
    )


# Optional: what rmjax should run unless the config says otherwise.
make_task.default_learner = "qlearning"  # tabular Q-learning over (cell, RM state)
make_task.run_defaults = {"steps": 20_000, "eval_points": 10, "stats_window": 20}
