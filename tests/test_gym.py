"""rmjax.gym: the tasks behind the Gymnasium API, checked with Gymnasium's env checker."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")
from brax.envs.base import Env, State  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

import rmjax.gym  # noqa: E402
from rmjax import rm as rm_lib  # noqa: E402
from rmjax.envs.base import Task  # noqa: E402
from rmjax.envs.product import RMProductEnv  # noqa: E402


def _check(env) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    return [str(w.message) for w in caught]


def test_office_passes_env_checker():
    env = rmjax.gym.make("office-t3")
    assert env.action_space == gymnasium.spaces.Discrete(4)
    U = env.rm.num_states
    assert env.observation_space.shape == (108 + U,)
    assert env.observation_space.dtype == np.float32
    messages = _check(env)
    # Only the note that an env built without gymnasium.make has no spec; bounds are [0, 1].
    assert not [m for m in messages if "spec" not in m], messages


def test_office_episode_ends_terminated_or_truncated():
    env = rmjax.gym.make("office-t3", episode_length=7)
    obs, info = env.reset(seed=1)
    assert info == {"rm_state": int(env.rm.initial_states[0]), "label": 0, "props": (),
                    "task_index": 0}
    assert env.observation_space.contains(obs)
    for t in range(1, 8):
        obs, reward, terminated, truncated, info = env.step(0)  # up: no object on that path
        assert not terminated and truncated == (t == 7)
        assert env.observation_space.contains(obs) and reward == 0.0
    # Truncated, not reset: the returned observation is the episode's last one.
    assert obs[108 + info["rm_state"]] == 1.0

    # A random walk that ends at the RM's terminal: terminated, RM one-hot all zeros.
    env = rmjax.gym.make("office-t3")
    env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(5000):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert info["rm_state"] == env.rm.terminal_index
    assert not obs[108:].any() and obs[:108].sum() == 1.0
    assert set(info["props"]) <= set(env.rm.props) and info["props"]


def test_matches_product_env_and_seeding():
    env = rmjax.gym.make("water-single-m1")
    assert env.action_space == gymnasium.spaces.Discrete(5)
    product = env.product
    obs, _ = env.reset(seed=3)
    ref = env._state  # the product state the gym env holds
    np.testing.assert_array_equal(obs, np.asarray(ref.obs))
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 5, 20)
    gym_obs = [obs]
    for a in actions:
        gym_obs.append(env.step(int(a))[0])
    state = ref
    step = jax.jit(product.step)
    for i, a in enumerate(actions):
        state = step(state, jnp.int32(a))
        np.testing.assert_allclose(gym_obs[i + 1], np.asarray(state.obs), rtol=0, atol=0)
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(again, gym_obs[0])


def test_water_passes_env_checker():
    env = rmjax.gym.make("water-single-m1")
    messages = _check(env)
    assert not [m for m in messages if "spec" not in m and "infinity" not in m], messages


def test_round_robin_reset_cycles_tasks():
    env = rmjax.gym.make("office")
    assert env.num_tasks == 4
    U = env.rm.num_states
    seen = []
    for i in range(5):
        obs, info = env.reset(seed=0 if i == 0 else None)
        seen.append(info["task_index"])
        assert obs[108 + int(env.rm.initial_states[info["task_index"]])] == 1.0
        assert obs[108:].sum() == 1.0 and obs.shape == (108 + U,)
    assert seen == [0, 1, 2, 3, 0]
    assert env.reset(seed=0)[1]["task_index"] == 0
    assert env.reset(options={"task_index": 2})[1]["task_index"] == 2
    assert env.reset()[1]["task_index"] == 3
    _, _, _, _, info = env.step(1)
    assert info["task_index"] == 3
    with pytest.raises(ValueError, match="task_index 4 out of range"):
        env.reset(options={"task_index": 4})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"task": 1})


class _Line(Env):
    """A point on a line: action in [-1, 1] moves it by 0.1 a; cheap continuous control."""

    def reset(self, rng):
        x = jax.random.uniform(rng, (1,), minval=-0.1, maxval=0.1)
        return State(pipeline_state=x, obs=x, reward=jnp.float32(0), done=jnp.float32(0),
                     metrics={}, info={})

    def step(self, state, action):
        x = state.pipeline_state + 0.1 * jnp.clip(action, -1, 1)
        return state.replace(pipeline_state=x, obs=x)

    @property
    def observation_size(self):
        return 1

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "jax"


def _line_task(episode_length=50):
    machine = rm_lib.loads("0 # initial\n[1] # terminal\n"
                           "(0,0,'!a',ConstantRewardFunction(0))\n"
                           "(0,1,'a',ConstantRewardFunction(1))\n", "original")
    return Task(name="line", env=_Line(), prop_names=("a",),
                label_fn=lambda s, a, n: (n.pipeline_state[0] > 0.3)[None],
                feature_fn=lambda s, a, n: {}, rm=rm_lib.compile_rm(machine),
                episode_length=episode_length)


def test_continuous_actions_box_and_env_checker():
    env = rmjax.gym.RMJaxEnv(RMProductEnv(_line_task()))
    assert env.action_space == gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)
    _check(env)
    # The start is random (the env's reset key): same seed, same start; another, another.
    starts = [env.reset(seed=s)[0][0] for s in (5, 5, 6)]
    assert starts[0] == starts[1] != starts[2]
    env.reset(seed=0)
    total = 0.0
    for t in range(50):
        obs, reward, terminated, truncated, info = env.step(np.array([1.0], np.float32))
        total += reward
        if terminated or truncated:
            break
    assert terminated and total == 1.0 and info["props"] == ("a",) and t < 10
    with pytest.raises(TypeError, match="env_options"):
        rmjax.gym.RMJaxEnv(RMProductEnv(_line_task()), episode_length=3)


def test_register_envs():
    ids = rmjax.gym.register_envs()
    assert "rmjax/office-t3-v0" in ids
    env = gymnasium.make("rmjax/office-t3-v0", episode_length=5)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    for _ in range(5):
        *_, terminated, truncated, _ = env.step(0)
    assert truncated and not terminated
    env.close()


@pytest.mark.slow
def test_swimmer_passes_env_checker():
    """MJX compiles the swimmer for minutes."""
    env = rmjax.gym.make("swimmer-circle", episode_length=20)
    assert isinstance(env.action_space, gymnasium.spaces.Box)
    _check(env)
