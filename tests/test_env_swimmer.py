"""swimmer-circle: MJX vs MuJoCo C, labels, the RM through the product wrapper, NaN guard."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import rmjax.envs
from rmjax.envs import swimmer

B = 4  # batch of the shared jitted product step


# Tests only: XLA's cheapest CPU pipeline halves the MJX compile time (it runs slower).
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


@pytest.fixture(scope="module")
def product():
    env = rmjax.envs.make("swimmer-circle")
    return (env, jax.jit(jax.vmap(env.reset), compiler_options=FAST_COMPILE),
            jax.jit(jax.vmap(env.step), compiler_options=FAST_COMPILE))


def c_rollout(q0, v0, actions, frame_skip=swimmer.FRAME_SKIP):
    """MuJoCo C at its default solver settings; returns qpos, qvel per env step, #limit steps."""
    m = swimmer.load_mj_model(None, None)
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = q0, v0
    mujoco.mj_forward(m, d)
    qs, vs, active = [], [], 0
    for a in actions:
        d.ctrl[:] = a
        for _ in range(frame_skip):
            mujoco.mj_step(m, d)
            active += int(d.nefc > 0)
        qs.append(d.qpos.copy())
        vs.append(d.qvel.copy())
    return np.array(qs), np.array(vs), active


def bang_bang(seed, n):
    return np.random.default_rng(seed).choice([-1.0, 1.0], size=(n, 2))


def test_model_is_the_standard_swimmer():
    m = swimmer.load_mj_model(None, None)
    assert (m.nq, m.nv, m.nu) == (5, 5, 2)
    assert m.opt.timestep == 0.01 and m.opt.viscosity == 0.1 and m.opt.density == 4000
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    np.testing.assert_allclose(m.geom_size[1:, 0], 0.1)
    np.testing.assert_allclose(m.actuator_gear[:, 0], 150.0)
    np.testing.assert_allclose(np.degrees(m.jnt_range[3:]), [[-100, 100]] * 2)
    assert not m.geom_contype.any() and not m.geom_conaffinity.any()  # collisions off
    lowered = swimmer.load_mj_model()
    assert (lowered.opt.iterations, lowered.opt.ls_iterations) == (2, 6)


def test_labels_and_control_feature():
    def st(x, y):
        return types.SimpleNamespace(pipeline_state=types.SimpleNamespace(
            qpos=jnp.array([x, y, 0.0, 0.0, 0.0])))

    names = swimmer.PROP_NAMES
    cases = {(-0.5, 0.5): {"quad_a"}, (-0.5, -0.5): {"quad_b"}, (0.5, -0.5): {"quad_c"},
             (0.5, 0.5): {"quad_d"}, (-0.5, 0.0): {"quad_a"}, (0.0, -0.5): {"quad_c"},
             (0.0, 0.0): {"quad_d", "kill_zone"}, (-0.1, -0.2): {"quad_b", "kill_zone"},
             (0.25, 0.0): {"quad_d"}, (0.0, 0.2499): {"quad_d", "kill_zone"}}
    for (x, y), want in cases.items():
        got = swimmer.label_fn(None, None, st(x, y))
        assert {n for n, v in zip(names, np.asarray(got)) if v} == want, (x, y)
    f = swimmer.feature_fn(None, jnp.array([0.5, -3.0]), None)
    assert float(f["control"]) == pytest.approx(-1e-4 * (0.25 + 1.0))


def test_reset_obs_and_start(product):
    env, reset, _ = product
    s = reset(jax.random.split(jax.random.PRNGKey(0), B))
    q, v = np.asarray(s.pipeline_state.qpos), np.asarray(s.pipeline_state.qvel)
    assert s.obs.shape == (B, 14)
    assert np.all(np.abs(q[:, 0:2] - [-0.5, 0.5]) <= 0.1) and np.all(np.abs(q[:, 2:]) <= 0.1)
    assert np.all(np.abs(v) <= 0.1) and np.std(q[:, 0]) > 0
    obs = np.asarray(s.obs)
    np.testing.assert_allclose(obs[:, :10], np.concatenate([q[:, 2:5], v, q[:, 0:2]], 1),
                               rtol=1e-6)
    np.testing.assert_array_equal(obs[:, 10:], np.tile([1, 0, 0, 0], (B, 1)))


