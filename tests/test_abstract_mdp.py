"""Abstract-MDP shaping (issue 12, seed 000): the counts and the estimated MDP on a tiny hand
sequence, value iteration on a known abstract MDP, ``Phi(s') = 0`` on terminal steps, the
category mask, the config errors, and short office-t3 runs (learning, resume). Replay
learners: rows stored with their tags and shaped at sample time with the current potential
(both replay modes, CPB and CRM, uniform and prioritized; continuous-action categories by a
factory), CRM rows' own abstract states, a tiny water DQN run that resumes bit-identically,
and tiny DDPG runs on the slider task."""

from __future__ import annotations

import functools
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.errors import UserError
from rmjax.experience import abstract
from rmjax.experience.rows import Batch
from rmjax.train.config import merge, resolve_config
from rmjax.train.defaults import task_defaults

ROOT = Path(__file__).resolve().parents[1]


def fake_env(num_states=3, props=("a", "b"), num_actions=4):
    rm = types.SimpleNamespace(num_states=num_states, props=props)
    return types.SimpleNamespace(rm=rm, unwrapped=types.SimpleNamespace(num_actions=num_actions))


def record(seq):
    """``[K, N=1]`` loop record and CPB rows from ``(u, u2, label, action, reward,
    terminated, truncated)`` tuples (the obs is unused by the built-in abstractions)."""
    col = lambda i, dt: jnp.asarray([[s[i]] for s in seq], dt)  # noqa: E731
    u, u2 = col(0, jnp.int32), col(1, jnp.int32)
    label, action, reward = col(2, jnp.int32), col(3, jnp.int32), col(4, jnp.float32)
    term, trunc = col(5, bool), col(6, bool)
    obs = jnp.zeros(u.shape + (1,), jnp.float32)
    tr = {"obs_env": obs, "next_obs_env": obs, "rm_state": u, "next_rm_state": u2,
          "label": label, "terminated": term, "truncated": trunc}
    steps = {"transition": tr, "action": action, "reward": reward}
    rows = Batch(obs_env=obs, rm_state=u, action=action, reward=reward, next_obs_env=obs,
                 next_rm_state=u2, terminal=term)
    return steps, rows


def shaping(env=None, **cfg):
    env = env or fake_env()
    return abstract.make(abstract.AbstractMDPConfig.from_dict(cfg), env, 0.9)


def test_counts_and_estimated_mdp_by_hand():
    # RM states 0..2 (U = 3, the end state is 3); actions 0, 1 -> category 0, 2, 3 -> 1.
    sh = shaping(abstraction="rm_state", categories=[0, 0, 1, 1])
    steps, rows = record([
        (0, 0, 0, 0, 0.0, False, False),  # a self-loop: not counted
        (0, 1, 0, 2, 0.0, False, False),  # 0 -c1-> 1
        (1, 2, 0, 0, 0.5, False, False),  # 1 -c0-> 2, reward 0.5
        (2, 3, 0, 1, 1.0, True, False),   # 2 -c0-> end (the RM's terminal), reward 1
        (0, 1, 0, 0, 0.0, False, False),  # next episode: 0 -c0-> 1
        (0, 1, 0, 3, 1.0, False, False),  # 0 -c1-> 1 again, reward 1
    ])
    state, tags = sh.observe(sh.init(1), steps)
    z2, c = tags.next_z, tags.category
    want = np.zeros((3, 2, 4))
    want[0, 1, 1] = 2
    want[1, 0, 2] = 1
    want[2, 0, 3] = 1
    want[0, 0, 1] = 1
    np.testing.assert_array_equal(state.counts, want)
    P, R, n = abstract.estimate(state.counts, state.reward_sum)
    np.testing.assert_allclose(n, [[1, 2], [1, 0], [1, 0]])
    np.testing.assert_allclose(R, [[0, 0.5], [0.5, 0], [1, 0]])  # running means
    np.testing.assert_allclose(P[0, 1], [0, 1, 0, 0])
    np.testing.assert_allclose(P[2, 0], [0, 0, 0, 1])
    np.testing.assert_array_equal(z2[:, 0], [0, 1, 2, 3, 1, 1])
    np.testing.assert_array_equal(c[:, 0], [0, 1, 0, 0, 0, 1])
    # With self-loops the first step counts too.
    sh_loops = shaping(abstraction="rm_state", categories=[0, 0, 1, 1], self_loops=True)
    state2, _ = sh_loops.observe(sh_loops.init(1), steps)
    assert float(state2.counts[0, 0, 0]) == 1.0
    assert float(state2.counts.sum()) == float(state.counts.sum()) + 1



