"""Any rmjax task as a `Gymnasium <https://gymnasium.farama.org>`_ environment.

>>> import rmjax.gym
>>> env = rmjax.gym.make("office-t3")                     # or make(name, **env_options)
>>> obs, info = env.reset(seed=0)
>>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

So that Stable-Baselines3 (or any Gymnasium user) can train on rmjax's tasks and reward
machines: :class:`RMJaxEnv`, one environment, one episode at a time, reset and step jitted;
:func:`register_envs` registers every task as ``rmjax/<task>-v0`` for ``gymnasium.make``.
The observation, action, reward, termination, info, round robins and seeding: docs/gym.md
and its "Module notes: gym".
"""

from __future__ import annotations

from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces

from rmjax.envs.product import RMProductEnv

__all__ = ["RMJaxEnv", "make", "register_envs"]


def _env_observation_bounds(base, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The base env's ``observation_bounds`` (low, high) if it declares them; ``[0, 1]`` for
    the one-hot cell observation of the office and craft grids; else unbounded."""
    bounds = getattr(base, "observation_bounds", None)
    if bounds is not None:
        lo, hi = bounds
        return (np.broadcast_to(np.asarray(lo, np.float32), (n,)).copy(),
                np.broadcast_to(np.asarray(hi, np.float32), (n,)).copy())
    if getattr(base, "num_cells", None) == n:
        return np.zeros(n, np.float32), np.ones(n, np.float32)
    return np.full(n, -np.inf, np.float32), np.full(n, np.inf, np.float32)


class RMJaxEnv(gymnasium.Env):
    """A :class:`~rmjax.envs.product.RMProductEnv` behind the Gymnasium API (module doc)."""

    metadata = {"render_modes": []}

    def __init__(self, name: str | RMProductEnv, **env_options: Any):
        if isinstance(name, RMProductEnv):
            if env_options:
                raise TypeError("env_options apply to a task name, not to a built product env")
            product = name
        else:
            import rmjax.envs

            product = rmjax.envs.make(name, **env_options)
        self.product = product
        self.task = product.task
        self.rm = product.rm
        self.render_mode = None

        U = product.num_rm_states
        base = product.unwrapped
        env_low, env_high = _env_observation_bounds(base, product.env_observation_size)
        low = np.concatenate([env_low, np.zeros(U, np.float32)])
        high = np.concatenate([env_high, np.ones(U, np.float32)])
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self._discrete = hasattr(base, "num_actions")
        if self._discrete:
            self.action_space = spaces.Discrete(int(base.num_actions))
        else:
            self.action_space = spaces.Box(-1.0, 1.0, (int(product.action_size),), np.float32)
        self.num_tasks = int(product.rm.initial_states.shape[0])

        self._reset_fn = jax.jit(self._reset_impl)
        self._step_fn = jax.jit(self._step_impl)
        self._state = None
        self._next_task = 0

    # -- jitted pieces -----------------------------------------------------------------------
    def _reset_impl(self, key: jax.Array, task_index: jax.Array):
        p = self.product
        state = p.reset_task(key, task_index)
        u0 = state.info["rm_state"]
        out = {"obs": state.obs.astype(jnp.float32), "rm_state": u0, "task_index": task_index}
        return state, out

    def _step_impl(self, state, action):
        p = self.product
        task_index = state.info["task_index"]
        nxt = p.step(state, action)
        tr = nxt.info["transition"]
        out = {
            # The observation the step reached, before the product's auto-reset.
            "obs": p.observe(tr["next_obs_env"], tr["next_rm_state"]).astype(jnp.float32),
            "reward": nxt.reward,
            "terminated": tr["terminated"],
            "truncated": tr["truncated"],
            "rm_state": tr["next_rm_state"],
            "label": tr["label"],
            "env_terminated": tr["env_terminated"],
            "task_index": task_index,
        }
        return nxt, out

    # -- Gymnasium API -----------------------------------------------------------------------
    def _props(self, label: int) -> tuple[str, ...]:
        return tuple(p for i, p in enumerate(self.rm.props) if (label >> i) & 1)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._next_task = 0
        options = options or {}
        unknown = set(options) - {"task_index"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)} (valid: task_index)")
        task = int(options.get("task_index", self._next_task))
        if not 0 <= task < self.num_tasks:
            raise ValueError(f"task_index {task} out of range: this task has "
                             f"{self.num_tasks} RM task(s)")
        self._next_task = (task + 1) % self.num_tasks
        key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
        self._state, out = self._reset_fn(key, jnp.int32(task))
        out = jax.device_get(out)
        info = {"rm_state": int(out["rm_state"]), "label": 0, "props": (),
                "task_index": int(out["task_index"])}
        return np.asarray(out["obs"], np.float32), info

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if self._discrete:
            a = jnp.asarray(int(np.asarray(action).reshape(())), jnp.int32)
        else:
            a = jnp.asarray(np.asarray(action, np.float32).reshape(self.action_space.shape))
        self._state, out = self._step_fn(self._state, a)
        out = jax.device_get(out)
        label = int(out["label"])
        info = {"rm_state": int(out["rm_state"]), "label": label, "props": self._props(label),
                "task_index": int(out["task_index"]),
                "env_terminated": bool(out["env_terminated"])}
        return (np.asarray(out["obs"], np.float32), float(out["reward"]),
                bool(out["terminated"]), bool(out["truncated"]), info)

    def render(self):
        return None


def make(name: str, **env_options: Any) -> RMJaxEnv:
    """Task ``name`` (see ``rmjax env list``) as a Gymnasium env; ``env_options`` go to the
    task (e.g. ``episode_length=200``, ``rm="my.rm"`` where the task accepts one)."""
    return RMJaxEnv(name, **env_options)


def register_envs(namespace: str = "rmjax") -> list[str]:
    """Register every rmjax task as ``<namespace>/<task>-v0``; returns the ids."""
    import rmjax.envs

    ids = []
    for name in rmjax.envs.names():
        env_id = f"{namespace}/{name}-v0"
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point="rmjax.gym:RMJaxEnv",
                               kwargs={"name": name})
        ids.append(env_id)
    return ids
