"""cheetah-rm1 / cheetah-rm2 on brax's MJX halfcheetah: labels, RM rewards, NaN handling, and
the physics (brax's model and conventions) against MuJoCo C."""

from __future__ import annotations

import itertools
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
from mujoco import mjx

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


@pytest.mark.slow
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


# -- the physics: brax's model and conventions, checked against MuJoCo C -------------------------
GENTLE, FULL = 0.5, 1.0  # action scales: on the ground (not chaotic) / flips and tumbles


def c_rollout(q0, v0, actions, frame_skip=cheetah.FRAME_SKIP):
    """MuJoCo C on brax's model as it is (4 Newton, 50 line-search iterations): qpos and qvel
    after each env step, and the number of physics steps with a contact."""
    m = cheetah.load_mj_model(None, None)
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = q0, v0
    qs, vs, contact = [], [], 0
    for a in actions:
        d.ctrl[:] = a
        for _ in range(frame_skip):
            mujoco.mj_step(m, d)
            contact += int(d.ncon > 0)
        qs.append(d.qpos.copy())
        vs.append(d.qvel.copy())
    return np.array(qs), np.array(vs), contact


def random_actions(seed, n, scale):
    return scale * np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, 6))


def error_curve(x, ref):
    """Running max over env steps of the largest |x - ref| (arrays [steps, dims])."""
    return np.maximum.accumulate(np.abs(np.asarray(x) - np.asarray(ref)).max(axis=1))


def test_loading_the_model_drops_only_braxs_settotalmass_warning(capfd):
    """brax's XML's deprecated settotalmass no longer prints a WARNING in every worker (the
    model compiles as before: test_model_is_braxs_halfcheetah), and the handler MuJoCo had
    before is put back."""
    before = mujoco.get_mju_user_warning()
    cheetah.load_mj_model(None, None)
    assert "settotalmass" not in capfd.readouterr().err
    assert mujoco.get_mju_user_warning() is before
    seen = []  # any other warning goes on to the handler that was there
    mujoco.set_mju_user_warning(seen.append)
    try:
        with cheetah._without_warning("ignored: "):
            handler = mujoco.get_mju_user_warning()
            handler("ignored: this one")
            handler("kept: that one")
    finally:
        mujoco.set_mju_user_warning(before)
    assert seen == ["kept: that one"]


def test_model_is_braxs_halfcheetah():
    import brax.envs

    brax_env = brax.envs.get_environment("halfcheetah", backend="mjx")
    theirs, ours = brax_env.sys.mj_model, cheetah.load_mj_model(None, None)
    for field in ("body_mass", "body_inertia", "body_pos", "body_quat", "geom_type", "geom_size",
                  "geom_pos", "geom_quat", "geom_contype", "geom_conaffinity", "geom_condim",
                  "geom_friction", "geom_solref", "geom_solimp", "jnt_type", "jnt_limited",
                  "jnt_stiffness", "jnt_solref", "jnt_solimp", "dof_damping", "dof_armature",
                  "actuator_gear", "actuator_ctrlrange", "qpos0"):
        np.testing.assert_array_equal(getattr(ours, field), getattr(theirs, field), field)
    limited = ours.jnt_limited.astype(bool)  # brax's copy holds +-inf for the unlimited ones
    np.testing.assert_array_equal(ours.jnt_range[limited], theirs.jnt_range[limited])
    assert limited.sum() == 6
    opt = ours.opt
    assert (opt.timestep, opt.iterations, opt.ls_iterations) == (0.01, 4, 50)
    assert opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    # Which geoms can ever touch: only head, thighs and feet against the floor.
    names = [ours.geom(i).name for i in range(ours.ngeom)]
    pairs = {(names[i], names[j]) for i, j in itertools.combinations(range(ours.ngeom), 2)
             if ours.geom_bodyid[i] != ours.geom_bodyid[j]
             and (ours.geom_contype[i] & ours.geom_conaffinity[j]
                  or ours.geom_contype[j] & ours.geom_conaffinity[i])}
    assert pairs == {("floor", g) for g in ("head", "bthigh", "bfoot", "fthigh", "ffoot")}
    assert ours.npair == 0 and ours.nexclude == 0

    env = cheetah.CheetahEnv()
    d = mjx.make_data(env.sys)
    assert d._impl.contact.dist.shape == (10,)  # 2 per capsule-plane pair
    assert d._impl.efc_J.shape == (46, 9)  # 10 pyramidal contacts x 4 + 6 joint limits
    assert env.mj_model.opt.iterations == 4
    assert env.mj_model.opt.ls_iterations == cheetah.SOLVER_LS_ITERATIONS
    assert env.dt == pytest.approx(float(brax_env.dt))
    assert (env.observation_size, env.action_size) == (18, 6)