def test_a_dropped_step_is_not_counted():
    """A host env's dropped step (no valid counterfactual row: rmjax.hostenv.task) is no
    transition of the abstract MDP, whatever the RM states it records."""
    sh = shaping(abstraction="rm_state", categories=[0, 0, 1, 1])
    steps, _ = record([(0, 1, 0, 2, 0.0, False, False), (1, 2, 0, 0, 3.0, False, True),
                       (0, 1, 0, 0, 1.0, False, False)])
    valid = jnp.asarray([[[True, False, False]], [[False, False, False]],
                         [[True, True, True]]])  # [K, N=1, U]; step 1 dropped
    steps["transition"]["crm_valid"] = valid
    state, _ = sh.observe(sh.init(1), steps)
    want = np.zeros((3, 2, 4))
    want[0, 1, 1] = 1
    want[0, 0, 1] = 1
    np.testing.assert_array_equal(state.counts, want)
    assert float(state.reward_sum.sum()) == 1.0

def test_label_abstraction_uses_the_label_that_entered_the_state():
    sh = shaping(abstraction="labels")  # props a, b: 4 abstract states, end state 4
    steps, rows = record([
        (0, 0, 1, 0, 0.0, False, False),  # start (label 0) -> a cell: 0 -> 1
        (0, 0, 1, 0, 0.0, False, False),  # still on a: 1 -> 1 (self-loop, not counted)
        (0, 0, 2, 0, 0.0, False, True),   # to b, then truncated (not terminal): 1 -> 2
        (0, 0, 0, 0, 0.0, False, False),  # new episode starts with label 0: 0 -> 0
    ])
    state, tags = sh.observe(sh.init(1), steps)
    z, z2 = tags.z, tags.next_z
    np.testing.assert_array_equal(z[:, 0], [0, 1, 1, 0])
    np.testing.assert_array_equal(z2[:, 0], [1, 1, 2, 0])
    assert float(state.counts[0, 0, 1]) == 1 and float(state.counts[1, 0, 2]) == 1
    assert float(state.counts.sum()) == 2
    assert int(state.prev_label[0]) == 0
    prod = shaping(abstraction="rm_state_labels")
    assert prod.num_states == 3 * 4


def test_value_iteration_on_a_known_abstract_mdp():
    # z0: c0 -> z1 (reward 0), c1 -> end (reward 0.5); z1: c0 -> end (reward 1); z2 unseen.
    counts = np.zeros((3, 2, 4), np.float32)
    reward_sum = np.zeros((3, 2), np.float32)
    counts[0, 0, 1] = 4
    counts[0, 1, 3], reward_sum[0, 1] = 2, 1.0
    counts[1, 0, 3], reward_sum[1, 0] = 3, 3.0
    v = abstract.value_iteration(jnp.asarray(counts), jnp.asarray(reward_sum), 0.9, 50)
    np.testing.assert_allclose(v, [0.9, 1.0, 0.0, 0.0], atol=1e-6)
    # z0's first category now reaches z1 only half the time (else the end, reward 0).
    counts[0, 0, 3] = 4
    v = abstract.value_iteration(jnp.asarray(counts), jnp.asarray(reward_sum), 0.9, 50)
    np.testing.assert_allclose(v, [0.5, 1.0, 0.0, 0.0], atol=1e-6)
    # A self-loop (the MDP stays with probability 1/2): V1 = 1 / (1 - 0.45) * 0.5.
    counts[1, 0, 1] = 3
    v = abstract.value_iteration(jnp.asarray(counts), jnp.asarray(reward_sum), 0.9, 400)
    np.testing.assert_allclose(v[1], 0.5 / (1 - 0.45), rtol=1e-5)


