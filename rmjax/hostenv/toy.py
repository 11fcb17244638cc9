"""A small pure-Python host environment with a labeller (tests, docs, the host loop's smoke
runs): a corridor of ``length`` cells with a coin somewhere and a goal at the right end.

- Actions: 0 left, 1 right, 2 stay. The start cell and the coin's cell are drawn from the
  episode's seed (``reset(seed=...)``), so a seeded episode is reproducible.
- Observation: ``float32[2 * length]``: the agent's cell and, while not picked up, the
  coin's cell, as two one-hot halves (the argmax is the agent's cell: tabular learners).
- Reward: ``-0.01`` per step, ``+1`` on reaching the goal (terminated); ``max_steps``
  truncates. ``info``: ``{"x", "coin", "has_coin", "t", "at_goal"}``.
- :class:`CorridorLabeller`: props ``coin`` (picked up this step) and ``goal`` (at the right
  end); feature ``env_reward`` (the environment's reward); events ``coins``.

``delay_s`` sleeps in every step (to give the pool's benchmarks and tests some work);
``fail_after`` raises in the step after that many steps of an episode (the pool's tests).
"""

from __future__ import annotations

import time

import numpy as np


class Corridor:
    """See the module doc (Gymnasium's ``reset``/``step`` signatures, no Gymnasium needed)."""

    num_actions = 3

    def __init__(self, length: int = 8, max_steps: int = 40, delay_s: float = 0.0,
                 fail_after: int | None = None):
        self.length, self.max_steps, self.delay_s = int(length), int(max_steps), delay_s
        self.fail_after = fail_after
        self.obs_shape = (2 * self.length,)
        self._x = self._coin = self._t = 0
        self._has_coin = False

    def _obs(self) -> np.ndarray:
        obs = np.zeros(self.obs_shape, np.float32)
        obs[self._x] = 1.0
        if not self._has_coin:
            obs[self.length + self._coin] = 1.0
        return obs

    def _info(self) -> dict:
        return {"x": self._x, "coin": self._coin, "has_coin": self._has_coin, "t": self._t,
                "at_goal": self._x == self.length - 1}

    def reset(self, seed: int | None = None):
        rng = np.random.default_rng(seed)
        self._x = int(rng.integers(0, self.length - 1))
        self._coin = int(rng.integers(0, self.length - 1))
        self._has_coin = self._coin == self._x
        self._t = 0
        return self._obs(), self._info()

    def step(self, action):
        if self.delay_s:
            time.sleep(self.delay_s)
        if self.fail_after is not None and self._t >= self.fail_after:
            raise RuntimeError(f"corridor: failing as asked after {self.fail_after} steps")
        a = int(action)
        self._x = int(np.clip(self._x + (1 if a == 1 else -1 if a == 0 else 0), 0,
                              self.length - 1))
        if self._x == self._coin:
            self._has_coin = True
        self._t += 1
        terminated = self._x == self.length - 1
        truncated = not terminated and self._t >= self.max_steps
        reward = 1.0 if terminated else -0.01
        return self._obs(), reward, terminated, truncated, self._info()

    def close(self) -> None:
        pass


class CorridorLabeller:
    prop_names = ("coin", "goal")
    feature_names = ("env_reward",)
    event_names = ("coins",)

    def __call__(self, before: dict, action, reward: float, after: dict):
        coin = bool(after["has_coin"] and not before["has_coin"])
        props = np.array([coin, bool(after["at_goal"])], bool)
        return props, np.array([reward], np.float32), np.array([float(coin)], np.float32)
