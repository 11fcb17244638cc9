"""A2C (rmjax.agents.a2c) on the on-policy driver: n-step returns and the loss by hand (a
terminal in the middle, a truncation that bootstraps), one gradient step per rollout, a
2-armed bandit learnt, the line task learnt through the loop, the registry, config table,
experiment file and CLI, and a short Doom deathmatch run with the engine installed (slow)."""

from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.agents import a2c, ppo, registry
from rmjax.agents.base import Sizes, Transition
from rmjax.errors import UserError
from rmjax.train.config import merge, resolve_config
from rmjax.train.defaults import task_defaults

ROOT = pathlib.Path(__file__).resolve().parents[1]
LINE = f"{ROOT / 'examples' / 'line_task.py'}:make_task"


def _config(env: str, **values):
    return resolve_config(merge(task_defaults(env, "a2c"),
                                {"env": env, "learner": "a2c", **values}))


_forward = jax.jit(ppo.forward)  # the network's (logits, value), one program per shape


@pytest.fixture(scope="module")
def bandit():
    """A discrete learner over 3 inputs and 2 actions, its jitted update and its initial state
    (jitted: op by op the init compiled ~40 programs)."""
    sizes = Sizes(obs_size=3, action_size=1, num_actions=2, num_envs=2)
    learner = registry.get("a2c").build({"hidden": [8], "lr": 1e-2, "vf_coef": 0.25,
                                         "ent_coef": 0.05}, sizes)
    return learner, jax.jit(learner.update), jax.jit(learner.init)(jax.random.PRNGKey(0))


# -- n-step returns and the loss by hand -------------------------------------------------------
def test_nstep_returns_by_hand():
    gamma = 0.9
    # one env, 6 steps: t1 terminates (no bootstrap), t3 is truncated (bootstraps from its own
    # next state's value 0.6), t5 is the rollout's last step (bootstraps from 0.1)
    r = [1.0, 2.0, 0.5, 1.0, 0.0, 3.0]
    v = [0.5, 0.4, 0.3, 0.2, 0.7, 0.8]
    v_next = [0.4, 9.0, 0.2, 0.6, 0.8, 0.1]  # a row's next state is the next row's until an end
    terminal = [False, True, False, False, False, False]
    ended = [False, True, False, True, False, False]
    r5 = 3.0 + 0.9 * 0.1
    r4 = 0.0 + 0.9 * r5
    r3 = 1.0 + 0.9 * 0.6
    r2 = 0.5 + 0.9 * r3
    r1 = 2.0
    r0 = 1.0 + 0.9 * r1
    c = lambda a: jnp.asarray(a)[:, None]  # noqa: E731  [K, N = 1]
    got = a2c.returns(c(r), c(v), c(v_next), c(terminal), c(ended), gamma)
    np.testing.assert_allclose(np.asarray(got)[:, 0], [r0, r1, r2, r3, r4, r5], rtol=1e-6)
    # a host env's dropped step at t4 instead of the truncation at t3 (invalid, it also ends
    # its episode): t3 bootstraps from its own next state's value as before
    valid = [True, True, True, True, False, True]
    got = a2c.returns(c(r), c(v), c(v_next), c(terminal),
                      c([False, True, False, False, True, False]), gamma, c(valid))
    np.testing.assert_allclose(np.asarray(got)[[0, 1, 2, 3, 5], 0], [r0, r1, r2, r3, r5],
                               rtol=1e-6)