def test_value_iteration_reruns_every_k_iterations():
    sh = shaping(abstraction="rm_state", update_every=3)
    steps, rows = record([(2, 3, 0, 0, 1.0, True, False)])
    state = sh.init(1)
    values = []
    for _ in range(4):
        state, _ = sh.shape(state, steps, rows)
        values.append(float(state.value[2]))
    assert values[:2] == [0.0, 0.0] and values[2] == pytest.approx(1.0) and values[3] == values[2]
    assert int(state.iteration) == 4


def test_phi_next_is_zero_on_terminal_steps():
    sh = shaping(abstraction="rm_state")
    value = jnp.asarray([0.5, 0.7, 0.9, 0.0])
    z, z2 = jnp.asarray([0, 1, 2]), jnp.asarray([1, 1, 1])
    terminal = jnp.asarray([False, False, True])
    F = sh.shaping_term(value, z, z2, jnp.zeros(3, jnp.int32), terminal)
    np.testing.assert_allclose(F, [0.9 * 0.7 - 0.5, 0.9 * 0.7 - 0.7, -0.9], rtol=1e-6)
    # Through shape(): the terminal row's reward is r - Phi(s), whatever z' it names.
    steps, rows = record([(2, 3, 0, 0, 1.0, True, False)])
    state = sh.init(1)._replace(value=value)
    sh_no_vi = shaping(abstraction="rm_state", update_every=1000)
    _, shaped = sh_no_vi.shape(state, steps, rows)
    assert float(shaped.reward[0, 0]) == pytest.approx(1.0 - 0.9)


def test_category_mask_keeps_f_on_chosen_categories_only():
    # attack = category 1 (action 3), defense = category 0 (moves 0..2)
    sh = shaping(abstraction="rm_state", categories=[0, 0, 0, 1], shape_categories=[1])
    value = jnp.asarray([0.5, 0.7, 0.9, 0.0])
    z, z2 = jnp.asarray([0, 0]), jnp.asarray([1, 1])
    F = sh.shaping_term(value, z, z2, sh.category_of[jnp.asarray([0, 3])],
                        jnp.asarray([False, False]))
    np.testing.assert_allclose(F, [0.0, 0.9 * 0.7 - 0.5], rtol=1e-6)
    both = shaping(abstraction="rm_state", categories=[0, 0, 0, 1])
    np.testing.assert_array_equal(both.shaped, [True, True])


@pytest.mark.parametrize("values, message", [
    ({"abstract_mdp": {"gamma": 0.9}}, "shaping is 'none'"),
    ({"shaping": "abstract-mdp", "algo": "rs"}, "--algo cpb or crm only"),
    ({"shaping": "abstract-mdp", "algo": "crm-rs"}, "--algo cpb or crm only"),
    ({"shaping": "abstract-mdp", "algo": "cpb", "abstract_mdp": {"categories": "nocolon"}},
     "abstract_mdp.categories must be a list of category indices or 'package.module:factory'"),
    ({"shaping": "abstract-mdp", "algo": "cpb", "abstract_mdp": {"k": 1}},
     "unknown key 'abstract_mdp.k'"),
    ({"shaping": "abstract-mdp", "algo": "cpb", "abstract_mdp": {"gamma": 1.0}},
     "abstract_mdp.gamma must be in [0, 1)"),
    ({"shaping": "abstract-mdp", "algo": "cpb", "abstract_mdp": {"update_every": 0}},
     "abstract_mdp.update_every must be an integer >= 1"),
    ({"shaping": "abstract-mdp", "algo": "cpb", "abstract_mdp": {"categories": []}},
     "abstract_mdp.categories must be a non-empty list"),
])
def test_config_errors_are_one_line(values, message):
    with pytest.raises(UserError) as exc:
        resolve_config({"env": "office-t3", **values})
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_build_errors_are_one_line():
    from rmjax.train.loop import make_train

    for table, message in [({"categories": [0, 1]}, "has 2 entries but the env has 4"),
                           ({"shape_categories": [2]}, "name no category"),
                           ({"abstraction": "nope"}, "unknown abstract_mdp.abstraction"),
                           ({"abstraction": "no.such.module:f"}, "does not load")]:
        cfg = resolve_config({"env": "office-t3", "algo": "cpb", "shaping": "abstract-mdp",
                              "abstract_mdp": table})
        with pytest.raises(UserError, match=message):
            make_train(cfg)
    cfg = resolve_config({"env": "office-t3", "algo": "cpb", "shaping": "abstract-mdp",
                          "learner": "hrm"})
    with pytest.raises(UserError, match="online"):
        make_train(cfg)


