"""Deep HRM (rmjax.agents.hrm_deep): the option experience by hand (shared with tabular HRM),
the controller's valid options and SMDP rows, the tabular/deep choice, tiny runs on water
(DQN options, resumed bit for bit) and on the slider task (DDPG options)."""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.agents import hrm, hrm_deep
from rmjax.agents.base import Sizes

ROOT = pathlib.Path(__file__).resolve().parents[1]
SLIDER = f"{ROOT / 'tests' / 'data' / 'slider_task.py'}:make_task"
E, F, G, N = 1, 2, 4, 8  # office-t3's label bits (props e, f, g, n)
D = 3  # the hand cases' observation size
TINY = {"options": {"hidden": [8], "learning_starts": 0, "batch_size": 4}, "buffer_size": 64,
        "controller": {"hidden": [8], "learning_starts": 0, "batch_size": 2,
                       "buffer_size": 16}}


@pytest.fixture(scope="module")
def rm():
    import rmjax.envs

    return rmjax.envs.make("office-t3").rm


def _learner(rm, **options):
    table = {**TINY, **options}
    return hrm_deep.build(table, Sizes(obs_size=D + rm.num_states, action_size=1,
                                       num_actions=4, total_steps=1000), rm=rm)


def _record(rm_state, next_rm_state, label, reward, *, valid=(True,) * 4,
            env_terminated=False, terminated=False, truncated=False):
    tr = {"obs_env": jnp.asarray([[0.1, 0.2, 0.3]]), "next_obs_env": jnp.asarray([[0.4, 0.5, 0.6]]),
          "label": jnp.asarray([label], jnp.int32), "features": jnp.zeros((1, 0), jnp.float32),
          "env_terminated": jnp.asarray([env_terminated]), "crm_valid": jnp.asarray([valid]),
          "rm_state": jnp.asarray([rm_state], jnp.int32),
          "next_rm_state": jnp.asarray([next_rm_state], jnp.int32),
          "terminated": jnp.asarray([terminated]), "truncated": jnp.asarray([truncated])}
    return {"transition": jax.tree.map(lambda x: x[None], tr),
            "action": jnp.asarray([[2]], jnp.int32), "reward": jnp.asarray([[reward]])}


@pytest.mark.slow
def test_option_experience_by_hand_shared_with_tabular(rm):
    """office-t3: 0 -e-> 1, 0 -f-> 2, 1 -f-> 3, 2 -e-> 3, 3 -g-> goal: label e from every
    state takes options 0 (0 -> 1) and 3 (2 -> 3), ends option 1 (0 -> 2) otherwise."""
    cfg = hrm.HRMConfig.make(r_min=-0.5, r_max=1.0)
    opts = hrm.rm_options(rm)
    one = jax.tree.map(lambda x: x[0, 0], _record(0, 1, E, 1.0)["transition"])
    r, done, valid = hrm.option_targets(one, rm, opts, cfg)
    assert np.asarray(r).tolist() == [1.0, -0.5, 0.0, 1.0, 0.0]
    assert np.asarray(done).tolist() == [True, True, False, True, False]
    tab = hrm.option_rows({**one, "obs_env": jnp.int32(5), "next_obs_env": jnp.int32(6)}, 2,
                          rm, opts, cfg)
    assert np.asarray(tab[2]).tolist() == np.asarray(r).tolist()  # the same experience
    assert np.asarray(tab[4]).tolist() == np.asarray(done).tolist()

    # The deep path stores exactly those rows (reachable filter: states 1 and 2 not valid).
    learner = _learner(rm, r_min=-0.5, r_max=1.0)
    state = learner.init(jax.random.key(0))
    actor = learner.init_actor_state(state, jax.random.key(1), 1)
    rec = _record(0, 1, E, 1.0, valid=(True, False, False, True))
    state2, _, m = learner.learn_record(state, actor, rec, jax.random.key(2))
    ring = state2.option_replay
    assert int(ring.size) == 3 and float(m["option_rows"]) == 3
    assert np.asarray(ring.data["option"][:3]).tolist() == [0, 1, 4]
    assert np.asarray(ring.data["reward"][:3]).tolist() == [1.0, -0.5, 0.0]
    assert np.asarray(ring.data["done"][:3]).tolist() == [True, True, False]
    assert np.allclose(np.asarray(ring.data["obs"][:3]), [[0.1, 0.2, 0.3]] * 3)
    assert np.allclose(np.asarray(ring.data["next_obs"][:3]), [[0.4, 0.5, 0.6]] * 3)
    assert np.asarray(ring.data["action"][:3]).tolist() == [2, 2, 2]
    # The environment ended: every option's row is done, r_min unless its edge was taken.
    state3, _, _ = learner.learn_record(state, actor, _record(3, 3, 0, 0.0, env_terminated=True,
                                                              terminated=True), jax.random.key(3))
    assert np.asarray(state3.option_replay.data["reward"][:5]).tolist() == [-0.5] * 5
    assert np.asarray(state3.option_replay.data["done"][:5]).tolist() == [True] * 5