def test_update_loss_equals_the_hand_computed_value(bandit):
    learner, update, state = bandit
    K, N, gamma = 4, 2, 0.99
    obs_seq = np.asarray(jax.random.uniform(jax.random.PRNGKey(1), (K + 1, N, 3)), np.float32)
    obs, next_obs = obs_seq[:-1].copy(), obs_seq[1:].copy()
    terminal = np.zeros((K, N), bool)
    ended = np.zeros((K, N), bool)
    terminal[1, 0] = ended[1, 0] = True  # env 0: a terminal in the middle
    ended[2, 1] = True  # env 1: a time-limit truncation in the middle
    next_obs[1, 0] = 7.0  # a terminal step's next state: its value is never used
    next_obs[2, 1] = 0.3  # the truncated episode's last state (the next row is a reset)
    obs[2, 0], obs[3, 1] = 0.9, 0.1  # the new episodes' first states
    next_obs[1, 1] = obs[2, 1]
    action = np.asarray([[0, 1], [1, 1], [0, 0], [1, 0]], np.int32)
    reward = np.asarray([[1.0, 0.0], [0.5, 2.0], [0.0, 1.0], [1.0, -1.0]], np.float32)
    rollout = Transition(obs=jnp.asarray(obs), action=jnp.asarray(action, jnp.float32),
                         reward=jnp.asarray(reward), next_obs=jnp.asarray(next_obs),
                         terminal=jnp.asarray(terminal), ended=jnp.asarray(ended))

    out, value = (np.asarray(x, np.float64) for x in _forward(state, state.params, obs))
    _, v_next = (np.asarray(x, np.float64) for x in _forward(state, state.params, next_obs))
    R = np.zeros((K, N))
    for n in range(N):
        for t in reversed(range(K)):
            boot = v_next[t, n] if (ended[t, n] or t == K - 1) else R[t + 1, n]
            R[t, n] = reward[t, n] + gamma * (0.0 if terminal[t, n] else 1.0) * boot
    assert R[1, 0] == pytest.approx(0.5) and R[2, 1] == pytest.approx(1 + gamma * v_next[2, 1])
    logp = out - np.log(np.sum(np.exp(out), axis=-1, keepdims=True))
    chosen = np.take_along_axis(logp, action[..., None], axis=-1)[..., 0]
    adv = R - value
    ent = -np.sum(np.exp(logp) * logp, axis=-1)
    want = (-np.mean(chosen * adv) + 0.25 * np.mean(np.square(adv)) - 0.05 * np.mean(ent))

    total, parts = jax.jit(a2c.loss)(state, state.params, jnp.asarray(obs), jnp.asarray(action),
                            jnp.asarray(R, jnp.float32))
    assert float(total) == pytest.approx(want, rel=1e-5, abs=1e-6)
    new, metrics = update(state, rollout, jax.random.PRNGKey(2))
    assert float(metrics["loss"]) == pytest.approx(want, rel=1e-4, abs=1e-5)
    assert float(metrics["entropy"]) == pytest.approx(np.mean(ent), rel=1e-5)
    assert float(metrics["return_mean"]) == pytest.approx(np.mean(R), rel=1e-5)
    # one gradient step: the counter, the steps trained on, and parameters that moved
    assert int(new.updates) == 1 and float(new.steps) == K * N
    moved = jax.tree.map(lambda a, b: float(np.max(np.abs(np.asarray(a) - np.asarray(b)))),
                         state.params, new.params)
    assert max(jax.tree.leaves(moved)) > 0


def test_gradient_clip_only_when_asked():
    """RMSProp's second moment after one step is ``(1 - decay) g^2`` of the gradient applied:
    its sum is ``0.01 |g|^2``, the raw norm unclipped and ``max_grad_norm`` clipped."""
    sizes = Sizes(obs_size=2, action_size=1, num_actions=2)
    rollout = Transition(obs=jnp.ones((3, 1, 2)), action=jnp.zeros((3, 1)),
                         reward=jnp.full((3, 1), 50.0), next_obs=jnp.ones((3, 1, 2)),
                         terminal=jnp.zeros((3, 1), bool), ended=jnp.zeros((3, 1), bool))
    for clip in (0.0, 0.5):
        learner = registry.get("a2c").build({"hidden": [4], "max_grad_norm": clip}, sizes)
        # init inside the jit: op by op it compiled ~20 programs
        s1, m = jax.jit(lambda k, r, k1: learner.update(learner.init(k), r, k1))(
            jax.random.PRNGKey(0), rollout, jax.random.PRNGKey(1))
        norm = float(m["grad_norm"])  # the raw gradient's norm
        assert norm > 1.0
        applied = norm if clip == 0.0 else clip
        nu = sum(float(np.sum(np.asarray(x))) for x in jax.tree.leaves(s1.opt_state.nu))
        assert nu == pytest.approx(0.01 * applied ** 2, rel=1e-4)