def test_a_user_abstraction_by_registry():
    def coarse(env):  # RM states 0 and 1 together, the rest apart
        U = env.rm.num_states
        return abstract.Abstraction(U - 1, lambda obs, u, label: jnp.maximum(u - 1, 0))

    abstract.register_abstraction("test-coarse", coarse)
    try:
        sh = shaping(abstraction="test-coarse")
        assert sh.num_states == 2
        steps, rows = record([(0, 1, 0, 0, 0.0, False, False), (1, 2, 0, 0, 0.0, False, False)])
        state, _ = sh.observe(sh.init(1), steps)
        assert float(state.counts.sum()) == 1 and float(state.counts[0, 0, 1]) == 1
    finally:
        abstract.ABSTRACTIONS.pop("test-coarse")


def office_config(**values):
    return resolve_config(merge(task_defaults("office-t3"), {"env": "office-t3", **values}))


SHAPED = {"algo": "cpb", "shaping": "abstract-mdp",
          "abstract_mdp": {"abstraction": "rm_state", "update_every": 10}}


def test_short_office_t3_run_learns_the_abstract_mdp():
    """A short run finishes, and the abstract MDP it learned orders the RM states along the
    task (the goal state's predecessor is worth most; the start least, yet above 0 once the
    task was completed in training)."""
    from rmjax.train.run import train

    cfg = office_config(**SHAPED, seeds=2, steps=20_000, eval_points=2)
    result = train(cfg)
    assert result.summary["complete"] and result.summary["steps"] == 20_000
    shaping = result.carry.learner.shaping
    U = 4  # office-t3: u0 -> (coffee, mail in either order) -> u3 -> office
    assert shaping.counts.shape == (2, U, 1, U + 1)
    value = np.asarray(shaping.value)
    for seed in range(2):
        assert float(shaping.reward_sum[seed, U - 1, 0]) > 0  # the task was completed
        assert 0 < value[seed, 0] < value[seed, U - 1]
        assert value[seed, U] == 0
    assert int(shaping.iteration[0]) == 20_000
    assert all(np.isfinite(r["reward_per_step"]) for r in result.rows)


def test_resume_gives_identical_rows(tmp_path):
    """The abstract MDP (counts, rewards, V, each env's last label, the iteration counter) is
    in the carry: a run stopped after a chunk and resumed equals the uninterrupted one."""
    from rmjax.store import checkpoint
    from rmjax.train.loop import make_train
    from rmjax.train.run import train

    cfg = office_config(algo="cpb", shaping="abstract-mdp", seeds=2, steps=3_000,
                        eval_points=3, num_envs=2,
                        abstract_mdp={"abstraction": "rm_state_labels", "update_every": 7,
                                      "categories": [0, 0, 1, 1], "shape_categories": [1]})
    trainer = make_train(cfg)
    strip = lambda rows: [{k: ("nan" if v != v else v) for k, v in r.items()  # noqa: E731
                           if k != "wall_time_s"} for r in rows]
    whole = train(cfg, trainer=trainer)
    part = train(cfg, trainer=trainer, out_dir=str(tmp_path), stop_after_chunks=1)
    assert not part.summary["complete"] and checkpoint.exists(tmp_path)
    rest = train(cfg, trainer=trainer, out_dir=str(tmp_path))
    assert rest.resumed_from_chunk == 1 and rest.summary["complete"]
    assert strip(rest.rows) == strip(whole.rows)
    np.testing.assert_array_equal(rest.carry.learner.shaping.counts,
                                  whole.carry.learner.shaping.counts)
    assert trainer.learner.info["abstract_mdp"]["update_every"] == 7


