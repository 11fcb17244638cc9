"""Deep HRM (rmjax.agents.hrm_deep): the option experience by hand (shared with tabular HRM),
the controller's valid options and SMDP rows, the original dhrm's schedule (options batch and
replay times O, DDPG options 50 updates per 100 steps with parameter noise, the controller
trained once per option termination with its counters in terminations), dueling double DQN
networks, the controller's random choice over all options (``random_over = "all"``) and what
an option drawn invalid does, the tabular/deep choice, tiny runs on water (DQN options,
resumed bit for bit), the slider task and the cheetah (DDPG options)."""

from __future__ import annotations

import dataclasses
import functools
import pathlib
import types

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
TINY = {"options": {"hidden": [8], "head_hidden": [8], "learning_starts": 0, "batch_size": 4},
        "buffer_size": 64,
        "controller": {"hidden": [8], "head_hidden": [8], "learning_starts": 0, "batch_size": 2,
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
    state = jax.jit(learner.init)(jax.random.key(0))  # op by op: ~60 programs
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


def _obs(rm, u):
    u = jnp.asarray(u, jnp.int32)
    return jnp.concatenate([jnp.ones((u.shape[0], D)), jax.nn.one_hot(u, rm.num_states)], -1)


def _running(learner, state, rm, option, u=0):
    """An actor state of one environment running ``option``, started at RM state ``u``."""
    return learner.init_actor_state(state, None, 1)._replace(
        option=jnp.asarray([option], jnp.int32), start=_obs(rm, [u]))


def test_options_batch_and_replay_scale_with_the_options():
    """The original's options.py: the options' replay and batch are the configured ones times
    the number of options (cheetah-rm2: O = 5, the batch of 100 becomes 500 rows, the 1M replay
    5M rows); ``scale_with_options = false`` keeps them as configured."""
    import rmjax.envs

    env = rmjax.envs.make("cheetah-rm2")
    O = len(hrm.rm_options(env.rm).u1)
    assert O == 5
    sizes = Sizes(obs_size=int(env.observation_size), action_size=int(env.action_size))
    info = hrm_deep.build({}, sizes, rm=env.rm).info["hrm"]  # built, not initialised (5M rows)
    assert info["options_batch_rows"] == 500 and info["options_replay_rows"] == 5_000_000
    assert info["options_learner_settings"]["ddpg"]["batch_size"] == 100
    small = {"buffer_size": 7, "options": {"hidden": [4]}, "controller": {"hidden": [4]}}
    learner = hrm_deep.build(small, sizes, rm=env.rm)
    assert learner.info["hrm"]["options_batch_rows"] == 500
    # shapes only: traced, nothing compiled
    assert jax.eval_shape(learner.init, jax.random.key(0)).option_replay.data["obs"].shape[0] \
        == 7 * O
    plain = hrm_deep.build({**small, "scale_with_options": False}, sizes, rm=env.rm)
    assert plain.info["hrm"]["options_batch_rows"] == 100
    assert jax.eval_shape(plain.init, jax.random.key(0)).option_replay.data["obs"].shape[0] == 7


@pytest.fixture(scope="module")
def over_all(rm):
    """A tiny DQN deep HRM whose controller draws its random options among all of them, its
    learning starting after 2 controller transitions and its target copied every 2, with the
    jitted learn_record (shared: one compile)."""
    learner = _learner(rm, controller={**TINY["controller"], "random_over": "all",
                                       "learning_starts": 2, "target_update_every": 2,
                                       "epsilon": 1.0})
    return types.SimpleNamespace(learner=learner, state=jax.jit(learner.init)(jax.random.key(0)),
                                 learn=jax.jit(learner.learn_record),
                                 act=jax.jit(learner.act, static_argnums=4))


def test_controller_trains_once_per_termination_counted_in_terminations(rm, over_all):
    """dhrm.py / controller.py: the controller learns at an option termination once the count
    ``c`` of earlier terminations is past learning_starts (2), copies its target when ``c`` is
    moreover a multiple of target_update_every (2); environment steps without a termination
    neither count nor train, even once learning has started."""
    learner, learn, state = over_all.learner, over_all.learn, over_all.state
    actor = _running(learner, state, rm, 0)  # option 0 (0 -> 1), valid at u = 0
    term, stay = _record(0, 1, E, 1.0), _record(0, 0, 0, 0.0)
    seen = []
    for i, rec in enumerate([stay, stay, term, stay, term, term, stay, stay, term, stay, term,
                             stay]):
        before = state.controller
        state, after, m = learn(state, actor, rec, jax.random.key(i))
        c = state.controller
        moved = [bool(jnp.any(a != b)) for a, b in zip(jax.tree.leaves(c.params),
                                                      jax.tree.leaves(before.params))]
        copied = all(bool(jnp.all(a == b)) for a, b in zip(jax.tree.leaves(c.target_params),
                                                           jax.tree.leaves(c.params)))
        seen.append((int(state.controller_steps), int(c.updates), any(moved),
                     copied and any(moved)))
        assert int(after.option[0]) == (-1 if rec is term else 0)
        assert float(m["controller_transitions"]) == (1.0 if rec is term else 0.0)
        assert np.isnan(float(m["controller_loss"])) == (not any(moved))
    assert int(state.env_steps) == 12
    # (terminations, controller updates, trained now, target copied now) after each step
    assert seen == [(0, 0, False, False), (0, 0, False, False), (1, 0, False, False),
                    (1, 0, False, False), (2, 0, False, False), (3, 0, False, False),
                    (3, 0, False, False), (3, 0, False, False), (4, 1, True, False),
                    (4, 1, False, False), (5, 2, True, True), (5, 2, False, False)]


def test_random_choice_over_all_options_and_what_an_invalid_option_does(rm, over_all):
    """build_graph.py's act: with probability epsilon a uniform option among all of them, the
    mask only on the greedy choice (``random_over = "all"``; the default draws among the valid
    ones). An option drawn where it is not valid runs its own policy and ends, as the
    original's did_option_terminate, when the step's label leaves its own start state, not
    when the RM state changes."""
    learner, learn, act, state = over_all.learner, over_all.learn, over_all.act, over_all.state
    n = 400
    obs = _obs(rm, [0] * n)  # valid at u = 0: options 0 (0 -> 1) and 1 (0 -> 2)
    _, actor = act(state, obs, learner.init_actor_state(state, jax.random.key(1), n),
                   jax.random.key(2), True)
    assert set(np.asarray(actor.option).tolist()) == {0, 1, 2, 3, 4}
    _, greedy = act(state, obs, learner.init_actor_state(state, None, n), jax.random.key(3),
                    False)
    assert set(np.asarray(greedy.option).tolist()) <= {0, 1}  # the mask on the greedy choice
    valid = jnp.asarray(hrm.rm_options(rm).valid)[jnp.zeros(n, jnp.int32)]
    for over, drawn in ((False, {0, 1}), (True, {0, 1, 2, 3, 4})):  # the default: valid ones
        pick = jax.jit(jax.vmap(functools.partial(hrm_deep.choose_option, epsilon=1.0,
                                                  random_over_all=over)))
        got = pick(jnp.zeros((n, 5)), valid, jax.random.split(jax.random.key(4), n))
        assert set(np.asarray(got).tolist()) == drawn

    # Option 3 (2 -> 3) drawn at u = 0. Label f takes the RM 0 -> 2 but leaves 2 where it is:
    # the option runs on (act keeps it although the RM state moved).
    actor = _running(learner, state, rm, 3, u=0)
    state2, actor2, m = learn(state, actor, _record(0, 2, F, 0.0), jax.random.key(4))
    assert int(actor2.option[0]) == 3 and int(state2.controller_steps) == 0
    _, actor3 = act(state2, _obs(rm, [2]), actor2, jax.random.key(5), True)
    assert int(actor3.option[0]) == 3 and int(actor3.steps[0]) == 1
    # Label e leaves its start state 2 (2 -> 3): that ends it, whatever the RM does (here at
    # 2 -> 3; had it been at 0, 0 -> 1); the SMDP row is stored for (u = 0, option 3).
    for u, un in ((2, 3), (0, 1)):
        state3, actor4, _ = learn(state2, actor2, _record(u, un, E, 1.0), jax.random.key(6))
        assert int(actor4.option[0]) == -1 and int(state3.controller_steps) == 1
        ring = state3.controller_replay
        assert int(ring.data["option"][0]) == 3 and int(ring.data["u"][0]) == 0
        assert int(ring.data["k"][0]) == 2 and int(ring.data["next_u"][0]) == un


def test_controller_target_is_double_q_over_the_valid_options(rm):
    """controller_update: the target's option is the online network's best among those valid
    at s', valued by the target network (Baselines' double_q), with the dueling network."""
    from rmjax.agents import dqn

    cfg = hrm_deep.DeepHRMConfig.make(TINY, continuous=False).controller_dqn()
    state = jax.jit(lambda k: dqn.init(k, cfg, D + rm.num_states, 5))(jax.random.key(0))
    assert {"state_value_out", "action_value_out"} <= set(state.params["params"])
    net = dqn.make_network(cfg, 5)
    apply = jax.jit(net.apply)  # op by op the three forward passes compiled ~20 programs
    update = jax.jit(hrm_deep.controller_update, static_argnums=(3, 4))
    B = 64

    @jax.jit  # the case's arrays in one program (op by op: ~40)
    def case(params):
        target = jax.tree.map(lambda p: p + 0.5 * jax.random.normal(jax.random.key(7), p.shape),
                              params)
        key = jax.random.key(8)
        nu = jax.random.randint(key, (B,), 0, rm.num_states)
        batch = {"obs": jax.random.normal(key, (B, D + rm.num_states)), "option": nu % 5,
                 "ret": jnp.linspace(-1, 1, B), "k": 1 + (nu % 3),
                 "next_obs": jax.random.normal(jax.random.key(9), (B, D + rm.num_states)),
                 "terminal": nu == 3}  # u' = 0 (two valid options) bootstraps
        return target, batch, jnp.asarray(hrm.rm_options(rm).valid)[nu]

    target, batch, valid = case(state.params)
    state = state._replace(target_params=target)
    online = np.where(valid, np.asarray(apply(state.params, batch["next_obs"])), -np.inf)
    q_t = np.asarray(apply(target, batch["next_obs"]))
    q_sa = np.asarray(apply(state.params, batch["obs"]))[np.arange(B), batch["option"]]

    def loss(q_next):
        y = np.asarray(batch["ret"]) + np.where(np.asarray(batch["terminal"]), 0.0,
                                                0.9 ** np.asarray(batch["k"]) * q_next)
        td = q_sa - y
        return np.mean(np.where(np.abs(td) < 1, 0.5 * td ** 2, np.abs(td) - 0.5))

    double = loss(q_t[np.arange(B), online.argmax(-1)])
    plain = loss(np.where(valid, q_t, -np.inf).max(-1))
    assert abs(double - plain) > 1e-3  # the case tells them apart
    _, m = update(state, batch, valid, cfg, net)
    assert float(m["controller_loss"]) == pytest.approx(double, rel=1e-5)
    single = dataclasses.replace(cfg, double=False)
    _, m = update(state, batch, valid, single, net)
    assert float(m["controller_loss"]) == pytest.approx(plain, rel=1e-5)


@pytest.fixture(scope="module")
def ddpg_options(rm):
    table = {"options": {"hidden": [4], "batch_size": 2, "train_every": 5,
                         "updates_per_train": 3}, "buffer_size": 64,
             "controller": {"hidden": [4], "head_hidden": [4], "batch_size": 2,
                            "buffer_size": 16}}
    learner = hrm_deep.build(table, Sizes(obs_size=D + rm.num_states, action_size=2), rm=rm)
    return learner, jax.jit(learner.init)(jax.random.key(0))


def test_ddpg_options_explore_with_parameter_noise(rm, ddpg_options):
    """Continuous options (the cheetah's): a DDPG with adaptive parameter noise by default,
    one perturbed actor per environment, redrawn when its episode ends (the original's
    options.reset())."""
    learner, state = ddpg_options
    assert learner.info["hrm"]["options_learner_settings"]["ddpg"]["noise_type"] == \
        "adaptive-param"
    init_actors = jax.jit(learner.init_actor_state, static_argnums=2)  # op by op: ~30 programs
    actors = init_actors(state, jax.random.key(1), 2)
    redrawn = jax.jit(learner.end_episodes)(state, actors, jnp.asarray([True, False]))
    old = [np.asarray(x) for x in jax.tree.leaves(actors.inner.params)]
    new = [np.asarray(x) for x in jax.tree.leaves(redrawn.inner.params)]
    assert all(np.any(a[0] != b[0]) for a, b in zip(old, new))
    assert all(np.all(a[1] == b[1]) for a, b in zip(old, new))
    obs = _obs(rm, [0, 0])
    act = jax.jit(learner.act, static_argnums=4)
    noisy, _ = act(state, obs, actors, jax.random.key(2), True)
    greedy, _ = act(state, obs, init_actors(state, None, 2), jax.random.key(2), False)
    assert not np.allclose(np.asarray(noisy), np.asarray(greedy))


def test_ddpg_options_train_per_train_every_steps(rm, ddpg_options):
    """``updates_per_train`` updates at every ``train_every``-th step (the original's 50 per
    100: at step t, 0-based, with t % 100 == 0 and t >= 100), the parameter noise adapted
    before the first of them once the replay holds a batch."""
    learner, state = ddpg_options
    learn = jax.jit(learner.learn_record)
    rec = _record(0, 0, 0, 0.0)
    rec["action"] = jnp.zeros((1, 1, 2))
    actor = _running(learner, state, rm, 0)
    seen = []
    for i in range(11):
        state, _, _ = learn(state, actor, rec, jax.random.key(10 + i))
        seen.append((int(state.options.step), float(state.options.param_noise_stddev)))
    steps, stddev = zip(*seen)
    assert steps == (0,) * 5 + (3,) * 5 + (6,)  # after the steps t = 5 and t = 10
    assert stddev[:5] == (stddev[0],) * 5 and len(set(stddev[5:10])) == 1
    assert stddev[0] == pytest.approx(0.2)
    for a, b in ((stddev[0], stddev[5]), (stddev[5], stddev[10])):  # adapted each time
        assert min(abs(b - a * 1.01), abs(b - a / 1.01)) < 1e-6


def test_kind_by_task_and_setting():
    """The driver hands HRM its task's own learner (HRM imports no task registry)."""
    from rmjax.train.defaults import task_learner

    def kind(task, space, table):
        return hrm.kind_for(task_learner(task), space, table)

    assert kind("office-t3", None, {}) == "tabular"
    assert kind("craft-m1", "discrete", {}) == "tabular"
    assert kind("water-m1", None, {}) == "deep"
    assert kind("cheetah-rm2", None, {}) == "deep"
    assert kind("office-t3", "discrete", {"kind": "deep"}) == "deep"
    assert kind(None, "continuous", {}) == "deep"
    assert task_learner("no-such-task") is None
    with pytest.raises(ValueError, match="kind"):
        kind("office-t3", None, {"kind": "big"})
    from rmjax.train.defaults import task_defaults

    assert task_defaults("water-m1", "hrm")["steps"] == 2_000_000
    assert task_defaults("office-t3", "hrm")["steps"] == 100_000
    cheetah = task_defaults("cheetah-rm2", "hrm")
    assert cheetah["steps_per_iteration"] == 1 and cheetah["eval_episodes"] == 5
    cfg = hrm_deep.DeepHRMConfig.make({}, continuous=True)
    assert cfg.gamma == 0.99 and cfg.controller["hidden"] == [64, 64]
    assert cfg.options["batch_size"] == 100 and cfg.options["normalize_obs"] is False
    # the original's DDPG options: parameter noise 0.2, 50 updates per 100 steps
    assert cfg.options["noise"] == "adaptive-param_0.2"
    assert (cfg.options["train_every"], cfg.options["updates_per_train"]) == (100, 50)
    assert "noise" not in hrm_deep.DeepHRMConfig.make(
        {"options": {"noise_type": "normal"}}, continuous=True).options
    water = hrm_deep.DeepHRMConfig.make({}, continuous=False)
    assert water.gamma == 0.9 and water.options["hidden"] == [1024, 1024, 1024]
    assert water.options["exploration_final_eps"] == 0.02
    assert (water.options["train_every"], water.options["updates_per_train"]) == (1, 1)
    assert water.controller == hrm_deep.CONTROLLER and water.scale_with_options
    for c in (cfg, water):  # Baselines' deepq: dueling double DQN, a 256-unit head layer
        ctrl = c.controller_dqn()
        assert ctrl.dueling and ctrl.double and ctrl.head_hidden == (256,)
        assert c.controller["random_over"] == "valid"
    assert water.options["dueling"] and water.options["double"]
    assert water.options["head_hidden"] == [256]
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
        "controller": {"hidden": [8], "head_hidden": [8], "learning_starts": 1,
                       "batch_size": 2, "buffer_size": 32}}, eval_points=1, num_envs=2)
    result = train(cfg)
    assert result.summary["complete"] and result.rows[-1]["step"] == 200
    assert all(np.isfinite(r["eval_return"]) for r in result.rows)
    st = result.carry.learner
    # one controller update per option termination after the first two (learning_starts 1)
    ends = int(np.asarray(st.controller_steps)[0])
    assert ends > 2 and np.asarray(st.controller.updates).tolist() == [ends - 2]
    # 200 steps of 2 environments (t = 0..199): one train phase of 50 updates, at t = 100
    assert np.asarray(st.options.step).tolist() == [50]
    assert np.all(np.isfinite(np.asarray(jax.tree.leaves(st.options.actor_params)[0])))