def test_learns_a_two_armed_bandit(bandit):
    """One state, action 1 pays 1 and action 0 nothing, each step its own episode: 40 updates
    on rollouts sampled from the current policy take pi(1) from about 1/2 to above 0.9."""
    learner, update, state = bandit
    K, N = 8, 2
    obs = jnp.broadcast_to(jnp.array([1.0, 0.0, 1.0]), (K, N, 3))
    done = jnp.ones((K, N), bool)

    def probs(s):
        return float(jax.nn.softmax(_forward(s, s.params, obs[0, :1])[0])[0, 1])

    start = probs(state)

    @jax.jit
    def step(state, k):
        a, _ = learner.act(state, obs.reshape(K * N, 3), (), k, True)
        a = a.reshape(K, N).astype(jnp.float32)
        return update(state, Transition(obs=obs, action=a, reward=a, next_obs=obs,
                                        terminal=done, ended=done), k)[0]

    for k in jax.random.split(jax.random.PRNGKey(3), 40):
        state = step(state, k)
    assert 0.3 < start < 0.7 and probs(state) > 0.9
    assert int(state.updates) == 40


def test_continuous_actions_update():
    sizes = Sizes(obs_size=3, action_size=2)
    learner = registry.get("a2c").build({"hidden": [8]}, sizes)
    state = jax.jit(learner.init)(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (4, 2, 3))
    action, _ = jax.jit(learner.act, static_argnums=4)(state, obs.reshape(8, 3), (),
                                                       jax.random.PRNGKey(2), True)
    assert float(jnp.max(jnp.abs(action))) <= 1.0
    rollout = Transition(obs=obs, action=action.reshape(4, 2, 2), reward=jnp.ones((4, 2)),
                         next_obs=obs, terminal=jnp.zeros((4, 2), bool),
                         ended=jnp.zeros((4, 2), bool))
    new, metrics = jax.jit(learner.update)(state, rollout, jax.random.PRNGKey(3))
    assert all(np.isfinite(float(v)) for v in metrics.values())
    assert "log_std_mean" in learner.diagnostics(new, ())


# -- the registry, the config table, the CLI ---------------------------------------------------
def test_spec_config_checks_and_tables(tmp_path):
    spec = registry.get("a2c")
    assert "a2c" in registry.names() and spec.table == "a2c" and spec.driver == "on-policy"
    assert spec.schedule == (5, 1) and set(spec.action_spaces) == {"discrete", "continuous"}
    for bad, key in (({"optimizer": "sgd"}, "optimizer"), ({"lr": 0}, "lr"),
                     ({"hidden": []}, "hidden"), ({"gamma": 1.5}, "gamma"),
                     ({"max_grad_norm": -1}, "max_grad_norm"),
                     ({"torso": {"frame_shape": [8, 8, 1]}, "normalize_obs": True},
                      "normalize_obs")):
        with pytest.raises(ValueError, match=key):
            spec.build(bad, Sizes(obs_size=3, action_size=1))
    with pytest.raises(UserError, match="a2c.learning_rate") as exc:
        _config(LINE, a2c={"learning_rate": 3e-3})
    assert "\n" not in str(exc.value)
    assert _config(LINE, a2c={"lr": 3e-3}).a2c == {"lr": 3e-3}
    # an [a2c] table in an experiment file reaches the runs that use a2c
    from rmjax.sweep.experiment import load_experiment

    path = tmp_path / "exp.toml"
    path.write_text(f'name = "t"\n[defaults]\nsteps = 64\nlearner = "a2c"\nalgo = "cpb"\n'
                    f'env = "{LINE}"\n[defaults.a2c]\nlr = 2e-3\nhidden = [4]\n'
                    '[[grid]]\nseeds = 1\n')
    (run,) = load_experiment(path).runs
    assert run.config.learner == "a2c" and run.config.a2c == {"lr": 2e-3, "hidden": [4]}
    # the Doom tasks start a2c from the Nature torso
    doom = task_defaults("doom-deathmatch", "a2c")["a2c"]
    assert doom["torso"]["kind"] == "nature" and doom["hidden"] == []