def test_office_t3_crm_with_abstract_mdp_shaping_runs():
    """Tabular CRM: every counterfactual row is shaped with its own RM state's potential; the
    abstract MDP counts the real steps only (as under CPB)."""
    from rmjax.train.run import train

    cfg = office_config(algo="crm", shaping="abstract-mdp", seeds=1, steps=5_000,
                        eval_points=1, abstract_mdp={"abstraction": "rm_state"})
    result = train(cfg)
    assert result.summary["complete"]
    shaping = result.carry.learner.shaping
    assert 0 < float(shaping.counts.sum()) <= 5_000
    assert np.all(np.isfinite(np.asarray(shaping.value)))
    assert all(np.isfinite(r["reward_per_step"]) for r in result.rows)


def test_shaping_off_leaves_the_learner_state_alone():
    from rmjax.train.loop import make_train

    trainer = make_train(office_config(algo="cpb", steps=10, eval_points=1))
    assert "abstract_mdp" not in trainer.learner.info
    import jax

    state = trainer.learner.init(jax.random.PRNGKey(0))
    assert not hasattr(state, "shaping")


def test_experiment_file_lists():
    from rmjax.sweep.experiment import load_experiment

    exp = load_experiment(ROOT / "experiments" / "abstract_mdp_office.toml")
    names = sorted(r.name for r in exp.runs)
    assert names == sorted(["office__cpb", "office__rs", "office-t3__cpb", "office-t3__rs",
                            "office__cpb__abstract-mdp", "office-t3__cpb__abstract-mdp"])
    assert all(r.config.seeds == 60 and r.config.steps == 100_000 for r in exp.runs)
    shaped = [r.config for r in exp.runs if r.config.shaping == "abstract-mdp"]
    assert len(shaped) == 2 and all(c.abstract_mdp["abstraction"] == "rm_state" for c in shaped)


# -- replay learners: shaping at sample time ------------------------------------------------------
def sign_categories(env):
    """Continuous actions: category 1 where the first action component is positive (the import
    path ``test_abstract_mdp:sign_categories``)."""
    return abstract.ActionCategories(2, lambda a: (a[0] > 0).astype(jnp.int32))


def replay_shaping(rm, **cfg):
    env = types.SimpleNamespace(rm=rm, unwrapped=types.SimpleNamespace())  # continuous actions
    return abstract.make(abstract.AbstractMDPConfig.from_dict(cfg), env, 0.9)


# Two of the eight cases in the default run cover both modes, both algorithms and both
# replays; the other six compile their own programs and run with `make test-slow`.
_DEFAULT_SHAPED_ROWS = {("ground", "crm", False), ("rows", "cpb", True)}


@pytest.mark.parametrize("mode, algo, prioritized", [
    pytest.param(m, a, p, marks=() if (m, a, p) in _DEFAULT_SHAPED_ROWS else pytest.mark.slow)
    for m in ("ground", "rows") for a in ("cpb", "crm") for p in (False, True)])
