"""cheetah-rm1 / cheetah-rm2: labels, RM rewards, NaN handling, and the physics (gym's
HalfCheetah v3 model, the original's; brax's as an option) against MuJoCo C."""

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
    assert dt == pytest.approx(0.05)  # gym's: timestep 0.01, frame skip 5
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
    assert np.abs(np.asarray(s.pipeline_state.qpos[:, 0])).max() <= 0.1  # gym's reset noise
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


# -- the physics: gym's model (the original's) and conventions, checked against MuJoCo C ---------
GENTLE, FULL = 0.5, 1.0  # action scales: on the ground (not chaotic) / flips and tumbles
# On its back (the issue's test): rootx 0, rootz 0.3, rooty pi, at rest, zero action.
FLIPPED_QPOS = np.array([0.0, 0.3, np.pi] + [0.0] * 6)


def c_rollout(q0, v0, actions, frame_skip=cheetah.FRAME_SKIP, model="gym"):
    """MuJoCo C on the model's file as it is (its own solver settings): qpos and qvel after
    each env step, and the number of physics steps with a contact."""
    m = cheetah.load_mj_model(model, None, None)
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


def test_loading_either_model_drops_only_the_settotalmass_warning(capfd):
    """Both XML files' deprecated settotalmass no longer prints a WARNING in every worker,
    and the handler MuJoCo had before is put back."""
    before = mujoco.get_mju_user_warning()
    for model in cheetah.MODELS:
        cheetah.load_mj_model(model)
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
    with pytest.raises(ValueError, match="model must be one of gym, brax"):
        cheetah.load_mj_model("dm_control")


def _floor_pairs(m):
    names = [m.geom(i).name for i in range(m.ngeom)]
    return {(names[i], names[j]) for i, j in itertools.combinations(range(m.ngeom), 2)
            if m.geom_bodyid[i] != m.geom_bodyid[j]
            and (m.geom_contype[i] & m.geom_conaffinity[j]
                 or m.geom_contype[j] & m.geom_conaffinity[i])}


MODEL_FIELDS = ("body_mass", "body_inertia", "body_pos", "body_quat", "geom_type", "geom_size",
                "geom_pos", "geom_quat", "geom_contype", "geom_conaffinity", "geom_condim",
                "geom_friction", "geom_solref", "geom_solimp", "jnt_type", "jnt_limited",
                "jnt_range", "jnt_stiffness", "jnt_solref", "jnt_solimp", "dof_damping",
                "dof_armature", "actuator_gear", "actuator_ctrlrange", "qpos0")


def test_default_model_is_gyms_halfcheetah():
    """The shipped file is Gymnasium's half_cheetah.xml (gym v3's), at MuJoCo's solver defaults;
    every body geom can touch the floor (8 pairs; brax's file has 5)."""
    import pathlib

    import gymnasium

    gym_xml = pathlib.Path(gymnasium.__file__).parent / "envs/mujoco/assets/half_cheetah.xml"
    shipped = pathlib.Path(cheetah.__file__).parent / cheetah.GYM_ASSET
    assert shipped.read_bytes() == gym_xml.read_bytes()
    ours = cheetah.load_mj_model()
    with cheetah._without_warning(cheetah.SETTOTALMASS_DEPRECATION):
        theirs = mujoco.MjModel.from_xml_path(str(gym_xml))
    for field in MODEL_FIELDS:
        np.testing.assert_array_equal(getattr(ours, field), getattr(theirs, field), field)
    default = mujoco.MjOption()
    opt = ours.opt
    assert (opt.timestep, opt.iterations, opt.ls_iterations, opt.tolerance) == (
        0.01, default.iterations, default.ls_iterations, default.tolerance) == (0.01, 100, 50, 1e-8)
    assert opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    body = ("torso", "head", "bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot")
    assert _floor_pairs(ours) == {("floor", g) for g in body}
    assert ours.npair == 0 and ours.nexclude == 0

    env = cheetah.CheetahEnv()
    assert env.model == "gym"
    assert (env.mj_model.opt.iterations, env.mj_model.opt.ls_iterations) == (100, 50)
    d = mjx.make_data(env.sys)
    assert d._impl.contact.dist.shape == (16,)  # 2 per capsule-plane pair
    assert d._impl.efc_J.shape == (70, 9)  # 16 pyramidal contacts x 4 + 6 joint limits
    assert env.dt == pytest.approx(0.05)
    assert (env.observation_size, env.action_size) == (18, 6)
    task = rmjax.envs.make_task("cheetah-rm2")
    assert task.env.env.model == "gym"


