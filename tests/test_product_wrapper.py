"""The RM product wrapper on a tiny pure-JAX environment (fast), the registry, `rmjax env`."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State
from click.testing import CliRunner

import rmjax.envs
import rmjax.rm as rmlib
from rmjax.cli import cli
from rmjax.envs import RMProductEnv, Task
from rmjax.errors import UserError


class LineEnv(Env):
    """x' = x + a on a line; obs [x, 1]; terminates (done=1) at |x| >= 10; reward 123 (ignored)."""

    def reset(self, rng):
        x = jax.random.uniform(rng, (), minval=-0.1, maxval=0.1)
        return State(pipeline_state=x, obs=jnp.stack([x, 1.0]), reward=jnp.float32(0),
                     done=jnp.float32(0), metrics={"x": x}, info={"env_counter": jnp.int32(0)})

    def step(self, state, action):
        x = state.pipeline_state + action[0]
        info = dict(state.info)
        info["env_counter"] = state.info["env_counter"] + 1
        # Like brax's own envs that never end, keep the incoming `done` unless terminating.
        done = jnp.where(jnp.abs(x) >= 10, 1.0, state.done)
        return state.replace(pipeline_state=x, obs=jnp.stack([x, 1.0]), reward=jnp.float32(123),
                             done=done, metrics={"x": x}, info=info)

    @property
    def observation_size(self):
        return 2

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "line"


# States 0 -> 1 on `a` (x > 1), 1 -> goal on `b` (x < -1), `c` (x > 5) in state 1 falls off.
TOY_RM = """0
[2]
(0,0,'!a',RewardControl())
(0,1,'a',ConstantRewardFunction(1))
(1,2,'b',ConstantRewardFunction(10))
(1,1,'!b&!c',RewardControl())
"""


def _labels(state, action, nxt):
    x = nxt.pipeline_state
    return jnp.stack([x > 5, x < -1, x > 1])  # c, b, a: a different order than rm.props


def _features(state, action, nxt):
    return {"control": -0.5 * jnp.sum(action**2)}


def _events(u, u2, label):
    return {"advanced": (u2 != u).astype(jnp.float32)}


def make_toy(episode_length=6, **kw) -> RMProductEnv:
    rm = rmlib.compile_rm(rmlib.loads(TOY_RM, "original"))
    task = Task(name="toy", env=LineEnv(), prop_names=("c", "b", "a"), label_fn=_labels,
                feature_fn=kw.pop("feature_fn", _features), rm=rm,
                episode_length=episode_length, event_fn=_events,
                time_limit_terminal=kw.pop("time_limit_terminal", False))
    return RMProductEnv(task)


@pytest.fixture(scope="module")
def toy():
    env = make_toy()
    return env, jax.jit(env.reset), jax.jit(env.step)


def run(step, state, actions):
    out = []
    for a in actions:
        state = step(state, jnp.array([a], jnp.float32))
        out.append(state)
    return out


def test_sizes_and_obs(toy):
    env, reset, step = toy
    assert env.env_observation_size == 2 and env.num_rm_states == 2
    assert env.observation_size == 4 and env.action_size == 1
    s = reset(jax.random.PRNGKey(0))
    np.testing.assert_allclose(s.obs[:2], s.info["obs_env"])
    np.testing.assert_array_equal(s.obs[2:], [1.0, 0.0])
    (s1,) = run(step, s, [2.0])  # x > 1: `a`, RM 0 -> 1, reward 1
    assert int(s1.info["rm_state"]) == 1 and float(s1.reward) == 1.0
    np.testing.assert_allclose(s1.obs, [float(s.pipeline_state) + 2.0, 1.0, 0.0, 1.0], rtol=1e-6)
    assert float(s1.done) == 0.0
    assert float(s1.info["transition"]["events"]["advanced"]) == 1.0


def test_label_packing_follows_rm_props(toy):
    env, reset, step = toy
    s = reset(jax.random.PRNGKey(1))
    (s1,) = run(step, s, [6.0])  # x > 5 and x > 1: c and a
    props = env.rm.props
    got = {p for i, p in enumerate(props) if int(s1.info["label"]) >> i & 1}
    assert got == {"a", "c"}


def test_goal_terminates_and_autoreset_resets_rm(toy):
    env, reset, step = toy
    s = reset(jax.random.PRNGKey(2))
    s1, s2, s3 = run(step, s, [2.0, -5.0, 0.0])  # 0 -> 1, then x < -1: goal
    tr = s2.info["transition"]
    assert float(s2.reward) == 10.0 and float(s2.done) == 1.0
    assert bool(tr["terminated"]) and not bool(tr["truncated"]) and not bool(tr["env_terminated"])
    assert int(tr["rm_state"]) == 1 and int(tr["next_rm_state"]) == env.rm.terminal_index
    assert float(s2.info["truncation"]) == 0.0
    # next_obs_env is the pre-reset observation; the state itself was reset (env and RM).
    np.testing.assert_allclose(tr["next_obs_env"][0], float(s1.pipeline_state) - 5.0, rtol=1e-6)
    assert int(s2.info["rm_state"]) == 0 and int(s2.info["steps"]) == 0
    assert abs(float(s2.pipeline_state)) <= 0.1 and abs(float(s2.info["obs_env"][0])) <= 0.1
    np.testing.assert_array_equal(s2.obs[2:], [1.0, 0.0])
    assert int(s2.info["env_counter"]) == 0  # the inner env's info was reset too
    # The step after an auto-reset is an ordinary step (the product's done is not carried
    # into the inner env: LineEnv keeps the done it receives).
    assert float(s3.done) == 0.0 and not bool(s3.info["transition"]["env_terminated"])
    assert int(s3.info["steps"]) == 1