def test_replay_rows_are_shaped_at_sample_time_with_the_current_potential(mode, algo,
                                                                        prioritized):
    """Rows go into the replay with their abstract states and category; a sampled batch's F is
    ``gamma * V(u') - V(u)`` of each row's own RM states under the potential of sample time
    (``V(u') = 0`` on terminal rows), 0 on category-0 rows. Checked by hand from the rows
    themselves, for two potentials set after the rows were stored."""
    from rmjax.experience import prioritized as pr
    from rmjax.experience import replay
    from test_replay import U, synthetic_steps, tiny_rm

    rm = tiny_rm()
    sh = replay_shaping(rm, abstraction="rm_state", categories="test_abstract_mdp:sign_categories",
                        shape_categories=[1])
    assert sh.num_categories == 2 and sh.shaped.tolist() == [False, True]
    t0, _, a0, _ = synthetic_steps(rm, 0, batch_shape=(1,))
    buf = replay.init(mode, 64, jax.tree.map(lambda x: x[0], t0), rm, example_action=a0[0],
                      algo=algo, tags_example=sh.tags_example())
    pri = pr.init(buf, U, algo) if prioritized else None
    astate = sh.init(2)
    # The library's steps jitted, as the trainer runs them (op by op: ~120 small programs).
    update = jax.jit(functools.partial(sh.update, crm=algo == "crm"))
    add = jax.jit(lambda buf, t, c, a, tags: replay.add_steps(buf, t, c, a, rm, tags))
    add_pri = jax.jit(lambda pri, buf, t: pr.add_steps(pri, buf, t, 0.6))
    sample = jax.jit(lambda buf, key: replay.sample(buf, key, 256, rm, algo))
    sample_pri = jax.jit(lambda pri, buf, key: pr.sample(pri, buf, key, 256, rm, algo, 0.4)[0])
    shape_rows = jax.jit(sh.shape_rows)
    for i in range(3):
        t, c, a, r = synthetic_steps(rm, 8 * i, batch_shape=(4, 2), seed=i)
        steps = {"transition": t, "crm": c, "action": a, "reward": r}
        astate, tags = update(astate, steps)
        if pri is not None:
            pri = add_pri(pri, buf, t)
        buf = add(buf, t, c, a, tags)
    assert float(astate.counts.sum()) > 0 and int(astate.iteration) == 3
    for i, value in enumerate([jnp.asarray([0.5, 0.7, 1.3, 0.0]),
                               jnp.asarray([2.0, -1.0, 0.25, 0.0])]):
        key = jax.random.PRNGKey(i)
        rows = sample(buf, key) if pri is None else sample_pri(pri, buf, key)
        shaped = shape_rows(value, rows)
        v, u, u2 = np.asarray(value), np.asarray(rows.rm_state), np.asarray(rows.next_rm_state)
        terminal = np.asarray(rows.terminal) | (u2 >= U)
        attack = np.asarray(rows.action)[:, 0] > 0
        want = np.where(attack, 0.9 * np.where(terminal, 0.0, v[np.minimum(u2, U)]) - v[u], 0.0)
        np.testing.assert_allclose(np.asarray(shaped.reward - rows.reward), want, rtol=1e-6,
                                   atol=1e-6)
        assert terminal.any() and (~terminal).any() and attack.any() and (~attack).any()
        # the tags name the rows' own abstract states (rm_state: z = u; the end state Z = U)
        np.testing.assert_array_equal(np.asarray(rows.tags.z), u)
        np.testing.assert_array_equal(np.asarray(rows.tags.next_z), np.where(terminal, U, u2))
        if algo == "crm":
            assert len(np.unique(u)) == U  # counterfactual rows of every RM state drawn