@pytest.mark.slow  # the cheetah's MJX compile; `make test-slow`
def test_cheetah_deep_hrm_trains_on_the_original_schedule():
    """A tiny deep-HRM run on cheetah-rm2 (O = 5): the DDPG options train 5 updates at the
    steps t = 100 and 200 (``train_every = 100``), adapting their parameter noise, on
    batches of 4 x 5 rows."""
    from rmjax.train.run import train

    cfg = _run("cheetah-rm2", "cpb", 300, {
        "r_max": 1000, "scale_with_options": True, "buffer_size": 64,
        "options": {"hidden": [8], "batch_size": 4, "updates_per_train": 5},
        "controller": {"hidden": [8], "head_hidden": [8], "batch_size": 2,
                       "buffer_size": 32}}, eval_points=1)
    result = train(cfg)
    assert result.summary["complete"] and result.rows[-1]["step"] == 300
    st = result.carry.learner
    assert np.asarray(st.options.step).tolist() == [10]
    assert np.asarray(st.option_replay.data["obs"]).shape[1] == 64 * 5
    assert abs(float(np.asarray(st.options.param_noise_stddev)[0]) - 0.2) > 1e-4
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
    with pytest.raises(UserError, match="random_over"):
        make_train(_run(SLIDER, "cpb", 10, {"controller": {"random_over": "some"}}))
    with pytest.raises(UserError, match="options.train_every"):
        make_train(_run(SLIDER, "cpb", 10, {"options": {"train_every": 0}}))