@pytest.mark.slow  # heavy compile (about 30 s); `make test-slow`
def test_controller_valid_options_and_smdp_rows(rm):
    U = rm.num_states
    learner = _learner(rm, controller={**TINY["controller"], "epsilon": 1.0})
    state = learner.init(jax.random.key(0))
    opts = hrm.rm_options(rm)
    n = 64
    u = jnp.arange(n, dtype=jnp.int32) % U
    obs = jnp.concatenate([jnp.ones((n, D)), jax.nn.one_hot(u, U)], -1)
    for explore in (True, False):
        actor = learner.init_actor_state(state, jax.random.key(1), n)
        actions, actor2 = learner.act(state, obs, actor, jax.random.key(2), explore)
        assert (opts.u1[np.asarray(actor2.option)] == np.asarray(u)).all()
        assert actions.shape == (n,)
    actions, none = learner.act(state, obs, None, jax.random.key(3), False)
    assert none is None and actions.shape == (n,)

    # Option 0 (0 -> 1) ran one step (reward 0.5); this step takes it with reward 1: the SMDP
    # row is (start, 0, 0.5 + 0.9 * 1, k = 2, s', u' = 1) and the option is cleared.
    actor = learner.init_actor_state(state, None, 1)._replace(
        option=jnp.asarray([0], jnp.int32), ret=jnp.asarray([0.5]),
        steps=jnp.asarray([1], jnp.int32), start=obs[:1])
    state2, actor2, m = learner.learn_record(state, actor, _record(0, 1, E, 1.0),
                                             jax.random.key(4))
    ring = state2.controller_replay
    assert int(ring.size) == 1 and int(actor2.option[0]) == -1
    assert float(ring.data["ret"][0]) == pytest.approx(0.5 + 0.9 * 1.0)
    assert int(ring.data["k"][0]) == 2 and int(ring.data["next_u"][0]) == 1
    # stored as the environment observation and the RM state (frames stay uint8)
    assert np.allclose(np.asarray(ring.data["next_obs_env"][0]), [0.4, 0.5, 0.6])
    assert np.allclose(np.asarray(ring.data["obs_env"][0]), np.asarray(obs[0, :D]))
    assert int(ring.data["u"][0]) == int(u[0])
    assert int(state2.controller.updates) == 0  # a batch of 2 is not there yet
    # The RM state unchanged, no episode end: the option runs on, nothing stored.
    state3, actor3, _ = learner.learn_record(state, actor, _record(0, 0, 0, 0.0),
                                             jax.random.key(5))
    assert int(state3.controller_replay.size) == 0 and int(actor3.option[0]) == 0
    assert int(actor3.steps[0]) == 2