def test_mjx_float32_matches_mujoco_c(product):
    """The shipped env (float32, 2 / 6 solver iterations) vs MuJoCo C (float64, defaults)."""
    env, reset, step = product
    # Measured on the AMD EPYC (2026-12-24), over 100 env steps: up to 9.4e-6 (qpos) and
    # 1.2e-4 (qvel) apart, 95 physics steps at a joint limit (over 200: 8.1e-5 / 3.5e-4 and
    # 224); 100, not 200, because the -O0 step is most of this test's time.
    n = 100
    s = reset(jax.random.split(jax.random.PRNGKey(1), B))
    q0, v0 = np.asarray(s.pipeline_state.qpos, np.float64), np.asarray(s.pipeline_state.qvel,
                                                                         np.float64)
    acts = np.stack([bang_bang(b, n) for b in range(B)], axis=1)  # [n, B, 2]
    qs, vs = [], []
    for t in range(n):
        s = step(s, jnp.asarray(acts[t], jnp.float32))
        qs.append(np.asarray(s.pipeline_state.qpos))
        vs.append(np.asarray(s.pipeline_state.qvel))
    assert not np.asarray(s.done).any() and (np.asarray(s.info["steps"]) == n).all()
    qs, vs = np.array(qs), np.array(vs)
    total_active = 0
    for b in range(B):
        qc, vc, active = c_rollout(q0[b], v0[b], acts[:, b])
        total_active += active
        assert np.abs(qs[:, b] - qc).max() < 1e-3
        assert np.abs(vs[:, b] - vc).max() < 1e-3
    assert total_active > 50  # the joint limits (the solver's only constraints) were hit


X64_SCRIPT = r"""
import functools, json, sys
import rmjax, jax, jax.numpy as jnp, numpy as np, mujoco
sys.path.insert(0, sys.argv[1])
from test_env_swimmer import c_rollout, bang_bang, FAST_COMPILE
from rmjax.envs.swimmer import SwimmerEnv
assert jnp.zeros(1).dtype == jnp.float64
out = {}
acts = bang_bang(7, 200)
for label, it, ls in [("lowered", 2, 6)] + ([("default", None, None)] if len(sys.argv) > 2 else []):
    env = SwimmerEnv(iterations=it, ls_iterations=ls)
    d = env.reset(jax.random.PRNGKey(3)).pipeline_state

    @functools.partial(jax.jit, compiler_options=FAST_COMPILE)
    def roll(d, acts):
        def f(d, a):
            d = env.physics_step(d, a)
            return d, (d.qpos, d.qvel)
        return jax.lax.scan(f, d, acts)[1]

    q, v = roll(d, jnp.asarray(acts))
    qc, vc, active = c_rollout(np.asarray(d.qpos), np.asarray(d.qvel), acts)
    out[label] = {"q_err": float(np.abs(np.asarray(q) - qc).max()),
                  "v_err": float(np.abs(np.asarray(v) - vc).max()),
                  "limit_steps": active, "q": np.asarray(q).tolist()}
print("RESULT " + json.dumps(out))
"""


