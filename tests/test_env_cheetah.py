"""cheetah-rm1 / cheetah-rm2 on brax's MJX halfcheetah: labels, RM rewards, NaN handling."""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rmjax.envs
from rmjax.envs import RMProductEnv, Task, cheetah

XS = [-11.0, -3.0, 1.0, 3.0, 5.0, 7.0, 9.0, 11.0]
B = len(XS)


def _fake(x):
    return types.SimpleNamespace(pipeline_state=types.SimpleNamespace(
        qpos=jnp.array([x] + [0.0] * 8)))


def expected_props(x):
    return {p for p, (sign, thr) in cheetah.THRESHOLDS.items() if sign * x > thr}


def test_label_fn_thresholds():
    cases = {-11: {"b", "d"}, -10: {"d"}, -3: {"d"}, -2: set(), 0: set(), 2: set(),
             2.5: {"c"}, 4.5: {"c", "e"}, 6.5: {"c", "e", "f"}, 8.5: {"c", "e", "f", "g"},
             10.5: {"a", "c", "e", "f", "g"}}
    for x, want in cases.items():
        got = np.asarray(cheetah.label_fn(None, None, _fake(x)))
        assert {p for p, v in zip(cheetah.PROP_NAMES, got) if v} == want, x
        assert want == expected_props(x)
    assert not np.asarray(cheetah.label_fn(None, None, _fake(np.nan))).any()


def test_features():
    task = rmjax.envs.make_task("cheetah-rm1")
    dt = float(task.env.dt)
    assert dt == pytest.approx(0.05)  # brax defaults: timestep 0.01, n_frames 5
    f = task.feature_fn(_fake(1.0), jnp.full(6, 0.5), _fake(1.2))
    assert float(f["control"]) == pytest.approx(-0.1 * 6 * 0.25)
    assert float(f["forward"]) == pytest.approx(0.2 / dt, rel=1e-5)
    f = task.feature_fn(_fake(1.0), jnp.zeros(6), _fake(np.nan))
    assert float(f["forward"]) == 0.0


def test_tasks_build():
    t1, t2 = rmjax.envs.make_task("cheetah-rm1"), rmjax.envs.make_task("cheetah-rm2")
    assert t1.episode_length == t2.episode_length == 1000
    assert t1.rm.num_states == 2 and t2.rm.num_states == 5
    assert set(t2.rm.props) == {"a", "c", "e", "f", "g"}
    env = RMProductEnv(t1)
    assert env.env_observation_size == 18 and env.action_size == 6  # root x included
    assert env.observation_size == 20


# Tests only: XLA's cheapest CPU pipeline halves the MJX compile time (it runs slower).
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def reset_via_step(env, step, keys):
    """Fresh states from the product step's auto-reset (saves compiling ``reset`` too).

    A placeholder state at the last step of its episode is truncated by ``step``, which
    returns the auto-reset state drawn from ``info["rng"]``: the same distribution as
    ``env.reset``.
    """
    shape = jax.eval_shape(jax.vmap(env.reset), keys)
    s = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shape)
    info = dict(s.info, rng=keys, steps=jnp.full(len(keys), env.task.episode_length - 1))
    s = step(s.replace(info=info), jnp.zeros((len(keys), env.action_size)))
    assert np.asarray(s.done).all()
    return s


@pytest.fixture(scope="module")
def product():
    env = rmjax.envs.make("cheetah-rm1")
    step = jax.jit(jax.vmap(env.step), compiler_options=FAST_COMPILE)
    return env, lambda keys: reset_via_step(env, step, keys), step


def _teleport(s, xs, nan_rows=()):
    ps = s.pipeline_state
    qpos = ps.qpos.at[:, 0].set(jnp.asarray(xs, ps.qpos.dtype))
    qvel = jnp.zeros_like(ps.qvel)
    for b in nan_rows:
        qvel = qvel.at[b, 2].set(jnp.nan)
    return s.replace(pipeline_state=ps.replace(qpos=qpos, qvel=qvel))