def test_frames_are_stored_as_uint8_and_learnt_from_as_float(rm):
    """Byte observations (Doom frames) stay uint8 in both replays; the rows a step stores are
    the observation's values."""
    U = rm.num_states
    learner = hrm_deep.build(TINY, Sizes(obs_size=D + U, action_size=1, num_actions=4,
                                         total_steps=1000, obs_dtype="uint8"), rm=rm)
    state = learner.init(jax.random.key(0))
    assert state.option_replay.data["obs"].dtype == jnp.uint8
    assert state.controller_replay.data["obs_env"].dtype == jnp.uint8
    rec = _record(0, 1, E, 1.0)
    frame = jnp.asarray([[[7, 200, 255]]], jnp.uint8)
    rec["transition"] = dict(rec["transition"], obs_env=frame, next_obs_env=frame + 1)
    start = jnp.concatenate([jnp.asarray([[9.0, 8.0, 7.0]]), jax.nn.one_hot(jnp.asarray([0]), U)],
                            -1)
    actor = learner.init_actor_state(state, None, 1)._replace(
        option=jnp.asarray([0], jnp.int32), steps=jnp.asarray([1], jnp.int32), start=start)
    state2, _, _ = jax.jit(learner.learn_record)(state, actor, rec, jax.random.key(1))
    ring = state2.option_replay
    assert int(ring.size) >= 1
    np.testing.assert_array_equal(np.asarray(ring.data["obs"][0]), [7, 200, 255])
    np.testing.assert_array_equal(np.asarray(ring.data["next_obs"][0]), [8, 201, 0])  # uint8
    c = state2.controller_replay
    assert int(c.size) == 1 and c.data["obs_env"].dtype == jnp.uint8
    np.testing.assert_array_equal(np.asarray(c.data["obs_env"][0]), [9, 8, 7])


def test_kind_by_task_and_setting():
    assert hrm.kind_for("office-t3", None, {}) == "tabular"
    assert hrm.kind_for("craft-m1", "discrete", {}) == "tabular"
    assert hrm.kind_for("water-m1", None, {}) == "deep"
    assert hrm.kind_for("cheetah-rm2", None, {}) == "deep"
    assert hrm.kind_for("office-t3", "discrete", {"kind": "deep"}) == "deep"
    assert hrm.kind_for(None, "continuous", {}) == "deep"
    with pytest.raises(ValueError, match="kind"):
        hrm.kind_for("office-t3", None, {"kind": "big"})
    from rmjax.train.defaults import task_defaults

    assert task_defaults("water-m1", "hrm")["steps"] == 2_000_000
    assert task_defaults("office-t3", "hrm")["steps"] == 100_000
    cheetah = task_defaults("cheetah-rm2", "hrm")
    assert cheetah["steps_per_iteration"] == 1 and cheetah["eval_episodes"] == 5
    cfg = hrm_deep.DeepHRMConfig.make({}, continuous=True)
    assert cfg.gamma == 0.99 and cfg.controller["hidden"] == [64, 64]
    assert cfg.options["batch_size"] == 100 and cfg.options["normalize_obs"] is False
    water = hrm_deep.DeepHRMConfig.make({}, continuous=False)
    assert water.gamma == 0.9 and water.options["hidden"] == [1024, 1024, 1024]
    assert water.options["exploration_final_eps"] == 0.02
    assert water.controller == hrm_deep.CONTROLLER
    with pytest.raises(ValueError, match="tabular HRM settings"):
        hrm_deep.DeepHRMConfig.make({"lr": 0.1}, continuous=False)
    with pytest.raises(ValueError, match="hrm.gamma"):
        hrm_deep.DeepHRMConfig.make({"options": {"gamma": 0.5}}, continuous=False)


def _run(env, algo, steps, hrm_table, **values):
    from rmjax.train.config import merge, resolve_config
    from rmjax.train.defaults import task_defaults

    return resolve_config(merge(task_defaults(env, "hrm"), {
        "env": env, "algo": algo, "learner": "hrm", "steps": steps, "eval_episodes": 1,
        "hrm": hrm_table, **values}))


def _strip(rows):
    return [{k: ("nan" if v != v else v) for k, v in r.items() if k != "wall_time_s"}
            for r in rows]