def test_truncation_is_not_termination(toy):
    env, reset, step = toy
    s = reset(jax.random.PRNGKey(3))
    states = run(step, s, [0.0] * 7)
    for t in states[:5]:
        assert float(t.done) == 0.0 and float(t.info["truncation"]) == 0.0
    last = states[5]  # the 6th step hits episode_length = 6
    tr = last.info["transition"]
    assert float(last.done) == 1.0 and float(last.info["truncation"]) == 1.0
    assert bool(tr["truncated"]) and not bool(tr["terminated"])
    assert int(last.info["steps"]) == 0 and int(last.info["rm_state"]) == 0
    assert float(states[6].info["truncation"]) == 0.0 and int(states[6].info["steps"]) == 1


@pytest.mark.parametrize("on", [False, True])
def test_time_limit_terminal_option(on):
    from rmjax.experience.rows import counterfactual_rows, expand_ground

    env = make_toy(episode_length=2, time_limit_terminal=on)
    s = env.reset(jax.random.PRNGKey(3))
    s1, s2 = run(jax.jit(env.step), s, [0.0, 0.0])
    assert not bool(s1.info["transition"]["env_terminated"])  # only the limit's step changes
    tr, crm = s2.info["transition"], s2.info["crm"]
    assert float(s2.done) == 1.0 and int(s2.info["steps"]) == 0
    assert bool(tr["env_terminated"]) == on and bool(tr["terminated"]) == on
    assert bool(tr["truncated"]) == (not on) and float(s2.info["truncation"]) == float(not on)
    rows = counterfactual_rows(tr, crm, jnp.zeros(1))
    assert np.asarray(rows.terminal).tolist() == [on] * env.num_rm_states
    # A ground-replay row rebuilt at sample time from the stored env_terminated.
    for u in range(env.num_rm_states):
        row = expand_ground(env.rm, jnp.int32(u), tr["obs_env"], jnp.zeros(1),
                            tr["next_obs_env"], tr["label"], tr["features"],
                            tr["env_terminated"])
        assert bool(row.terminal) == on


def test_time_limit_terminal_bad_value_is_a_user_error():
    with pytest.raises(UserError, match="swimmer-circle.*time_limit_terminal"):
        rmjax.envs.make_task("swimmer-circle", time_limit_terminal="yes")


def test_fall_off_and_env_termination(toy):
    env, reset, step = toy
    s = reset(jax.random.PRNGKey(4))
    s1, s2 = run(step, s, [2.0, 4.0])  # 0 -> 1, then c (x > 5) in state 1: no edge
    tr = s2.info["transition"]
    assert bool(tr["fell_off"]) and bool(tr["terminated"]) and float(s2.reward) == 0.0
    assert float(s2.done) == 1.0
    s = reset(jax.random.PRNGKey(5))
    (s1,) = run(step, s, [-20.0])  # env terminates (|x| >= 10); label b only, state 0 stays
    tr = s1.info["transition"]
    assert bool(tr["env_terminated"]) and bool(tr["terminated"]) and not bool(tr["fell_off"])
    assert int(tr["next_rm_state"]) == 0 and float(s1.done) == 1.0
    assert float(s1.info["truncation"]) == 0.0


def test_crm_info_equals_step_all_and_rewards(toy):
    env, reset, step = toy
    s = reset(jax.random.PRNGKey(6))
    for st in run(step, s, [0.5, 1.0, -0.3, 6.0, -9.0]):
        tr, crm = st.info["transition"], st.info["crm"]
        ref = env.rm.step_all(tr["label"], tr["features"])
        np.testing.assert_array_equal(crm["next_state"], ref.next_state)
        np.testing.assert_allclose(crm["reward"], ref.reward)
        np.testing.assert_array_equal(crm["done"], ref.done)
        u = int(tr["rm_state"])
        assert int(crm["next_state"][u]) == int(tr["next_rm_state"])
        assert float(crm["reward"][u]) == pytest.approx(float(st.reward))
    # control reward: RewardControl() edges pay -0.5 * a^2
    s = reset(jax.random.PRNGKey(7))
    (s1,) = run(step, s, [0.5])
    assert float(s1.reward) == pytest.approx(-0.125)