def test_brax_model_is_an_option_and_braxs_halfcheetah():
    import brax.envs

    brax_env = brax.envs.get_environment("halfcheetah", backend="mjx")
    theirs, ours = brax_env.sys.mj_model, cheetah.load_mj_model("brax")
    for field in MODEL_FIELDS:
        if field == "jnt_range":  # brax's copy holds +-inf for the unlimited ones
            limited = ours.jnt_limited.astype(bool)
            np.testing.assert_array_equal(ours.jnt_range[limited], theirs.jnt_range[limited])
            continue
        np.testing.assert_array_equal(getattr(ours, field), getattr(theirs, field), field)
    assert (ours.opt.iterations, ours.opt.ls_iterations) == (4, 50)
    assert _floor_pairs(ours) == {("floor", g) for g in ("head", "bthigh", "bfoot", "fthigh",
                                                         "ffoot")}
    env = cheetah.CheetahEnv(model="brax")
    assert env.mj_model.opt.iterations == 4
    assert env.mj_model.opt.ls_iterations == cheetah.BRAX_LS_ITERATIONS
    assert env.dt == pytest.approx(float(brax_env.dt))
    task = rmjax.envs.make_task("cheetah-rm1", model="brax")
    assert task.env.env.model == "brax"


def test_reset_draws_braxs_start_states():
    """gym v3 draws qpos0 + U(-0.1, 0.1) and 0.1 * N(0, 1) velocities; we draw them from a JAX
    key exactly as brax does (the same distribution, reproducible per key)."""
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
    """The shipped env (float32) through the product step vs MuJoCo C on gym's file.

    Rows 0-3: gentle actions, compared over 100 env steps; rows 4-7: full random actions
    (chaotic: rounding differences grow ~10x per env step), compared over 10.
    """
    env, reset, step = product
    # 100 env steps, not 200: the -O0 step runs ~60 ms per call at B = 8, and row 3's foot
    # contact one physics step apart (the largest gap) already happens before step 100.
    n, n_chaotic, half = 100, 10, B // 2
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
            # Measured on the AMD EPYC (2026-12-23): up to 7.1e-6 / 7.4e-4 over 50 env steps,
            # 5.5e-4 / 1.7e-2 over 100 (row 3: a foot contact one physics step apart; over
            # 200: 1.5e-3 / 1.7e-2); contact in 439 or more of the 500 physics steps.
            assert eq[49] < 5e-4 and ev[49] < 2e-2, (b, eq[49], ev[49])
            assert eq[-1] < 2e-2 and ev[-1] < 0.3, (b, eq[-1], ev[-1])
        else:  # measured: up to 1.7e-5 / 3.2e-4; contact in 223 or more of 500
            assert contact > 0.2 * n * cheetah.FRAME_SKIP, contact
            h = n_chaotic - 1
            assert eq[h] < 1e-4 and ev[h] < 5e-3, (b, eq[h], ev[h])