def test_scripted_positions_rm_and_nan(product):
    env, reset, step = product
    s = reset(jax.random.split(jax.random.PRNGKey(0), B))
    assert s.obs.shape == (B, 20)
    np.testing.assert_allclose(s.obs[:, 0], s.pipeline_state.qpos[:, 0])  # root x observed
    assert np.abs(np.asarray(s.pipeline_state.qpos[:, 0])).max() <= 0.1  # brax's reset noise
    assert np.isfinite(np.asarray(s.obs)).all() and (np.asarray(s.info["steps"]) == 0).all()
    np.testing.assert_array_equal(s.obs[:, 18:], np.tile([1.0, 0.0], (B, 1)))
    act = jnp.full((B, 6), 0.5)
    control = -0.1 * 6 * 0.25

    s1 = step(_teleport(s, XS), act)
    x1 = np.asarray(s1.pipeline_state.qpos[:, 0])
    np.testing.assert_allclose(x1, XS, atol=0.2)  # at rest: it barely moves in one step
    props = env.rm.props  # ("c", "d")
    for b, x in enumerate(x1):
        got = {p for i, p in enumerate(props) if int(s1.info["label"][b]) >> i & 1}
        assert got == expected_props(x) & set(props), x
        labels = np.asarray(cheetah.label_fn(None, None, _fake(float(x))))
        assert {p for p, v in zip(cheetah.PROP_NAMES, labels) if v} == expected_props(x)
    want_u = [1 if x > 2 else 0 for x in XS]
    np.testing.assert_array_equal(s1.info["rm_state"], want_u)
    np.testing.assert_allclose(s1.reward, control, rtol=1e-5)  # RewardControl() edges

    # Back to x = -3 (`d`): state 1 -> 0 pays 1000; row 0 gets NaN physics.
    s2 = step(_teleport(s1, [-3.0] * B, nan_rows=[0]), act)
    tr = s2.info["transition"]
    for b in range(1, B):
        if want_u[b] == 1:
            assert float(s2.reward[b]) == 1000.0 and int(s2.info["rm_state"][b]) == 0
        else:
            assert float(s2.reward[b]) == pytest.approx(control, rel=1e-5)
    assert not np.asarray(s2.done[1:]).any()
    # NaN: env termination (not RM), counted, zero obs, fresh finite state, RM reset
    assert bool(tr["env_terminated"][0]) and float(s2.done[0]) == 1.0
    assert float(s2.info["truncation"][0]) == 0.0
    assert float(s2.metrics["nan_resets"][0]) == 1.0 and float(s2.metrics["nan_resets"][1:].sum()) == 0
    np.testing.assert_array_equal(np.asarray(tr["next_obs_env"][0]), 0.0)
    assert np.isfinite(np.asarray(s2.obs)).all() and np.isfinite(np.asarray(s2.reward)).all()
    assert np.isfinite(np.asarray(s2.pipeline_state.qpos)).all()
    assert int(s2.info["rm_state"][0]) == 0 and int(s2.info["steps"][0]) == 0
    assert np.isfinite(np.asarray(tr["features"])).all()
    # and the next step is ordinary
    s3 = step(s2, jnp.zeros((B, 6)))
    assert not np.asarray(s3.done).any() and not np.asarray(s3.metrics["nan_resets"]).any()


@pytest.mark.slow
def test_another_brax_mjx_env_through_the_wrapper():
    """Any brax env works under RMProductEnv with a user-written label function."""
    import brax.envs

    import rmjax.rm as rmlib

    base = brax.envs.get_environment("inverted_pendulum", backend="mjx")
    rm = rmlib.compile_rm(rmlib.loads("0\n[1]\n(0,0,'!a',ConstantRewardFunction(1))\n"
                                      "(0,1,'a',ConstantRewardFunction(0))\n", "original"))
    task = Task(name="pendulum", env=cheetah.NanGuard(base), prop_names=("a",),
                label_fn=lambda s, a, n: jnp.stack([jnp.abs(n.pipeline_state.qpos[1]) > 0.2]),
                feature_fn=lambda s, a, n: {}, rm=rm, episode_length=50)
    env = RMProductEnv(task)
    step = jax.jit(jax.vmap(env.step), compiler_options=FAST_COMPILE)
    s = reset_via_step(env, step, jax.random.split(jax.random.PRNGKey(0), 2))
    total = 0.0
    for _ in range(60):
        s = step(s, jnp.ones((2, 1)))
        total += float(s.reward.sum())
    assert s.obs.shape == (2, base.observation_size + 1) and total > 0