def test_crm_valid_marks_states_reachable_under_the_previous_label(toy):
    env, reset, step = toy
    s = reset(jax.random.PRNGKey(9))
    assert np.asarray(s.info["transition"]["crm_valid"]).all()
    # x ~ 2 (`a`), stay (`a`), back to ~0 (no prop), stay, then x < -1 (`b`): goal, auto-reset.
    states = run(step, s, [2.0, 0.0, -2.0, 0.0, -5.0, 0.0])
    valid = [np.asarray(st.info["transition"]["crm_valid"]).tolist() for st in states]
    # First step: every state. After `a` only state 1 is reachable (0 -a-> 1, 1 -a-> 1); after
    # no proposition both are (self-loops); the step after the auto-reset is a first step.
    assert valid == [[True, True], [False, True], [False, True], [True, True], [True, True],
                     [True, True]]
    for st, v in zip(states, valid):
        assert v[int(st.info["transition"]["rm_state"])]  # the real row is always kept


def test_swimmer_never_keeps_the_wait_a_row_while_the_head_stays_in_a():
    task = rmjax.envs.make_task("swimmer-circle")
    env = RMProductEnv(task)
    in_a = env.pack_label(jnp.array([p == "quad_a" for p in task.prop_names]))
    wait_a = task.rm.state_names.index("wait_a")
    assert float(task.rm.reward_of(wait_a, in_a, jnp.zeros(len(task.rm.feature_names)))) == 1000
    np.testing.assert_array_equal(task.rm.reachable(in_a),
                                  [name != "wait_a" for name in task.rm.state_names])


def test_vmap_and_scan(toy):
    env, _, _ = toy
    keys = jax.random.split(jax.random.PRNGKey(8), 3)

    @jax.jit
    def rollout(keys, actions):
        s = jax.vmap(env.reset)(keys)

        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, (s.reward, s.done, s.info["truncation"])

        return jax.lax.scan(body, s, actions)[1]

    acts = jnp.zeros((13, 3, 1))
    r, d, t = rollout(keys, acts)
    assert r.shape == (13, 3)
    np.testing.assert_array_equal(np.asarray(t)[:, 0], [0, 0, 0, 0, 0, 1] * 2 + [0])
    np.testing.assert_array_equal(d, t)


def test_missing_props_or_features_are_user_errors():
    rm = rmlib.compile_rm(rmlib.loads(TOY_RM, "original"))
    with pytest.raises(UserError, match="propositions"):
        RMProductEnv(Task(name="t", env=LineEnv(), prop_names=("a", "b"), label_fn=_labels,
                          feature_fn=_features, rm=rm, episode_length=5))
    env = make_toy(feature_fn=lambda s, a, n: {})
    with pytest.raises(UserError, match="control"):
        env.step(env.reset(jax.random.PRNGKey(0)), jnp.zeros(1))


# -- registry -------------------------------------------------------------------------------
def test_registry_names_and_unknown():
    names = rmjax.envs.names()
    for n in ("swimmer-circle", "cheetah-rm1", "cheetah-rm2", "office-t1", "office-t2",
              "office-t3", "office-t4", "office"):
        assert n in names
    with pytest.raises(UserError) as exc:
        rmjax.envs.make("swimmer-cirlce")
    msg = str(exc.value)
    assert "swimmer-circle" in msg and "cheetah-rm1" in msg and "office-t3" in msg
    assert "\n" not in msg


def test_register_custom_task():
    from rmjax.envs import registry

    rmjax.envs.register("toy-test", lambda episode_length=6: make_toy(episode_length).task,
                        overwrite=True)
    try:
        assert "toy-test" in rmjax.envs.names()
        env = rmjax.envs.make("toy-test", episode_length=3)
        assert isinstance(env, RMProductEnv) and env.task.episode_length == 3
        with pytest.raises(UserError, match="toy-test"):
            rmjax.envs.make_task("toy-test", no_such_option=1)
        with pytest.raises(ValueError):
            rmjax.envs.register("swimmer-circle", lambda: None)
    finally:
        registry._FACTORIES.pop("toy-test", None)


def test_swimmer_task_builds_without_compiling():
    task = rmjax.envs.make_task("swimmer-circle")
    env = RMProductEnv(task)
    assert env.env_observation_size == 10 and env.action_size == 2
    assert env.observation_size == 14 and task.episode_length == 1000
    assert task.rm.state_names == ("wait_b", "wait_c", "wait_d", "wait_a")
    assert set(task.rm.props) <= set(task.prop_names)


def test_cli_env_list_and_show():
    runner = CliRunner()
    res = runner.invoke(cli, ["env", "list"])
    assert res.exit_code == 0, res.output
    assert "swimmer-circle" in res.output and "office-t3" in res.output
    res = runner.invoke(cli, ["env", "show", "swimmer-circle"])
    assert res.exit_code == 0, res.output
    out = res.output
    assert "wait_b" in out and "kill_zone" in out and "1000" in out
    assert "14" in out and "10" in out  # observation sizes with / without the RM one-hot


def test_cli_env_show_office_and_unknown():
    pytest.importorskip("rmjax.envs.office")
    runner = CliRunner()
    res = runner.invoke(cli, ["env", "show", "office-t3"])
    assert res.exit_code == 0, res.output
    assert "office-t3" in res.output
    from rmjax.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["env", "show", "nope"])
    assert exc.value.code == 2