@pytest.mark.slow  # heavy compile; `make test-slow`
def test_water_deep_hrm_runs_and_resumes(tmp_path):
    from rmjax.train.loop import make_train
    from rmjax.train.run import train

    cfg = _run("water-single-m1", "cpb", 120, {
        "options": {"hidden": [8], "learning_starts": 20, "batch_size": 4}, "buffer_size": 256,
        "controller": {"hidden": [8], "learning_starts": 10, "batch_size": 2,
                       "buffer_size": 32}}, eval_points=3)
    trainer = make_train(cfg)
    whole = train(cfg, trainer=trainer)
    assert whole.summary["complete"] and [r["step"] for r in whole.rows] == [40, 80, 120]
    assert all(np.isfinite(r["eval_return"]) for r in whole.rows)
    st = whole.carry.learner
    assert np.asarray(st.options.updates).tolist() == [101]  # from the 20th step on
    assert bool(np.asarray(trainer.learner.is_finite(jax.tree.map(lambda x: x[0], st))))
    train(cfg, trainer=trainer, out_dir=str(tmp_path), stop_after_chunks=1)
    rest = train(cfg, trainer=trainer, out_dir=str(tmp_path))
    assert rest.resumed_from_chunk == 1 and _strip(rest.rows) == _strip(whole.rows)
    for a, b in zip(jax.tree.leaves(whole.carry.learner), jax.tree.leaves(rest.carry.learner)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow  # heavy compile; `make test-slow`
def test_slider_deep_hrm_ddpg_options_run():
    from rmjax.train.run import train

    cfg = _run(SLIDER, "rs", 200, {
        "r_max": 10, "options": {"hidden": [8], "batch_size": 4}, "buffer_size": 256,
        "controller": {"hidden": [8], "learning_starts": 10, "batch_size": 2,
                       "buffer_size": 32}}, eval_points=1, num_envs=2)
    result = train(cfg)
    assert result.summary["complete"] and result.rows[-1]["step"] == 200
    assert all(np.isfinite(r["eval_return"]) for r in result.rows)
    st = result.carry.learner
    assert int(np.asarray(st.controller.updates).max()) > 0
    assert np.all(np.isfinite(np.asarray(jax.tree.leaves(st.options.actor_params)[0])))


def test_experiment_files_list():
    from rmjax.sweep.experiment import load_experiment

    water = load_experiment(ROOT / "experiments" / "hrm_water.toml")
    assert [r.name for r in water.runs] == ["water-m1__cpb__hrm", "water-m1__crm"]
    hrm_run = water.runs[0].config
    assert hrm_run.learner == "hrm" and hrm_run.steps == 2_000_000 and hrm_run.seeds == 2
    cheetah = load_experiment(ROOT / "experiments" / "hrm_cheetah.toml")
    assert [r.name for r in cheetah.runs] == ["cheetah-rm2__cpb__hrm", "cheetah-rm2__crm"]
    c = cheetah.runs[0].config
    assert c.hrm == {"r_max": 1000} and c.steps_per_iteration == 1 and c.seeds == 20


def test_deep_hrm_errors_are_one_line():
    from rmjax.errors import UserError
    from rmjax.train.loop import make_train

    tiny = {"options": {"hidden": [4]}, "controller": {"hidden": [4]}}
    for algo in ("crm", "crm-rs"):
        with pytest.raises(UserError, match="does not combine") as exc:
            make_train(_run(SLIDER, algo, 10, tiny))
        assert "\n" not in str(exc.value)
    with pytest.raises(UserError, match="continuous actions"):
        make_train(_run(SLIDER, "cpb", 10, {"kind": "tabular"}))
    with pytest.raises(UserError, match="tabular HRM settings"):
        make_train(_run(SLIDER, "cpb", 10, {"lr": 0.1}))
    with pytest.raises(UserError, match="parameter noise"):
        make_train(_run(SLIDER, "cpb", 10, {"options": {"noise": "adaptive-param_0.2"}}))
