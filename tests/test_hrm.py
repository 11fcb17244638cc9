"""Tabular HRM (rmjax.agents.hrm): options from an RM, option rewards by hand, the
controller's valid options and SMDP update, a short office run that learns, the CLI."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.agents import hrm
from rmjax.agents.base import Sizes

from conftest import run_main

ROOT = pathlib.Path(__file__).resolve().parents[1]
E, F, G, N = 1, 2, 4, 8  # office-t3's label bits (props e, f, g, n)


@pytest.fixture(scope="module")
def rm():
    import rmjax.envs

    return rmjax.envs.make("office-t3").rm


def test_options_from_rm(rm):
    # office-t3: 0 -e-> 1, 0 -f-> 2, 1 -f-> 3, 2 -e-> 3, 3 -g-> goal (U = 4); n falls off.
    opts = hrm.rm_options(rm)
    assert list(zip(opts.u1.tolist(), opts.u2.tolist())) == [(0, 1), (0, 2), (1, 3), (2, 3),
                                                             (3, 4)]
    assert opts.valid.tolist() == [[1, 1, 0, 0, 0], [0, 0, 1, 0, 0], [0, 0, 0, 1, 0],
                                   [0, 0, 0, 0, 1]]
    loops = hrm.rm_options(rm, use_self_loops=True)
    assert len(loops.u1) == 9  # plus one self-loop per state
    assert [(int(a), int(b)) for a, b in zip(loops.u1, loops.u2) if a == b] == [
        (0, 0), (1, 1), (2, 2), (3, 3)]


def _transition(label, valid=(True,) * 4, env_terminated=False, cell=5, next_cell=6):
    return {"obs_env": jnp.int32(cell), "next_obs_env": jnp.int32(next_cell),
            "label": jnp.int32(label), "features": jnp.zeros((0,), jnp.float32),
            "env_terminated": jnp.bool_(env_terminated), "crm_valid": jnp.asarray(valid)}


def test_option_rewards_and_dones_by_hand(rm):
    opts = hrm.rm_options(rm)
    cfg = hrm.HRMConfig.make(r_min=-0.5, r_max=1.0)
    O = 5

    def rows(label, **kw):
        s, a, r, s2, done, valid = hrm.option_rows(_transition(label, **kw), 2, rm, opts, cfg)
        return (np.asarray(r).tolist(), np.asarray(done).tolist(), np.asarray(valid).tolist(),
                np.asarray(s).tolist(), np.asarray(s2).tolist(), np.asarray(a).tolist())

    # Label e: 0 -> 1 (option 0 taken; option 1 ended otherwise), 2 -> 3 (option 3 taken).
    r, done, valid, s, s2, a = rows(E)
    assert r == [1.0, -0.5, 0.0, 1.0, 0.0] and done == [True, True, False, True, False]
    assert s == [5 * O + o for o in range(O)] and s2 == [6 * O + o for o in range(O)]
    assert a == [2] * O and valid == [True] * O
    # Label g from 3: the goal edge, its RM reward 1 plus r_max.
    r, done, _, _, _, _ = rows(G)
    assert r == [0.0, 0.0, 0.0, 0.0, 2.0] and done == [False] * 4 + [True]
    # Label n: every state falls off; no edge is taken (not even the edge into the terminal).
    r, done, _, _, _, _ = rows(N)
    assert r == [-0.5] * 5 and done == [True] * 5
    # The environment ended: every option is done; ended otherwise unless its edge was taken.
    r, done, _, _, _, _ = rows(0, env_terminated=True)
    assert r == [-0.5] * 5 and done == [True] * 5
    # The reachable-state filter: options from states not valid this step get no row.
    _, _, valid, _, _, _ = rows(0, valid=(True, False, False, True))
    assert valid == [True, True, False, False, True]
    # RS: the RM reward is shaped, gamma * Phi(u') - Phi(u1), Phi = 0 past the terminal.
    pot = jnp.asarray([0.5, 0.6, 0.7, 0.8, 0.0], jnp.float32)
    shaped = hrm.option_rows(_transition(E), 2, rm.replace(potential=pot), opts, cfg,
                             shaping=True)[2]
    expect = [1 + 0.9 * 0.6 - 0.5, -0.5 + 0.9 * 0.6 - 0.5, 0.9 * 0.6 - 0.6,
              1 + 0.9 * 0.8 - 0.7, 0.9 * 0.8 - 0.8]
    assert np.allclose(np.asarray(shaped), expect)


def _learner(rm, cells=10, **options):
    U = rm.num_states
    return hrm.build(options, Sizes(obs_size=cells * U, action_size=1, num_actions=4), rm=rm)


@pytest.mark.slow
def test_controller_only_picks_valid_options(rm):
    U, O = rm.num_states, 5
    learner = _learner(rm, epsilon=1.0)
    state = learner.init(jax.random.key(0))
    # Invalid options look best everywhere: greedy choice must still ignore them.
    opts = hrm.rm_options(rm)
    bias = jnp.where(jnp.asarray(opts.valid), 0.0, 100.0)  # [U, O]
    qc = state.q_controller.reshape(-1, U, O) + bias[None]
    state = state.replace(q_controller=qc.reshape(-1, O))
    n = 400
    obs = jnp.arange(n, dtype=jnp.int32) % (10 * U)  # every (cell, u)
    u = np.asarray(obs) % U
    for eps in (1.0, 0.0):
        st = state.replace(config=state.config.replace(epsilon=jnp.float32(eps)))
        actor = learner.init_actor_state(st, jax.random.key(1), n)
        _, actor2 = learner.act(st, obs, actor, jax.random.key(2), True)
        chosen = np.asarray(actor2.option)
        assert (opts.u1[chosen] == u).all()
        assert np.asarray(actor2.start).tolist() == np.asarray(obs).tolist()
    # Greedy acting (no actor state, as evaluation calls it) chooses among valid ones too.
    greedy = jax.vmap(lambda q, v, k: hrm.choose_option(q, v, k, 0.0, False))(
        state.q_controller[obs], jnp.asarray(opts.valid)[u], jax.random.split(
            jax.random.key(4), n))
    assert (opts.u1[np.asarray(greedy)] == u).all()
    actions, none = learner.act(state, obs, None, jax.random.key(5), False)
    assert none is None and actions.shape == (n,)
    # A running option is kept (no re-choice) while the actor state holds it.
    actor = learner.init_actor_state(state, jax.random.key(1), 2)
    actor = actor._replace(option=jnp.asarray([1, -1], jnp.int32))
    _, actor2 = learner.act(state, jnp.asarray([3 * U + 0, 3 * U + 3], jnp.int32), actor,
                            jax.random.key(3), True)
    assert np.asarray(actor2.option).tolist() == [1, 4]
    # Greedy evaluation with an actor state (the loop's init_greedy_state) commits too, and
    # chooses again where the RM state left the running option's start state.
    actor = learner.init_actor_state(state, None, 3)._replace(
        option=jnp.asarray([1, 0, -1], jnp.int32))
    _, actor3 = learner.act(state, jnp.asarray([3 * U + 0, 3 * U + 1, 3 * U + 2], jnp.int32),
                            actor, jax.random.key(6), False)
    assert np.asarray(actor3.option).tolist() == [1, 2, 3]


def _record(rm_state, next_rm_state, label, reward, *, terminated=False, truncated=False,
            cell=5, next_cell=6):
    tr = _transition(label, cell=cell, next_cell=next_cell)
    tr.update(rm_state=jnp.int32(rm_state), next_rm_state=jnp.int32(next_rm_state),
              terminated=jnp.bool_(terminated), truncated=jnp.bool_(truncated))
    tr = jax.tree.map(lambda x: jnp.asarray(x)[None, None], tr)
    return {"transition": tr, "crm": {}, "action": jnp.zeros((1, 1), jnp.int32),
            "reward": jnp.full((1, 1), reward, jnp.float32)}


def test_controller_smdp_update_by_hand(rm):
    U, O = rm.num_states, 5
    learner = _learner(rm)
    state = jax.jit(learner.init)(jax.random.key(0))
    learn = jax.jit(learner.learn_record)  # one program for the four records, not op by op
    qc = state.q_controller.at[6 * U + 1].set(jnp.asarray([5.0, 5.0, 0.3, 5.0, 5.0]))
    state = state.replace(q_controller=qc)
    # Option 0 (0 -> 1) started at (cell 5, u 0), two steps ago, discounted reward 0.5 so far.
    actor = hrm.ActingState(option=jnp.asarray([0]), start=jnp.asarray([5 * U + 0]),
                            ret=jnp.asarray([0.5]), steps=jnp.asarray([2]))
    # A step inside the option (RM stays in 0, reward 0.25): accumulates, no update.
    st1, a1, _ = learn(state, actor, _record(0, 0, 0, 0.25), None)
    assert np.array_equal(np.asarray(st1.q_controller), np.asarray(state.q_controller))
    assert float(a1.ret[0]) == pytest.approx(0.5 + 0.81 * 0.25) and int(a1.steps[0]) == 3
    assert int(a1.option[0]) == 0
    # The option's last step (0 -> 1 on e): R = 0.5, k = 3, bootstrap from the options valid
    # in u' = 1 only (option 2: 0.3, not the 5.0 of the invalid ones).
    st2, a2, m = learn(state, actor, _record(0, 1, E, 0.0), None)
    q0 = float(hrm.HRMConfig().init_value)  # every untouched entry
    target = 0.5 + 0.9 ** 3 * 0.3
    assert float(st2.q_controller[5 * U, 0]) == pytest.approx(q0 + 0.5 * (target - q0))
    assert int(a2.option[0]) == -1 and float(a2.ret[0]) == 0 and int(a2.steps[0]) == 0
    assert float(m["controller_updates"]) == 1
    # Terminated: no bootstrap. Truncated (RM state unchanged): ends, bootstraps from u.
    st3, _, _ = learn(state, actor, _record(0, 4, N, 0.0, terminated=True), None)
    assert float(st3.q_controller[5 * U, 0]) == pytest.approx(q0 + 0.5 * (0.5 - q0))
    st4, a4, _ = learn(state, actor, _record(0, 0, 0, 0.0, truncated=True), None)
    boot = 0.5 + 0.9 ** 3 * q0  # options valid at (cell 6, u 0): both still q0
    assert float(st4.q_controller[5 * U, 0]) == pytest.approx(q0 + 0.5 * (boot - q0))
    assert int(a4.option[0]) == -1


def test_default_initial_q_is_the_originals(rm):
    """The original's tabular hrm/defaults.py: q_init 2.0 for both tables, through the same
    resolution (task defaults, config) a run uses."""
    from rmjax.train.config import merge, resolve_config
    from rmjax.train.defaults import task_defaults

    cfg = resolve_config(merge(task_defaults("office-t3", "hrm"), {
        "env": "office-t3", "algo": "cpb", "learner": "hrm"}))
    state = _learner(rm, **cfg.hrm).init(jax.random.key(0))
    assert np.all(np.asarray(state.q_options) == 2.0)
    assert np.all(np.asarray(state.q_controller) == 2.0)


def test_hrm_learns_office_t3():
    from rmjax.train.config import merge, resolve_config
    from rmjax.train.defaults import task_defaults
    from rmjax.train.run import train

    cfg = resolve_config(merge(task_defaults("office-t3", "hrm"), {
        "env": "office-t3", "algo": "cpb", "learner": "hrm", "steps": 20_000,
        "eval_points": 2}))
    result = train(cfg)
    last = result.rows[-1]
    assert last["step"] == 20_000 and last["eval_return"] > 0  # the greedy policy reaches it
    assert last["rm_goal_terminals"] > 50
    assert result.summary["complete"] and bool(np.asarray(result.summary.get(
        "learner_finite", True)).all())


def test_cli_hrm_and_crm_error(tmp_path, capsys):
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "rmjax", "train", "office-t3", "--learner", "hrm",  # algo: cpb
         "--steps", "5000", "--processes", "inline", "--no-progress", "--out", str(out),
         "--set", "eval_points=1", "--set", "hrm.r_max=2"],
        capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    record = json.loads((out / "config.json").read_text())
    assert record["learner"]["name"] == "hrm" and record["config"]["hrm"]["r_max"] == 2
    assert record["config"]["algo"] == "cpb"  # the default for a learner CRM does not fit
    assert json.loads((out / "summary.json").read_text())["complete"] is True
    for algo in ("crm", "crm-rs"):  # in this process: the error comes before any training
        code, _, err = run_main(capsys, "train", "office-t3", "--learner", "hrm", "--algo",
                                algo, "--steps", "10", "--processes", "inline", "--no-progress",
                                "--out", str(tmp_path / "bad"))
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1, err
        assert "does not combine" in lines[0] and "hrm" in lines[0]
        assert not (tmp_path / "bad").exists()  # refused before --out is created
    from rmjax.train.runner import run_to_dir
    from rmjax.train.config import resolve_config

    from rmjax.errors import UserError

    bad = resolve_config({"env": "office-t3", "learner": "hrm", "algo": "crm", "steps": 10})
    with pytest.raises(UserError, match="does not combine"):
        run_to_dir(bad, tmp_path / "api")
    assert not (tmp_path / "api").exists()  # nor does the library write anything


def test_experiment_file_lists():
    from rmjax.sweep.experiment import load_experiment

    exp = load_experiment(ROOT / "experiments" / "hrm_office.toml")
    names = [r.name for r in exp.runs]
    assert len(names) == 6 and all(r.config.seeds == 60 and r.config.steps == 100_000
                                   for r in exp.runs)
    assert {r.config.learner for r in exp.runs} == {"hrm", "qlearning"}


def test_resume_equals_uninterrupted(tmp_path):
    """The options' and controller's tables and the per-env option state are in the carry:
    a run stopped after a chunk and resumed equals the uninterrupted one."""
    from rmjax.store import checkpoint
    from rmjax.train.config import merge, resolve_config
    from rmjax.train.defaults import task_defaults
    from rmjax.train.loop import make_train
    from rmjax.train.run import train

    cfg = resolve_config(merge(task_defaults("office-t3", "hrm"), {
        "env": "office-t3", "algo": "rs", "learner": "hrm", "steps": 2_000, "seeds": 2,
        "eval_points": 4}))
    trainer = make_train(cfg)
    strip = lambda rows: [{k: ("nan" if v != v else v) for k, v in r.items()  # noqa: E731
                           if k != "wall_time_s"} for r in rows]
    whole = train(cfg, trainer=trainer)
    part = train(cfg, trainer=trainer, out_dir=str(tmp_path), stop_after_chunks=1)
    assert not part.summary["complete"] and checkpoint.exists(tmp_path)
    rest = train(cfg, trainer=trainer, out_dir=str(tmp_path))
    assert rest.resumed_from_chunk == 1 and rest.summary["complete"]
    assert strip(rest.rows) == strip(whole.rows)


def test_craft_experiment_file_lists():
    from rmjax.sweep.experiment import load_experiment

    exp = load_experiment(ROOT / "experiments" / "hrm_craft.toml")
    assert [r.name for r in exp.runs] == ["craft-m1__cpb__hrm", "craft-m1__cpb", "craft-m1__crm"]