def test_flipped_cheetah_matches_mujoco_c_on_gyms_file(product):
    """On its back with zero action for 60 env steps (the fidelity issue's test): the shipped
    env stays within float32 noise of MuJoCo C on gym's file, while MuJoCo C on brax's file
    (torso and shins pass through the floor) ends far from both."""
    env, reset, step = product
    s = reset(jax.random.split(jax.random.PRNGKey(5), B))
    ps = s.pipeline_state
    qpos = jnp.tile(jnp.asarray(FLIPPED_QPOS, ps.qpos.dtype), (B, 1))
    s = s.replace(pipeline_state=ps.replace(qpos=qpos, qvel=jnp.zeros_like(ps.qvel)))
    n, zero = 60, jnp.zeros((B, 6))
    qs = []
    for _ in range(n):
        s = step(s, zero)
        qs.append(np.asarray(s.pipeline_state.qpos[0]))
    qc, _, contact = c_rollout(FLIPPED_QPOS, np.zeros(9), np.zeros((n, 6)))
    qb, _, _ = c_rollout(FLIPPED_QPOS, np.zeros(9), np.zeros((n, 6)), model="brax")
    err = error_curve(np.array(qs), qc)
    assert contact > 0.8 * n * cheetah.FRAME_SKIP, contact  # drops 0.3, then lies on the floor
    assert err[-1] < 1e-4, err[-1]  # measured 3.2e-6 (AMD EPYC); the models: 5.8e-2 apart
    assert np.abs(qb - qc).max() > 1e-2  # the test tells the two models apart
    assert np.abs(qs[-1] - qb[-1]).max() > 1e-2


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
if len(sys.argv) > 2:  # the early-exit line search against MJX's own scan, for both models
    settings += [("scan", dict(early_exit=False)), ("brax", dict(model="brax")),
                 ("brax-scan", dict(model="brax", ls_iterations=None, early_exit=False))]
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
        if label != "shipped":
            continue
        qc, vc, contact = c_rollout(np.asarray(d.qpos[b]), np.asarray(d.qvel[b]), acts[:, b])
        rows.append({"scale": sc, "contact": contact, "q_err": error_curve(q[:, b], qc).tolist(),
                     "v_err": error_curve(v[:, b], vc).tolist()})
    out[label] = {"rows": rows, "q": q.tolist(), "v": v.tolist()}
print("RESULT " + json.dumps(out))
"""


def run_x64_script(*extra):
    from conftest import OLD_FUSION_EMITTERS  # here: the script imports this module

    env = dict(os.environ, JAX_ENABLE_X64="1", RMJAX_CPU_DEVICES="1")
    # The bit-identity comparison holds for the fusion emitters the library compiles with; the
    # suite's older ones (conftest) round the while_loop and the scan versions differently.
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "").replace(OLD_FUSION_EMITTERS, "")
    here = os.path.dirname(os.path.abspath(__file__))
    proc = subprocess.run([sys.executable, "-c", X64_SCRIPT, here, *extra], env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


@pytest.mark.slow
def test_mjx_float64_matches_mujoco_c():
    """In a JAX_ENABLE_X64 subprocess: the shipped env vs MuJoCo C on gym's file.

    Gentle actions over 200 env steps; full actions (chaotic) over 25 (MuJoCo C against
    itself started 1e-12 away is 7e-6 apart by then). Measured: docs/cheetah_physics.md.
    """
    for r in run_x64_script()["shipped"]["rows"]:
        h = 199 if r["scale"] == GENTLE else 24
        q_err, v_err = r["q_err"][h], r["v_err"][h]
        print("X64", r["scale"], r["contact"], q_err, v_err)
        if r["scale"] == GENTLE:
            assert r["contact"] > 800 and q_err < 1e-6 and v_err < 1e-4, (r["contact"], q_err, v_err)
        else:
            assert r["contact"] > 200 and q_err < 1e-8 and v_err < 1e-6, (r["contact"], q_err, v_err)


@pytest.mark.slow
def test_early_exit_line_search_is_bit_identical_to_mjxs_scan():
    """float64: the early-exit while_loop gives exactly MJX's own 50-step scan on gym's model,
    and on brax's model its 4 line-search iterations give exactly brax's 50 in the scan."""
    res = run_x64_script("compare")
    assert res["shipped"]["q"] == res["scan"]["q"] and res["shipped"]["v"] == res["scan"]["v"]
    assert res["brax"]["q"] == res["brax-scan"]["q"] and res["brax"]["v"] == res["brax-scan"]["v"]
    assert res["shipped"]["q"] != res["brax"]["q"]
