"""Abstract-MDP shaping (issue 12, seed 000): the counts and the estimated MDP on a tiny hand
sequence, value iteration on a known abstract MDP, ``Phi(s') = 0`` on terminal steps, the
category mask, the config errors, and short office-t3 runs (learning, resume)."""

from __future__ import annotations

import types
from pathlib import Path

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
    state, (z, z2, c, term) = sh.observe(sh.init(1), steps, rows)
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
    state2, _ = sh_loops.observe(sh_loops.init(1), steps, rows)
    assert float(state2.counts[0, 0, 0]) == 1.0
    assert float(state2.counts.sum()) == float(state.counts.sum()) + 1


def test_label_abstraction_uses_the_label_that_entered_the_state():
    sh = shaping(abstraction="labels")  # props a, b: 4 abstract states, end state 4
    steps, rows = record([
        (0, 0, 1, 0, 0.0, False, False),  # start (label 0) -> a cell: 0 -> 1
        (0, 0, 1, 0, 0.0, False, False),  # still on a: 1 -> 1 (self-loop, not counted)
        (0, 0, 2, 0, 0.0, False, True),   # to b, then truncated (not terminal): 1 -> 2
        (0, 0, 0, 0, 0.0, False, False),  # new episode starts with label 0: 0 -> 0
    ])
    state, (z, z2, _, _) = sh.observe(sh.init(1), steps, rows)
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
    ({"shaping": "abstract-mdp", "algo": "crm"}, "--algo cpb only"),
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
        state, _ = sh.observe(sh.init(1), steps, rows)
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
    from rmjax.train import checkpoint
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
