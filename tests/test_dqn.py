"""The DQN family: targets, dueling aggregation and losses by hand, the target network's
cadence, exploration through the learner, a tiny chain learned by every variant (vmapped over
2 seeds), short CRM runs on water-single-m1 through train() (resume gives identical rows, for
dqn and for ddqn with dueling heads and prioritized replay), all four algorithms with
prioritized replay, and the CLI."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from click.testing import CliRunner

from rmjax.agents import dqn, registry
from rmjax.agents.common import adam
from rmjax.agents.base import TD_ABS_KEY, Sizes, Transition
from rmjax.errors import UserError
from rmjax.train.config import merge, resolve_config
from rmjax.train.defaults import task_defaults
from rmjax.train.loop import make_train
from rmjax.train.run import train

from conftest import run_main


def linear_params(kernel, bias, value=None):
    """Parameters of a QNetwork without hidden layers: Q = s W + b (dueling: V = s w + c)."""
    p = {"action_value_out": {"kernel": jnp.asarray(kernel, jnp.float32),
                              "bias": jnp.asarray(bias, jnp.float32)}}
    if value is not None:
        p["state_value_out"] = {"kernel": jnp.asarray(value[0], jnp.float32).reshape(-1, 1),
                                "bias": jnp.asarray(value[1], jnp.float32).reshape(1)}
    return {"params": p}


W_ONLINE = np.array([[1.0, 3.0, 2.0], [0.5, -1.0, 0.0]])
W_TARGET = np.array([[2.0, 1.0, 4.0], [1.0, 0.0, -2.0]])
NEXT_OBS = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [2.0, -1.0]])
REWARD = np.array([0.5, -1.0, 2.0, 0.0])
TERMINAL = np.array([False, False, True, False])


@pytest.mark.parametrize("double,reward_scale", [(False, 1.0), (True, 1.0), (True, 0.01)])
def test_td_target_by_hand(double, reward_scale):
    cfg = dqn.DQNConfig(hidden=(), gamma=0.9, double=double, reward_scale=reward_scale)
    net = dqn.make_network(cfg, 3)
    y = dqn.td_target(cfg, net, linear_params(W_ONLINE, np.zeros(3)),
                      linear_params(W_TARGET, np.zeros(3)), jnp.asarray(REWARD),
                      jnp.asarray(NEXT_OBS), jnp.asarray(TERMINAL))
    q_target, q_online = NEXT_OBS @ W_TARGET, NEXT_OBS @ W_ONLINE
    if double:  # the online network picks, the target network evaluates
        q_next = q_target[np.arange(4), np.argmax(q_online, axis=1)]
    else:
        q_next = q_target.max(axis=1)
    want = reward_scale * REWARD + 0.9 * (1 - TERMINAL) * q_next
    np.testing.assert_allclose(np.asarray(y), want, rtol=1e-6)
    # the two rules disagree on these rows (row 0: online picks 1, target's max is 2)
    plain = reward_scale * REWARD + 0.9 * (1 - TERMINAL) * q_target.max(axis=1)
    assert double == (not np.allclose(want, plain))


def test_dueling_head_aggregation():
    cfg = dqn.DQNConfig(hidden=(), dueling=True)
    net = dqn.make_network(cfg, 3)
    w_v, b_v = np.array([0.3, -2.0]), 0.7
    params = linear_params(W_ONLINE, np.array([0.1, 0.2, -0.3]), (w_v, b_v))
    got = np.asarray(net.apply(params, jnp.asarray(NEXT_OBS, jnp.float32)))
    adv = NEXT_OBS @ W_ONLINE + np.array([0.1, 0.2, -0.3])
    value = NEXT_OBS @ w_v + b_v
    want = value[:, None] + adv - adv.mean(axis=1, keepdims=True)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got.mean(axis=1), value, rtol=1e-5, atol=1e-6)  # mean Q = V
    # the initialised network has both heads, with head_hidden layers in each
    shapes = jax.tree.map(jnp.shape, dqn.make_network(
        dqn.DQNConfig(hidden=(4,), head_hidden=(5,), dueling=True), 3).init(
        jax.random.PRNGKey(0), jnp.zeros((1, 2))))["params"]
    assert set(shapes) == {"hidden_0", "action_value_hidden_0", "action_value_out",
                           "state_value_hidden_0", "state_value_out"}
    assert shapes["state_value_out"]["kernel"] == (5, 1)
    assert shapes["action_value_out"]["kernel"] == (5, 3)


@pytest.mark.parametrize("loss", ["huber", "mse"])
def test_loss_by_hand_with_weights_and_td_for_priorities(loss):
    cfg = dqn.DQNConfig(hidden=(), loss=loss, huber_delta=1.0, gamma=0.9, prioritized=True,
                        target_update_every=1000)
    net = dqn.make_network(cfg, 3)
    obs = np.array([[1.0, 2.0], [0.0, -1.0], [0.5, 0.5], [3.0, 0.0]])
    action = np.array([0, 1, 2, 1])
    weight = np.array([1.0, 0.5, 0.25, 0.8])
    params = linear_params(W_ONLINE, np.zeros(3))
    state = dqn.DQNState(params, linear_params(W_TARGET, np.zeros(3)),
                         adam().init(params), jnp.int32(0), jnp.int32(0))
    batch = Transition(jnp.asarray(obs, jnp.float32), jnp.asarray(action, jnp.float32),
                       jnp.asarray(REWARD, jnp.float32), jnp.asarray(NEXT_OBS, jnp.float32),
                       jnp.asarray(TERMINAL), jnp.asarray(weight, jnp.float32))
    _, m = dqn.update(state, batch, cfg, net)
    y = REWARD + 0.9 * (1 - TERMINAL) * (NEXT_OBS @ W_TARGET).max(axis=1)
    td = (obs @ W_ONLINE)[np.arange(4), action] - y
    assert (np.abs(td) < 1).any() and (np.abs(td) > 1).any()  # both Huber branches
    per_row = (np.where(np.abs(td) < 1, 0.5 * td ** 2, np.abs(td) - 0.5) if loss == "huber"
               else td ** 2)
    np.testing.assert_allclose(float(m["loss"]), np.mean(weight * per_row), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(m[TD_ABS_KEY]), np.abs(td), rtol=1e-5)
    # without weights every row counts 1, and without prioritized replay no |TD| is returned
    _, m1 = dqn.update(state, batch._replace(weight=None), cfg, net)
    np.testing.assert_allclose(float(m1["loss"]), np.mean(per_row), rtol=1e-5)
    cfg_u = dqn.DQNConfig(hidden=(), loss=loss, gamma=0.9)
    assert TD_ABS_KEY not in dqn.update(state, batch, cfg_u, net)[1]


def test_gradient_clipping_per_tensor():
    grads = {"a": jnp.array([30.0, 40.0]), "b": jnp.array([0.3, 0.4])}
    clipped = dqn.clip_by_norm(grads, 10.0)
    np.testing.assert_allclose(np.asarray(clipped["a"]), [6.0, 8.0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(clipped["b"]), [0.3, 0.4], rtol=1e-6)


def _chain_batch():
    """A 3-state chain: action 1 moves right (reward 1 and the end from state 2), action 0
    stays. Q*(s, right) = 0.9^(2 - s), Q*(s, stay) = 0.9 Q*(s, right)."""
    obs, act, rew, nxt, term = [], [], [], [], []
    eye = np.eye(3, dtype=np.float32)
    for s in range(3):
        for a in range(2):
            obs.append(eye[s])
            act.append(a)
            end = s == 2 and a == 1
            rew.append(1.0 if end else 0.0)
            nxt.append(eye[s] if a == 0 else (np.zeros(3, np.float32) if end else eye[s + 1]))
            term.append(end)
    return Transition(*(jnp.asarray(np.array(x)) for x in (obs, act, rew, nxt, term)))


@pytest.mark.parametrize("variant", [
    {}, {"double": True}, {"dueling": True, "double": True, "head_hidden": [8]}])
def test_tiny_dqn_learns_a_chain_on_two_seeds(variant):
    learner = registry.get("dqn").build(
        {"hidden": [16], "lr": 1e-2, "gamma": 0.9, "target_update_every": 50, **variant},
        Sizes(obs_size=3, action_size=1, num_actions=2, total_steps=100))
    batch = _chain_batch()

    @jax.jit
    @jax.vmap
    def run(key):
        state = learner.init(key)
        state, _ = jax.lax.scan(lambda s, k: (learner.update(s, batch, k)[0], None), state,
                                jax.random.split(key, 1500))
        q = dqn.q_values(state, jnp.eye(3), dqn.make_network(
            dqn.DQNConfig(**{"hidden": [16], **variant}), 2))
        greedy, _ = learner.act(state, jnp.eye(3), None, key, False)
        return q, greedy, state.updates

    q, greedy, updates = run(jax.random.split(jax.random.PRNGKey(0), 2))
    right = 0.9 ** (2 - np.arange(3))
    want = np.stack([0.9 * right, right], axis=1)
    np.testing.assert_array_equal(np.asarray(greedy), np.ones((2, 3)))
    np.testing.assert_allclose(np.asarray(q), np.broadcast_to(want, (2, 3, 2)), atol=0.02)
    assert np.asarray(updates).tolist() == [1500, 1500]


def test_target_network_refreshes_every_n_updates():
    learner = registry.get("dqn").build(
        {"hidden": [4], "lr": 1e-2, "target_update_every": 3},
        Sizes(obs_size=3, action_size=1, num_actions=2, total_steps=100))
    state = jax.jit(learner.init)(jax.random.PRNGKey(1))
    first = state.target_params
    same = lambda a, b: all(np.array_equal(x, y) for x, y in  # noqa: E731
                            zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    update = jax.jit(learner.update)  # as the trainer runs it (op by op: ~80 programs)
    for i in range(1, 7):
        state, _ = update(state, _chain_batch(), jax.random.PRNGKey(i))
        if i % 3:
            assert not same(state.target_params, state.params)
        else:
            assert same(state.target_params, state.params)
        assert same(state.target_params, first) == (i < 3)


def test_epsilon_schedule_follows_the_learners_step_counter():
    learner = registry.get("dqn").build(
        {"hidden": [4], "exploration_fraction": 0.1, "exploration_final_eps": 0.0},
        Sizes(obs_size=3, action_size=1, num_actions=5, total_steps=1000))
    state = jax.jit(learner.init)(jax.random.PRNGKey(0))  # op by op: ~40 programs
    obs = jnp.tile(jnp.eye(3)[:1], (4000, 1))
    act = jax.jit(lambda s, k: learner.act(s, obs, (), k, True)[0])
    greedy = np.asarray(jax.jit(learner.act, static_argnums=4)(
        state, obs[:1], None, jax.random.PRNGKey(9), False)[0])[0]
    a0 = np.asarray(act(state, jax.random.PRNGKey(2)))  # epsilon(0) = 1: uniform
    counts = np.bincount(a0, minlength=5)
    assert np.all(np.abs(counts - 800) < 5 * np.sqrt(4000 * 0.2 * 0.8))
    half = learner.count_steps(state, 50)  # epsilon(50) = 0.5 over the first 100 steps
    assert int(half.env_steps) == 50
    a_half = np.asarray(act(half, jax.random.PRNGKey(3)))
    p_greedy = 0.5 + 0.5 / 5
    assert abs(np.mean(a_half == greedy) - p_greedy) < 5 * np.sqrt(p_greedy * (1 - p_greedy) / 4000)
    late = learner.count_steps(half, 100)
    assert np.all(np.asarray(act(late, jax.random.PRNGKey(4))) == greedy)


def test_other_exploration_policies_and_shifted_multinomial_acting_state():
    sizes = Sizes(obs_size=3, action_size=1, num_actions=4, total_steps=1000)
    soft = registry.get("dqn").build({"hidden": [4], "exploration": {
        "name": "softmax", "temperature": 1e6}}, sizes)
    state = soft.init(jax.random.PRNGKey(0))
    a, _ = soft.act(state, jnp.tile(jnp.eye(3)[:1], (4000, 1)), (), jax.random.PRNGKey(1), True)
    assert np.all(np.abs(np.bincount(np.asarray(a), minlength=4) - 1000) < 5 * np.sqrt(750))
    shifted = registry.get("dqn").build({"hidden": [4], "exploration": {
        "name": "shifted-multinomial"}}, sizes)
    state = shifted.init(jax.random.PRNGKey(0))
    baseline = shifted.init_actor_state(state, jax.random.PRNGKey(0), 2)
    np.testing.assert_array_equal(np.asarray(baseline), [0.0, 0.0])
    obs = jnp.eye(3)[:2]
    _, baseline2 = shifted.act(state, obs, baseline, jax.random.PRNGKey(1), True)
    q = np.asarray(dqn.q_values(state, obs, dqn.make_network(dqn.DQNConfig(hidden=(4,)), 4)))
    np.testing.assert_allclose(np.asarray(baseline2), 0.05 * q.min(axis=1), rtol=1e-5)


@pytest.mark.parametrize("options, message", [
    ({"lr": -1.0}, "lr must be a number > 0"),
    ({"loss": "l1"}, "loss must be one of"),
    ({"hidden": [0]}, "hidden must be a list of positive integers"),
    ({"double": "yes"}, "double must be true or false"),
    ({"exploration_final_eps": 2.0}, "exploration_final_eps must be in [0, 1]"),
    ({"exploration": {"name": "greedy"}}, "unknown exploration policy"),
    ({"target_update_every": 0}, "target_update_every must be an integer >= 1"),
    ({"reward_scale": 0.0}, "reward_scale must be a number > 0"),
])
def test_invalid_config_values_are_one_line_user_errors(options, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        dqn.DQNConfig(**options)
    # The config's resolution fails already: types and ranges naming the key, or the
    # config class's own check.
    with pytest.raises(UserError) as err:
        resolve_config(merge(task_defaults("water-single-m1"), {
            "env": "water-single-m1", "steps": 100, "dqn": {"hidden": [4], **options}}))
    msg = str(err.value)
    assert "\n" not in msg and (msg.startswith(f"config: key 'dqn.{next(iter(options))}'")
                                or msg.startswith("config: dqn: ")), msg


def test_registry_ddqn_and_water_defaults():
    assert {"dqn", "ddqn"} <= set(registry.names())
    assert registry.get("ddqn").table == "dqn"
    assert registry.get("ddqn").option_defaults == {"double": True}
    water = task_defaults("water-m1")
    assert water["steps_per_iteration"] == water["updates_per_iteration"] == 1
    assert water["replay_capacity"] == 50_000 and water["steps"] == 2_000_000
    assert water["dqn"]["hidden"] == [1024, 1024, 1024] and water["dqn"]["lr"] == 1e-5
    assert water["dqn"]["learning_starts"] == 1000 and water["dqn"]["batch_size"] == 32
    assert water["dqn"]["target_update_every"] == 100 and water["dqn"]["gamma"] == 0.9
    assert task_defaults("water-m1", "ddqn")["dqn"]["double"] is True
    # --learner dqn on water: the original's network (the task's dqn table), single Q
    plain = task_defaults("water-m1", "dqn")["dqn"]
    assert "double" not in plain and plain["dueling"] is True and plain["head_hidden"] == [256]
    cfg = resolve_config(merge(task_defaults("water-single-m1"), {
        "env": "water-single-m1", "steps": 1000, "dqn": {"hidden": [4]}}))
    t = make_train(cfg)  # builds (nothing runs): the default learner of the water tasks
    assert t.learner.name == "ddqn" and t.learner.info["replay"]["learning_starts"] == 1000
    assert t.learner.info["replay"]["batch_size"] == 3 * 32  # CRM: U x 32
    assert t.learner.info["dqn"]["exploration_policy"] == "epsilon-greedy"


@pytest.mark.parametrize("env", ["water-m1", "water-single-m1"])
def test_water_default_learner_is_the_originals_deepq(env):
    """The water tasks' default learner, resolved as `rmjax train ENV` resolves it: the
    original's deepq (Baselines' build_q_func and build_train at their defaults under
    water_environment()): double Q, 3 x 1024 ReLU, dueling heads of one 256-unit layer."""
    from rmjax.train.defaults import default_algo, learner_name

    values = merge(task_defaults(env, None), {"env": env, "algo": default_algo(env, None),
                                              "seeds": 1})
    cfg = resolve_config(values, source="--set")
    assert learner_name(cfg) == "ddqn" and cfg.algo == "crm"
    d = dqn.DQNConfig.from_options(cfg.dqn)
    assert d.double and d.dueling and d.head_hidden == (256,)
    assert d.hidden == (1024, 1024, 1024) and d.activation == "relu" and not d.layer_norm
    assert (d.lr, d.batch_size, d.learning_starts, d.target_update_every, d.gamma) == \
        (1e-5, 32, 1000, 100, 0.9)
    assert (d.exploration_fraction, d.exploration_initial_eps, d.exploration_final_eps) == \
        (0.1, 1.0, 0.01)
    assert d.loss == "huber" and d.grad_norm_clip == 10.0 and not d.prioritized
    assert cfg.replay_capacity == 50_000 and cfg.steps == 2_000_000
    assert cfg.steps_per_iteration == cfg.updates_per_iteration == 1
    # the network it builds: both heads have the 256-unit layer
    net = dqn.make_network(d, 5)
    params = jax.eval_shape(net.init, jax.random.key(0), jnp.zeros((1, 7)))["params"]
    assert params["action_value_hidden_0"]["kernel"].shape == (1024, 256)
    assert params["state_value_hidden_0"]["kernel"].shape == (1024, 256)
    assert params["state_value_out"]["kernel"].shape == (256, 1)


# -- through the loop -----------------------------------------------------------------------------
def water_config(learner="dqn", algo="crm", replay_mode="ground", **dqn_options):
    return resolve_config(merge(task_defaults("water-single-m1", learner), {
        "env": "water-single-m1", "algo": algo, "learner": learner, "seeds": 2, "steps": 120,
        "eval_points": 3, "eval_episodes": 1, "replay_capacity": 100,
        "replay_mode": replay_mode,
        "env_options": {"episode_length": 40},
        "dqn": {"hidden": [8], "batch_size": 4, "learning_starts": 20,
                "target_update_every": 10, **dqn_options}}))


def strip_time(rows):
    return [{k: ("nan" if v != v else v) for k, v in r.items() if k != "wall_time_s"}
            for r in rows]


@pytest.mark.parametrize("learner, options, mode", [
    ("dqn", {}, "ground"),
    # dueling + prioritized + rows compiles a second water program: `make test-slow`
    # (prioritized CRM replay stays in the default run through the crm-rs case below).
    pytest.param("ddqn", {"dueling": True, "prioritized": True, "head_hidden": [4]}, "rows",
                 marks=pytest.mark.slow),
])
def test_water_crm_run_and_resume_give_identical_rows(tmp_path, learner, options, mode):
    cfg = water_config(learner, replay_mode=mode, **options)
    assert cfg.dqn.get("double", False) is (learner == "ddqn")
    trainer = make_train(cfg)
    whole = train(cfg, trainer=trainer)
    assert [r["step"] for r in whole.rows] == [40, 40, 80, 80, 120, 120]
    assert all(np.isfinite(r["eval_return"]) for r in whole.rows)
    state = whole.carry.learner
    # learning starts once 20 steps are stored: 101 updates of the 120 iterations
    assert np.asarray(state.learner.updates).tolist() == [101, 101]
    assert np.asarray(state.learner.env_steps).tolist() == [120, 120]
    assert (state.priorities is not None) == options.get("prioritized", False)
    if state.priorities is not None:
        assert np.all(np.asarray(state.priorities.max_priority) > 0)
    train(cfg, trainer=trainer, out_dir=str(tmp_path), stop_after_chunks=2)
    resumed = train(cfg, trainer=trainer, out_dir=str(tmp_path))
    assert resumed.resumed_from_chunk == 2
    assert strip_time(resumed.rows) == strip_time(whole.rows)
    for a, b in zip(jax.tree.leaves(whole.carry.learner), jax.tree.leaves(resumed.carry.learner)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# crm-rs covers the shaped CRM path in the default run; cpb and rs compile two more water
# programs, so they run with the slow tests (`make test-slow`) to keep the suite short.
@pytest.mark.parametrize("algo", [pytest.param("cpb", marks=pytest.mark.slow),
                                  pytest.param("rs", marks=pytest.mark.slow), "crm-rs"])
def test_every_algorithm_runs_with_prioritized_replay(algo):
    cfg = resolve_config({**water_config("ddqn", algo, prioritized=True).model_dump(),
                          "steps": 40, "eval_points": 1, "eval_episodes": 0})
    result = train(cfg)
    state = result.carry.learner
    assert np.asarray(state.learner.updates).tolist() == [21, 21]
    leaves = np.asarray(state.priorities.tree.sums)[:, state.priorities.tree.capacity:]
    per_slot = state.priorities.leaves_per_slot
    assert per_slot == (3 if algo == "crm-rs" else 1)  # ground mode: [slots, U] under CRM
    assert np.all((leaves > 0).sum(axis=1) >= 40)  # 40 steps stored, some pairs each
    assert result.summary["complete"]


def test_cli_trains_water_with_dqn(tmp_path, capsys):
    from rmjax.cli import cli

    res = CliRunner().invoke(cli, ["train", "--help"])
    assert res.exit_code == 0 and "ddqn" in res.output and "dqn" in res.output
    out = tmp_path / "run"
    # water_config's run exactly, in this process's layout (inline: both seeds vmapped, as
    # `auto` does with a GPU), so its compiled programs come from the persistent cache.
    # rmjax.cli.main in this process: a subprocess would import JAX and MJX again (~3 s);
    # `python -m rmjax` and the console script are tested in test_cli_misc/test_user_tasks.
    sets = ["seeds=2", "eval_points=3", "eval_episodes=1", "replay_capacity=100",
            "replay_mode=ground", "env_options.episode_length=40", "dqn.hidden=[8]",
            "dqn.batch_size=4", "dqn.learning_starts=20", "dqn.target_update_every=10"]
    code, _, err = run_main(capsys, "train", "water-single-m1", "--algo", "crm", "--learner",
                            "dqn", "--steps", "120", "--out", str(out), "--no-progress",
                            "--processes", "inline", *(arg for s in sets for arg in ("--set", s)))
    assert code == 0, err
    record = json.loads((out / "config.json").read_text())
    assert record["learner"]["name"] == "dqn" and record["config"]["dqn"]["hidden"] == [8]
    assert record["config"] == water_config().model_dump(mode="json")  # the same run
    assert json.loads((out / "summary.json").read_text())["complete"] is True
    code, _, err = run_main(capsys, "train", "water-single-m1", "--learner", "ddqn", "--steps",
                            "10", "--out", str(tmp_path / "bad"), "--no-progress", "--set",
                            "dqn.lr=-1")
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "key 'dqn.lr'" in lines[0], lines


def test_water_experiment_protocol():
    import pathlib

    from rmjax.sweep.experiment import load_experiment
    from rmjax.train.defaults import learner_name

    exp = load_experiment(pathlib.Path(__file__).resolve().parents[1] / "experiments"
                          / "water.toml")
    assert [r.name for r in exp.runs] == [f"water-m1__{a}" for a in ("cpb", "crm", "rs", "crm-rs")]
    for run in exp.runs:
        c = run.config
        assert c.seeds == 2 and c.steps == 2_000_000 and learner_name(c) == "ddqn"
        assert c.dqn["double"] is True and c.dqn["dueling"] is True
        assert c.dqn["head_hidden"] == [256] and c.dqn["hidden"] == [1024, 1024, 1024]
        assert c.steps_per_iteration == c.updates_per_iteration == 1
        assert c.replay_capacity == 50_000
    # every DQN run of the water experiment files is the water tasks' default learner
    for name in ("hrm_water", "abstract_mdp_water"):
        exp = load_experiment(pathlib.Path(__file__).resolve().parents[1] / "experiments"
                              / f"{name}.toml")
        dqn_runs = [r.config for r in exp.runs if learner_name(r.config) != "hrm"]
        assert dqn_runs, name
        for c in dqn_runs:
            assert learner_name(c) == "ddqn", name
            assert c.dqn == task_defaults(c.env)["dqn"], name


@pytest.mark.slow  # heavy compile; `make test-slow`
def test_conv_torso_option_builds_the_nature_network_and_checks_its_table():
    from rmjax.agents import dqn
    from rmjax.agents.base import Sizes

    sizes = Sizes(obs_size=60 * 80 * 4 + 3, action_size=1, num_actions=3, total_steps=1000)
    learner = dqn.build({"hidden": [], "torso": {"kind": "nature", "frame_shape": [60, 80, 4]}},
                        sizes)
    state = jax.jit(learner.init)(jax.random.PRNGKey(0))  # op by op: a program per op
    params = state.params["params"]
    assert set(params) == {"torso", "action_value_out"}
    assert params["torso"]["conv_0"]["kernel"].shape == (8, 8, 4, 32)
    obs = jnp.zeros((2, sizes.obs_size))
    actions, _ = jax.jit(learner.act, static_argnums=4)(state, obs, (), jax.random.PRNGKey(1),
                                                        False)
    assert actions.shape == (2,)
    with pytest.raises(ValueError, match="torso.kind"):
        dqn.DQNConfig(torso={"kind": "impala", "frame_shape": [60, 80, 4]})
    with pytest.raises(ValueError, match="frame_shape"):
        dqn.DQNConfig(torso={"frame_shape": [60, 80]})
