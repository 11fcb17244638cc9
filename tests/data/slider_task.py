"""A continuous-action user task for tests that need a DDPG/TD3/SAC run without MJX: a point on
[-1, 1] moved by ``0.25 * a`` (``a`` in [-1, 1]), observed as ``[x, x^2]``; labels ``left``
(x <= -0.8) and ``right`` (x >= 0.8); the line task's RM (right, then left, reward 1).
Compiles in seconds where the swimmer takes a minute."""

from __future__ import annotations

import pathlib

import jax.numpy as jnp
from brax.envs.base import Env, State

from rmjax.envs import Task, task_options

RM_FILE = pathlib.Path(__file__).resolve().parents[2] / "examples" / "line_task.rm"
PROP_NAMES = ("left", "right")


class SliderEnv(Env):
    """``State.pipeline_state`` is the position ``x`` (float32)."""

    def _obs(self, x):
        return jnp.stack([x, x * x]).astype(jnp.float32)

    def reset(self, rng) -> State:
        x = jnp.float32(0.0)
        return State(pipeline_state=x, obs=self._obs(x), reward=jnp.float32(0),
                     done=jnp.float32(0), metrics={}, info={})

    def step(self, state: State, action) -> State:
        a = jnp.clip(jnp.reshape(jnp.asarray(action, jnp.float32), ()), -1.0, 1.0)
        x = jnp.clip(state.pipeline_state + 0.25 * a, -1.0, 1.0)
        return state.replace(pipeline_state=x, obs=self._obs(x), reward=jnp.float32(0),
                             done=jnp.float32(0))

    @property
    def observation_size(self) -> int:
        return 2

    @property
    def action_size(self) -> int:
        return 1

    @property
    def backend(self) -> str:
        return "jax"


def label_fn(state, action, next_state):
    x = next_state.pipeline_state
    return jnp.stack([x <= -0.8, x >= 0.8])


def feature_fn(state, action, next_state):
    return {}


def make_task(rm=None, episode_length: int = 30) -> Task:
    compiled, _ = task_options.task_rm("slider", rm if rm is not None else str(RM_FILE), (),
                                       PROP_NAMES, "the slider task")
    return Task(name="slider", env=SliderEnv(), prop_names=PROP_NAMES, label_fn=label_fn,
                feature_fn=feature_fn, rm=compiled, episode_length=int(episode_length),
                description="a point on [-1, 1], continuous actions")


make_task.default_learner = "ddpg"
