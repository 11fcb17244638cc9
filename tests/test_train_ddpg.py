"""The DDPG learner adapter and the training loop on the toy line environment (pure JAX, so
fast): which rows the normaliser and the replay see, and the parameter-noise schedule."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.experience import replay
from rmjax.train.config import resolve_config
from rmjax.train.drivers import make_learner
from rmjax.train.loop import make_train
from test_product_wrapper import make_toy

# Actions that walk the line through `a` (x > 1) and no proposition, so the reachability
# masks vary: after `a` only RM state 1 is reachable, after nothing both are.
ACTIONS = [2.0, 0.0, -2.0, 0.0, 2.0, -2.0, 0.0, 0.0]


def toy_config(**values):
    base = {"env": "toy-line", "algo": "crm", "steps": 64, "steps_per_iteration": 8,
            "updates_per_iteration": 0, "eval_points": 1, "eval_episodes": 0,
            "replay_capacity": 64, "ddpg": {"hidden": [4], "batch_size": 4}}
    base.update(values)
    return resolve_config(base)


def collect(env, num_envs, key=0):
    """One iteration of steps as the loop records them (leading axes [K, N])."""
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(key), num_envs))
    actions = jnp.broadcast_to(jnp.asarray(ACTIONS)[:, None, None], (len(ACTIONS), num_envs, 1))

    def body(s, a):
        nxt = jax.vmap(env.step)(s, a)
        return nxt, {"transition": nxt.info["transition"], "crm": nxt.info["crm"],
                     "action": a, "reward": nxt.reward}

    return jax.lax.scan(body, state, actions)[1]


@pytest.fixture(scope="module")
def toy_env():
    return make_toy(episode_length=6)


@pytest.fixture(scope="module")
def toy_steps(toy_env):
    steps = jax.jit(collect, static_argnums=(0, 1))(toy_env, 2)
    valid = np.asarray(steps["transition"]["crm_valid"])
    assert 0 < valid.sum() < valid.size  # some counterfactual rows are unreachable
    return steps


@pytest.mark.parametrize("algo, mode, reachable_only", [
    ("crm", "ground", True), ("crm", "rows", True), ("crm", "ground", False),
    ("crm", "rows", False), ("cpb", "ground", True), ("cpb", "rows", True)])
def test_normaliser_and_replay_see_the_stored_rows(toy_env, toy_steps, algo, mode,
                                                   reachable_only):
    cfg = toy_config(algo=algo, replay_mode=mode, crm_reachable_only=reachable_only)
    learner = make_learner(cfg, toy_env)
    lstate = learner.init(jax.random.PRNGKey(0))
    out, _ = jax.jit(learner.learn)(lstate, toy_steps, jax.random.PRNGKey(1))
    state, buf = out.learner, out.replay
    tr = jax.tree.map(np.asarray, toy_steps["transition"])
    U = toy_env.num_rm_states
    obs_env = tr["obs_env"].reshape(-1, 2)
    if algo == "crm":  # every stored counterfactual row: (obs_env, one_hot(u)) for valid u
        valid = tr["crm_valid"].reshape(-1, U) if reachable_only else np.ones((len(obs_env), U))
        steps_i, us = np.nonzero(valid)
        inputs = np.concatenate([obs_env[steps_i], np.eye(U)[us]], axis=-1)
    else:  # the real row
        inputs = np.concatenate([obs_env, np.eye(U)[tr["rm_state"].reshape(-1)]], axis=-1)
    count = len(inputs) + 1e-2  # Baselines' sums start at 1e-2
    mean = inputs.sum(0) / count
    np.testing.assert_allclose(state.obs_rms.count, count, rtol=1e-6)
    np.testing.assert_allclose(state.obs_rms.mean, mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(state.obs_rms.var,
                               (np.square(inputs).sum(0) + 1e-2) / count - mean ** 2,
                               rtol=1e-4, atol=1e-5)
    # The replay holds the same rows (as counted by the rows layout).
    assert int(replay.num_rows(buf, toy_env.rm, algo)) == len(inputs)
    assert learner.info["replay"]["crm_reachable_only"] == (reachable_only and algo == "crm")


def test_param_noise_adapts_only_once_the_buffer_holds_a_batch(toy_env, toy_steps):
    # 8 steps x 2 envs per learn call, at most U = 2 rows each; CRM batch = U * 24 = 48 rows:
    # the first call stores fewer rows than a batch (some are unreachable), the second more.
    cfg = toy_config(updates_per_iteration=1, ddpg={"hidden": [4], "batch_size": 24,
                                                    "noise": "adaptive-param_0.2"})
    learner = make_learner(cfg, toy_env)
    learn = jax.jit(learner.learn)
    lstate = learner.init(jax.random.PRNGKey(0))
    stddevs, rows = [], []
    for i in range(3):
        lstate, _ = learn(lstate, toy_steps, jax.random.PRNGKey(i))
        stddevs.append(float(lstate.learner.param_noise_stddev))
        rows.append(int(replay.num_rows(lstate.replay, toy_env.rm, "crm")))
    assert rows[0] < 48 <= rows[1]
    assert stddevs[0] == pytest.approx(0.2)
    assert stddevs[1] != pytest.approx(0.2)
    assert stddevs[2] != pytest.approx(stddevs[1])


def test_each_env_keeps_its_perturbed_actor_for_a_whole_episode():
    # Episodes of 6 steps (truncation; these actions never reach the RM's goal), 4 steps per
    # iteration, 2 envs: the perturbed actors are drawn at the start, kept over the first
    # learn call (after step 4) and replaced when both episodes end (step 6).
    cfg = toy_config(num_envs=2, steps=8, steps_per_iteration=4, updates_per_iteration=2,
                     eval_points=2, ddpg={"hidden": [4], "batch_size": 2,
                                          "noise": "adaptive-param_0.2"})
    trainer = make_train(cfg, env=make_toy(episode_length=6))
    assert trainer.schedule.iterations_per_chunk == 1
    chunk = jax.jit(trainer.chunk)
    carry = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    hidden = lambda params: np.asarray(params["params"]["mlp"]["hidden_0"]["kernel"])  # noqa
    k0 = hidden(carry.actor_state.params)
    assert not np.allclose(k0[0], k0[1])  # one actor per env
    c1, _ = chunk(carry)
    assert not np.allclose(hidden(c1.learner.learner.actor_params),
                           hidden(carry.learner.learner.actor_params))  # the actor learned, ...
    np.testing.assert_array_equal(hidden(c1.actor_state.params), k0)  # ... exploration kept
    c2, _ = chunk(c1)
    assert int(c2.stats.episodes) == 2
    k2 = hidden(c2.actor_state.params)
    assert not np.allclose(k2[0], k0[0]) and not np.allclose(k2[1], k0[1])