def test_crm_rows_get_their_own_abstract_states():
    """Under CRM row u of a step is the state (obs, u, entry label): with the product
    abstraction each row has its own z; z' is the row's next RM state with the step's label,
    or the end state where that row is terminal. Only the real steps are counted."""
    from test_replay import U, synthetic_steps, tiny_rm

    rm = tiny_rm()
    sh = replay_shaping(rm, abstraction="rm_state_labels")
    L, Z = 4, U * 4
    t, c, a, r = synthetic_steps(rm, 0, batch_shape=(4, 2), seed=3)
    steps = {"transition": t, "crm": c, "action": a, "reward": r}
    state, step_tags = sh.observe(sh.init(2), steps)
    real = sh.row_tags(steps, step_tags, crm=False)
    rows = sh.row_tags(steps, step_tags, crm=True)
    assert rows.z.shape == (4, 2, U) and real.z.shape == (4, 2)
    label = np.asarray(t["label"])
    ended = np.asarray(t["terminated"] | t["truncated"])
    entry = np.concatenate([np.zeros((1, 2), int), np.where(ended[:-1], 0, label[:-1])])
    np.testing.assert_array_equal(np.asarray(step_tags.entry_label), entry)
    np.testing.assert_array_equal(np.asarray(rows.z),
                                  np.arange(U)[None, None, :] * L + entry[..., None])
    nxt = np.asarray(c["next_state"])
    row_terminal = np.asarray(c["done"]) | np.asarray(t["env_terminated"])[..., None]
    np.testing.assert_array_equal(np.asarray(rows.next_z),
                                  np.where(row_terminal, Z, nxt * L + label[..., None]))
    # the real row of each step is among them, with the tags the counts used
    u = np.asarray(t["rm_state"])
    pick = lambda x: np.take_along_axis(np.asarray(x), u[..., None], -1)[..., 0]  # noqa: E731
    np.testing.assert_array_equal(pick(rows.z), np.asarray(real.z))
    np.testing.assert_array_equal(pick(rows.next_z), np.asarray(real.next_z))
    assert float(state.counts.sum()) <= 8  # real steps only


def test_continuous_categories_need_a_factory():
    from test_replay import tiny_rm

    with pytest.raises(ValueError, match="as a list needs discrete actions"):
        replay_shaping(tiny_rm(), categories=[0, 1])
    one = replay_shaping(tiny_rm())
    assert one.num_categories == 1
    np.testing.assert_array_equal(one.categorize(jnp.ones((3, 2, 2))), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="does not load"):
        replay_shaping(tiny_rm(), categories="no.such.module:f")


def water_shaped_config(**values):
    from test_dqn import water_config

    base = water_config(**values).model_dump()
    return resolve_config({**base, "shaping": "abstract-mdp",
                           "abstract_mdp": {"abstraction": "rm_state_labels", "update_every": 3}})