def test_reset_draws_braxs_start_states():
    import brax.envs

    brax_env = brax.envs.get_environment("halfcheetah", backend="mjx",
                                         exclude_current_positions_from_observation=False)
    # brax's own reset code, minus its mjx.forward (slow eagerly; the state is qpos, qvel)
    brax_env.pipeline_init = lambda q, qd, *args: types.SimpleNamespace(q=q, qd=qd)
    env = cheetah.CheetahEnv()
    for seed in range(3):
        key = jax.random.PRNGKey(seed)
        theirs, ours = brax_env.reset(key), env.reset(key)
        np.testing.assert_array_equal(ours.pipeline_state.qpos, theirs.pipeline_state.q)
        np.testing.assert_array_equal(ours.pipeline_state.qvel, theirs.pipeline_state.qd)
        np.testing.assert_array_equal(ours.obs, theirs.obs)
        assert sorted(ours.metrics) == sorted(theirs.metrics)


def test_mjx_float32_matches_mujoco_c(product):
    """The shipped env (float32, lowered line search) through the product step vs MuJoCo C.

    Rows 0-3: gentle actions, compared over 200 env steps; rows 4-7: full random actions
    (chaotic: rounding differences grow ~10x per env step), compared over 10.
    """
    env, reset, step = product
    n, n_chaotic, half = 200, 10, B // 2
    s = reset(jax.random.split(jax.random.PRNGKey(3), B))
    q0 = np.asarray(s.pipeline_state.qpos, np.float64)
    v0 = np.asarray(s.pipeline_state.qvel, np.float64)
    acts = np.stack([random_actions(b, n, GENTLE if b < half else FULL) for b in range(B)], 1)
    qs, vs = [], []
    for t in range(n):
        s = step(s, jnp.asarray(acts[t], jnp.float32))
        qs.append(np.asarray(s.pipeline_state.qpos))
        vs.append(np.asarray(s.pipeline_state.qvel))
    assert not np.asarray(s.done).any() and (np.asarray(s.info["steps"]) == n).all()
    qs, vs = np.array(qs), np.array(vs)
    for b in range(B):
        qc, vc, contact = c_rollout(q0[b], v0[b], acts[:, b])
        eq, ev = error_curve(qs[:, b], qc), error_curve(vs[:, b], vc)
        if b < half:
            assert contact > 0.8 * n * cheetah.FRAME_SKIP, contact  # on the ground
            # Over 50 env steps: up to 7.6e-6 / 8.7e-4 on the AMD EPYC; the Xeon was measured
            # only over 100 (4e-4 / 1.2e-2, an upper bound for its 50-step error).
            assert eq[49] < 5e-4 and ev[49] < 2e-2, (b, eq[49], ev[49])
            # Over 200 the error can jump where a foot's contact starts one physics step
            # apart: up to 1.1e-3 / 1.2e-2 on the Xeon, 8.7e-3 / 0.13 on the AMD EPYC (row 3,
            # near env step 80; 1e-4 / 1.4e-3 on the other rows), whose float32 rounding differs.
            assert eq[-1] < 2e-2 and ev[-1] < 0.3, (b, eq[-1], ev[-1])
        else:  # measured: up to 2.6e-5 / 4.6e-4
            assert contact > 0.2 * n * cheetah.FRAME_SKIP, contact
            h = n_chaotic - 1
            assert eq[h] < 1e-4 and ev[h] < 5e-3, (b, eq[h], ev[h])