def test_mjx_float64_matches_mujoco_c_and_iterations_do_not_matter():
    """In a JAX_ENABLE_X64 subprocess: MJX at 2 / 6 iterations vs MuJoCo C at its defaults.

    (Run the script with a third argument to also roll out MJX at the default iterations.)
    """
    env = dict(os.environ, JAX_ENABLE_X64="1", RMJAX_CPU_DEVICES="1")
    here = os.path.dirname(os.path.abspath(__file__))
    proc = subprocess.run([sys.executable, "-c", X64_SCRIPT, here], env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    res = json.loads(line[len("RESULT "):])
    # The env as shipped (2 / 6 iterations) reproduces MuJoCo C at its default settings
    # (100 / 50), so lowering the iterations changes nothing measurable.
    r = res["lowered"]
    assert r["q_err"] < 1e-8 and r["v_err"] < 1e-8, {k: r[k] for k in ("q_err", "v_err")}
    assert r["limit_steps"] > 20  # the joint limits (the only constraints) were active


def _teleport(s, xy, nan_rows=()):
    """Put each head at ``xy[b]``, body straight, at rest (NaN velocity on ``nan_rows``)."""
    ps = s.pipeline_state
    qpos = ps.qpos.at[:, 0:2].set(jnp.asarray(xy, ps.qpos.dtype)).at[:, 2:].set(0.0)
    qvel = jnp.zeros_like(ps.qvel)
    for b in nan_rows:
        qvel = qvel.at[b, 3].set(jnp.nan)
    return s.replace(pipeline_state=ps.replace(qpos=qpos, qvel=qvel))


A, Bq, C, D, KILL = (-0.5, 0.5), (-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (0.1, 0.1)


def test_scripted_laps_kill_zone_and_nan(product):
    env, reset, step = product
    rm = env.rm
    idx = {n: i for i, n in enumerate(rm.state_names)}
    s = reset(jax.random.split(jax.random.PRNGKey(2), B))
    # rows: forward lap A->B->C->D->A, backward lap A->D->C->B->A, kill zone, NaN physics
    script = [([Bq, D, KILL, A], [3]), ([C, C, A, A], []), ([D, Bq, A, A], []),
              ([A, A, A, A], [])]
    rewards, states = [], []
    zero = jnp.zeros((B, 2), jnp.float32)
    for t, (xy, nan_rows) in enumerate(script):
        s = step(_teleport(s, xy, nan_rows), zero)
        states.append(s)
        rewards.append(np.asarray(s.reward))
    rewards = np.array(rewards)
    rm_states = np.array([np.asarray(x.info["rm_state"]) for x in states])
    # forward lap: wait_c, wait_d, wait_a, wait_b; +1000 exactly once, on re-entering A
    assert list(rm_states[:, 0]) == [idx["wait_c"], idx["wait_d"], idx["wait_a"], idx["wait_b"]]
    np.testing.assert_allclose(rewards[:, 0], [0, 0, 0, 1000])
    laps = np.array([np.asarray(x.info["transition"]["events"]["laps"]) for x in states])
    np.testing.assert_array_equal(laps[:, 0], [0, 0, 0, 1])
    # backward lap pays nothing (B is the only progress it makes)
    assert list(rm_states[:, 1]) == [idx["wait_b"], idx["wait_b"], idx["wait_c"], idx["wait_c"]]
    np.testing.assert_allclose(rewards[:, 1], 0)
    assert laps[:, 1].sum() == 0
    # kill zone: -1000, terminal, auto-reset to wait_b
    s0 = states[0]
    tr = s0.info["transition"]
    assert rewards[0, 2] == -1000 and float(s0.done[2]) == 1.0
    assert bool(tr["terminated"][2]) and not bool(tr["env_terminated"][2])
    assert int(tr["next_rm_state"][2]) == rm.terminal_index
    assert float(tr["events"]["killed"][2]) == 1.0
    assert int(s0.info["rm_state"][2]) == idx["wait_b"] and int(s0.info["steps"][2]) == 0
    assert float(s0.info["truncation"][2]) == 0.0
    assert np.abs(np.asarray(s0.pipeline_state.qpos[2, :2]) - [-0.5, 0.5]).max() <= 0.1
    # NaN physics: env termination, counted, zero observation, finite fresh state
    assert bool(tr["env_terminated"][3]) and float(s0.done[3]) == 1.0
    assert float(s0.metrics["nan_resets"][3]) == 1.0
    assert float(s0.metrics["nan_resets"][:3].sum()) == 0.0
    np.testing.assert_array_equal(np.asarray(tr["next_obs_env"][3]), 0.0)
    assert np.isfinite(np.asarray(s0.obs)).all() and rewards[0, 3] == 0.0
    assert np.isfinite(np.asarray(s0.pipeline_state.qvel)).all()
    for x in states[1:]:
        assert not np.asarray(x.info["transition"]["env_terminated"]).any()