@pytest.mark.slow  # heavy compile; `make test-slow`
@pytest.mark.parametrize("learner, algo, mode, options", [
    ("ddqn", "crm", "rows", {"prioritized": True}),
    pytest.param("dqn", "cpb", "ground", {}, marks=pytest.mark.slow),
])
def test_water_dqn_with_abstract_mdp_shaping_runs_and_resumes(tmp_path, learner, algo, mode,
                                                              options):
    """A tiny DQN run on water-single-m1 with abstract-MDP shaping runs, stays finite, keeps
    the abstract MDP and the rows' tags in its carry, and a run resumed from a checkpoint
    equals the uninterrupted one leaf for leaf."""
    cfg = water_shaped_config(learner=learner, algo=algo, replay_mode=mode, **options)
    trainer = make_train_(cfg)
    whole = train_(cfg, trainer=trainer)
    assert whole.summary["complete"]
    assert all(np.isfinite(r["reward_per_step"]) and np.isfinite(r["eval_return"])
               for r in whole.rows)
    state = whole.carry.learner
    assert bool(trainer.learner.is_finite(jax.tree.map(lambda x: x[0], state)))
    shaping = state.shaping
    assert np.asarray(shaping.iteration).tolist() == [120, 120]
    counts = np.asarray(shaping.counts)  # [seeds, Z, C, Z + 1]: Z = U * 2^P
    assert counts.shape[1:] == (192, 1, 193) and counts.sum() > 0 and counts.min() >= 0
    tags = state.replay.data.tags if mode == "rows" else state.replay.data["tags"]
    assert tags.z.shape[0] == 2  # per seed
    assert trainer.learner.info["abstract_mdp"]["abstraction"] == "rm_state_labels"
    train_(cfg, trainer=trainer, out_dir=str(tmp_path), stop_after_chunks=2)
    resumed = train_(cfg, trainer=trainer, out_dir=str(tmp_path))
    assert resumed.resumed_from_chunk == 2
    strip = lambda rows: [{k: ("nan" if v != v else v) for k, v in r.items()  # noqa: E731
                           if k != "wall_time_s"} for r in rows]
    assert strip(resumed.rows) == strip(whole.rows)
    for a, b in zip(jax.tree.leaves(whole.carry.learner), jax.tree.leaves(resumed.carry.learner)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def make_train_(cfg):
    from rmjax.train.loop import make_train

    return make_train(cfg)


def train_(cfg, **kw):
    from rmjax.train.run import train

    return train(cfg, **kw)


SLIDER = f"{ROOT / 'tests' / 'data' / 'slider_task.py'}:make_task"
# Every step pays: a -> b (0.5), b -> end (1): two-step episodes, so the abstract MDP learns
# V(b) = 1, V(a) = 0.5 + 0.9 * 1 within a few iterations, whatever the policy does.
EVERY_STEP_RM = """rm every_step
props left right
states a b
initial a
terminal done
a -> b : true reward 0.5
b -> done : true reward 1
"""


def slider_config(rm_file, **values):
    return resolve_config(merge(task_defaults(SLIDER, "ddpg"), {
        "env": SLIDER, "learner": "ddpg", "algo": "cpb", "seeds": 2, "steps": 200,
        "steps_per_iteration": 20, "updates_per_iteration": 4, "eval_points": 1,
        "eval_episodes": 1, "replay_capacity": 200, "env_options": {"rm": str(rm_file)},
        "ddpg": {"hidden": [8], "batch_size": 8, "noise": "normal_0.2",
                 "normalize_obs": False}, **values}))


@pytest.mark.slow  # heavy compile; `make test-slow`
def test_ddpg_on_the_slider_with_abstract_mdp_shaping(tmp_path):
    """DDPG (continuous actions, two categories by a factory, F on category 1 only) learns the
    abstract MDP of a task that pays every step and trains on the shaped rewards: its critic
    differs from the unshaped CPB run's, which has the same keys."""
    rm_file = tmp_path / "every_step.rm"
    rm_file.write_text(EVERY_STEP_RM)
    shaped_cfg = slider_config(rm_file, shaping="abstract-mdp", abstract_mdp={
        "update_every": 1, "categories": "test_abstract_mdp:sign_categories",
        "shape_categories": [1]})
    shaped = train_(shaped_cfg)
    plain = train_(slider_config(rm_file))
    assert shaped.summary["complete"] and plain.summary["complete"]
    assert all(np.isfinite(r["reward_per_step"]) for r in shaped.rows)
    shaping = shaped.carry.learner.shaping
    counts = np.asarray(shaping.counts)  # [seeds, Z=2, C=2, Z+1]
    assert counts.shape == (2, 2, 2, 3)
    assert np.all(counts[:, :, 0].sum(axis=(1, 2)) > 0) and np.all(counts[:, :, 1].sum(axis=(1, 2)) > 0)
    np.testing.assert_allclose(np.asarray(shaping.value), [[1.4, 1.0, 0.0]] * 2, rtol=1e-6)
    a = jax.tree.leaves(shaped.carry.learner.learner.critic_params)
    b = jax.tree.leaves(plain.carry.learner.learner.critic_params)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in a)
    assert any(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(a, b))


def test_water_experiment_file_lists():
    from rmjax.sweep.experiment import load_experiment

    exp = load_experiment(ROOT / "experiments" / "abstract_mdp_water.toml")
    names = sorted(r.name for r in exp.runs)
    assert names == ["water-single-m1__cpb", "water-single-m1__cpb__abstract-mdp",
                     "water-single-m1__rs"]
    from rmjax.train.defaults import learner_name

    for run in exp.runs:
        c = run.config  # the water task's default learner, the original's deepq
        assert learner_name(c) == "ddqn" and c.dqn["dueling"] is True
        assert c.seeds == 2 and c.steps == 2_000_000
    shaped = [r.config for r in exp.runs if r.config.shaping == "abstract-mdp"]
    assert len(shaped) == 1 and shaped[0].abstract_mdp["update_every"] == 1000