X64_SCRIPT = r"""
import functools, json, sys
import rmjax, jax, jax.numpy as jnp, numpy as np
sys.path.insert(0, sys.argv[1])
from test_env_cheetah import c_rollout, random_actions, error_curve, FAST_COMPILE, GENTLE, FULL
from rmjax.envs.cheetah import CheetahEnv
assert jnp.zeros(1).dtype == jnp.float64
n, scales = 200, [GENTLE, GENTLE, FULL, FULL]
acts = np.stack([random_actions(10 + b, n, sc) for b, sc in enumerate(scales)], axis=1)
settings = [("shipped", {})]
if len(sys.argv) > 2:  # also MJX at brax's settings: 50 line-search iterations, MJX's own loop
    settings.append(("brax", dict(ls_iterations=None, early_exit=False)))
out = {}
for label, kw in settings:
    env = CheetahEnv(**kw)
    d = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(4), len(scales))).pipeline_state

    @functools.partial(jax.jit, compiler_options=FAST_COMPILE)
    def roll(d, acts):
        def f(d, a):
            d = jax.vmap(env.physics_step)(d, a)
            return d, (d.qpos, d.qvel)
        return jax.lax.scan(f, d, acts)[1]

    q, v = (np.asarray(x) for x in roll(d, jnp.asarray(acts)))
    rows = []
    for b, sc in enumerate(scales):
        qc, vc, contact = c_rollout(np.asarray(d.qpos[b]), np.asarray(d.qvel[b]), acts[:, b])
        rows.append({"scale": sc, "contact": contact, "q_err": error_curve(q[:, b], qc).tolist(),
                     "v_err": error_curve(v[:, b], vc).tolist()})
    out[label] = {"rows": rows, "q": q.tolist(), "v": v.tolist()}
print("RESULT " + json.dumps(out))
"""


def run_x64_script(*extra):
    env = dict(os.environ, JAX_ENABLE_X64="1", RMJAX_CPU_DEVICES="1")
    here = os.path.dirname(os.path.abspath(__file__))
    proc = subprocess.run([sys.executable, "-c", X64_SCRIPT, here, *extra], env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


@pytest.mark.slow
def test_mjx_float64_matches_mujoco_c():
    """In a JAX_ENABLE_X64 subprocess: the shipped settings vs MuJoCo C on brax's model.

    Gentle actions: 200 env steps (measured 6e-11 / 2e-9); full actions, chaotic: 25 env steps
    (measured 2e-13 / 1e-11; MuJoCo C against itself started 1e-12 away: 7e-6 by then). See
    ``cheetah.MEASURED_AGREEMENT``.
    """
    for r in run_x64_script()["shipped"]["rows"]:
        h = 199 if r["scale"] == GENTLE else 24
        q_err, v_err = r["q_err"][h], r["v_err"][h]
        if r["scale"] == GENTLE:
            assert r["contact"] > 800 and q_err < 1e-6 and v_err < 1e-4, (r["contact"], q_err, v_err)
        else:
            assert r["contact"] > 200 and q_err < 1e-8 and v_err < 1e-6, (r["contact"], q_err, v_err)


@pytest.mark.slow
def test_lowered_line_search_is_bit_identical_to_braxs_settings():
    """4 line-search iterations in a while_loop give exactly MJX's 50 in its scan (float64)."""
    res = run_x64_script("brax")
    assert res["shipped"]["q"] == res["brax"]["q"] and res["shipped"]["v"] == res["brax"]["v"]