def test_crm_is_refused_in_one_line():
    from rmjax.train.loop import make_train

    with pytest.raises(UserError, match="CRM needs an off-policy learner") as exc:
        make_train(_config(LINE, algo="crm"))
    assert "\n" not in str(exc.value)


def test_cli_trains_the_line_task_with_one_update_per_rollout(tmp_path):
    """``rmjax train --learner a2c`` on a tiny run, lr from ``--set a2c.lr``: 512 steps of 4
    environments x 8-step rollouts are 16 updates."""
    from click.testing import CliRunner

    from rmjax.cli import cli

    out = tmp_path / "run"
    r = CliRunner().invoke(cli, ["train", LINE, "--learner", "a2c", "--algo", "cpb",
                                 "--steps", "512", "--no-progress", "--processes", "inline",
                                 "--out", str(out), "--set", "a2c.lr=3e-3",
                                 "--set", "a2c.hidden=[8]", "--set", "num_envs=4",
                                 "--set", "steps_per_iteration=8", "--set", "eval_points=1"])
    assert r.exit_code == 0, r.output
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["learner"] == "a2c" and config["config"]["a2c"]["lr"] == 3e-3
    assert config["learner"]["name"] == "a2c" and config["learner"]["a2c"]["lr"] == 3e-3
    lines = (out / "learner.csv").read_text().splitlines()
    header, last = lines[0].split(","), lines[-1].split(",")
    assert float(last[header.index("updates")]) == 512 / (4 * 8)


@pytest.mark.slow  # a second training loop compile; the bandit test is the fast check
def test_a2c_learns_the_line_task():
    """Deterministic (fixed seed): the line task (right end, then left end: 9 steps at best,
    reward 1): the greedy policy reaches the goal and the training reward per step passes
    half the optimum within 8k steps (entropy 0.01 keeps the acting policy stochastic)."""
    from rmjax.train.run import train

    cfg = _config(LINE, algo="cpb", seeds=2, steps=8192, num_envs=8, steps_per_iteration=8,
                  eval_points=4, eval_episodes=4, stats_window=20,
                  a2c={"hidden": [16, 16], "lr": 3e-3})
    res = train(cfg)
    first = [r for r in res.rows if r["step"] == 2048]
    last = [r for r in res.rows if r["step"] == 8192]
    optimum = 1.0 / 9.0
    for f, l in zip(first, last):
        assert l["reward_per_step"] > 0.5 * optimum > f["reward_per_step"] + 0.02
        assert l["eval_return"] == 1.0
    assert np.asarray(res.carry.learner.updates).tolist() == [8192 // (8 * 8)] * 2


@pytest.mark.slow  # heavy compile; `make test-slow`
def test_short_doom_deathmatch_a2c_run():
    pytest.importorskip("vizdoom")
    from rmjax.train.host_loop import train_host

    values = merge(task_defaults("doom-deathmatch", "a2c"),
                   {"env": "doom-deathmatch", "learner": "a2c", "algo": "cpb", "steps": 40,
                    "eval_points": 1, "num_envs": 2, "steps_per_iteration": 5,
                    "env_options": {"workers": 2}})
    values["a2c"] = dict(values["a2c"], torso={**values["a2c"]["torso"], "dense": 32})
    res = train_host(resolve_config(values))
    assert res.summary["complete"] and res.rows[-1]["step"] == 40
    assert res.learner_rows[-1]["updates"] == 4
    assert all(np.isfinite(v) for k, v in res.learner_rows[-1].items() if isinstance(v, float))


def test_experiment_file():
    from rmjax.sweep.experiment import load_experiment

    exp = load_experiment(ROOT / "experiments" / "doom_deathmatch_a2c.toml")
    assert [r.name for r in exp.runs] == [
        f"doom-deathmatch__cpb__{t}"
        for t in ("none", "shaping-attack", "shaping-defence", "shaping-all", "none-lr7e-4")]
    assert all(r.config.learner == "a2c" and r.config.steps_per_iteration == 5
               for r in exp.runs)
    assert [r.config.abstract_mdp.get("shape_categories") for r in exp.runs] == [
        None, [0], [1], None, None]
    assert [r.config.a2c.get("lr") for r in exp.runs] == [None] * 4 + [7e-4]
