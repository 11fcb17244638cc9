"""TD3: the clipped double-Q target with smoothing written out by hand, delayed actor and target
updates, exploration noise, config checks, a continuous bandit it must learn (vmapped over
seeds), and (slow) a short CRM run on the swimmer through train()."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.agents import registry, td3
from rmjax.agents.base import Sizes, Transition
from rmjax.errors import UserError
from rmjax.train.config import resolve_config

_init = jax.jit(td3.init, static_argnums=(2, 3))
_update = jax.jit(td3.update)


# -- a hand implementation from the raw parameter arrays ----------------------------------------
def _mlp(p, x):
    h = jax.nn.relu(x @ p["hidden_0"]["kernel"] + p["hidden_0"]["bias"])
    return h @ p["output"]["kernel"] + p["output"]["bias"]


def _hand_actor(params, x):
    return np.tanh(np.asarray(_mlp(params["params"]["mlp"], x)))


def _hand_critic(params, i, x, a):
    p = jax.tree.map(lambda leaf: leaf[i], params)["params"]["mlp"]
    return _mlp(p, jnp.concatenate([x, a], -1))[..., 0]


def _batch(key, n, obs_size, action_size):
    ks = jax.random.split(key, 4)
    return Transition(
        obs=jax.random.normal(ks[0], (n, obs_size)),
        action=jax.random.uniform(ks[1], (n, action_size), minval=-1, maxval=1),
        reward=jax.random.normal(ks[2], (n,)),
        next_obs=jax.random.normal(ks[3], (n, obs_size)),
        terminal=jnp.arange(n) % 3 == 0)


def _state(cfg, obs_size=3, action_size=2):
    state = _init(jax.random.PRNGKey(0), cfg, obs_size, action_size)
    # Targets unlike the online nets: a shifted actor (so mu' + noise leaves [-1, 1] on some
    # rows) and a second target critic that is minus the first (so the min takes each).
    ta = jax.tree.map(lambda x: x + 0.4, state.target_actor_params)
    tc = state.target_critic_params
    out = tc["params"]["mlp"]["output"]
    out = {k: v.at[1].set(-v[0] * 30.0) for k, v in out.items()}
    out = {**out, "kernel": out["kernel"].at[0].multiply(30.0),
           "bias": out["bias"].at[0].set(0.05)}
    tc = {"params": {"mlp": {**tc["params"]["mlp"], "output": out}}}
    return state.replace(target_actor_params=ta, target_critic_params=tc)


def test_target_is_clipped_double_q_with_clipped_smoothing_noise():
    cfg = td3.TD3Config(hidden=(4,), gamma=0.9, policy_noise=0.6, noise_clip=0.5)
    state = _state(cfg)
    b = _batch(jax.random.PRNGKey(1), 6, 3, 2)
    key = jax.random.PRNGKey(5)
    y = td3.td_target(state, b.reward, b.next_obs, b.terminal, key)

    eps = 0.6 * np.asarray(jax.random.normal(key, (6, 2)))
    assert np.any(np.abs(eps) > 0.5)  # the clip matters
    eps = np.clip(eps, -0.5, 0.5)
    mu = _hand_actor(state.target_actor_params, b.next_obs)
    assert np.any(np.abs(mu + eps) > 1.0)  # so does the action clip
    a1 = np.clip(mu + eps, -1.0, 1.0)
    q1 = np.asarray(_hand_critic(state.target_critic_params, 0, b.next_obs, a1))
    q2 = np.asarray(_hand_critic(state.target_critic_params, 1, b.next_obs, a1))
    assert np.any(q1 < q2) and np.any(q2 < q1)  # the min takes each critic somewhere
    want = np.asarray(b.reward) + 0.9 * (1 - np.asarray(b.terminal)) * np.minimum(q1, q2)
    np.testing.assert_allclose(y, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(y[np.asarray(b.terminal)], np.asarray(b.reward)[
        np.asarray(b.terminal)])
    # The update draws the noise from its own key, in the same way.
    _, m = _update(state, b, key)
    np.testing.assert_allclose(float(m["target_mean"]), want.mean(), rtol=1e-5)


def _leaves_equal(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_critic_every_update_actor_and_targets_every_second():
    cfg = td3.TD3Config(hidden=(4,), actor_lr=1e-2, critic_lr=3e-2, tau=0.1, gamma=0.9)
    s0 = _state(cfg)
    b = _batch(jax.random.PRNGKey(2), 8, 3, 2)
    key = jax.random.PRNGKey(3)

    # Update 1: a critic step on mse(Q1, y) + mse(Q2, y); actor, its Adam state and both
    # targets untouched.
    s1, m1 = _update(s0, b, key)
    y = td3.td_target(s0, b.reward, b.next_obs, b.terminal, key)

    def loss(cp):
        return sum(jnp.mean((_hand_critic(cp, i, b.obs, b.action) - y) ** 2) for i in (0, 1))

    want_loss, g = jax.value_and_grad(loss)(s0.critic_params)
    np.testing.assert_allclose(float(m1["critic_loss"]), float(want_loss), rtol=1e-5)
    # Adam's first step is lr * g / (|g| + eps).
    want_c = jax.tree.map(lambda p, g_: p - 3e-2 * g_ / (np.abs(g_) + 1e-8), s0.critic_params, g)
    jax.tree.map(lambda a, w: np.testing.assert_allclose(a, w, rtol=1e-5, atol=1e-6),
                 s1.critic_params, want_c)
    assert _leaves_equal(s1.actor_params, s0.actor_params)
    assert _leaves_equal(s1.actor_opt_state, s0.actor_opt_state)
    assert _leaves_equal(s1.target_actor_params, s0.target_actor_params)
    assert _leaves_equal(s1.target_critic_params, s0.target_critic_params)
    assert int(s1.step) == 1 and float(m1["actor_loss"]) == 0.0

    # Update 2: the actor's first Adam step on -mean(Q1(s, mu(s))) with the critic after this
    # update's critic step, then soft updates of both targets.
    s2, m2 = _update(s1, b, key)
    c2 = s2.critic_params
    assert not _leaves_equal(c2, s1.critic_params)

    def actor_loss(ap):
        mu = jnp.tanh(_mlp(ap["params"]["mlp"], b.obs))
        return -jnp.mean(_hand_critic(c2, 0, b.obs, mu))

    la, ga = jax.value_and_grad(actor_loss)(s1.actor_params)
    np.testing.assert_allclose(float(m2["actor_loss"]), float(la), rtol=1e-5)
    want_a = jax.tree.map(lambda p, g_: p - 1e-2 * g_ / (np.abs(g_) + 1e-8), s1.actor_params, ga)
    jax.tree.map(lambda a, w: np.testing.assert_allclose(a, w, rtol=1e-5, atol=1e-6),
                 s2.actor_params, want_a)
    for target, old, online in ((s2.target_actor_params, s1.target_actor_params, s2.actor_params),
                                (s2.target_critic_params, s1.target_critic_params, c2)):
        jax.tree.map(lambda t, o, n: np.testing.assert_allclose(t, 0.9 * o + 0.1 * n, rtol=1e-5,
                                                                atol=1e-7), target, old, online)

    # Update 3: the actor is left alone again, and the last actor loss is reported.
    s3, m3 = _update(s2, b, key)
    assert _leaves_equal(s3.actor_params, s2.actor_params)
    assert _leaves_equal(s3.target_critic_params, s2.target_critic_params)
    assert float(m3["actor_loss"]) == float(m2["actor_loss"])


def test_policy_delay_three_under_scan():
    cfg = td3.TD3Config(hidden=(4,), policy_delay=3)
    s = _state(cfg)
    b = _batch(jax.random.PRNGKey(2), 8, 3, 2)

    def body(state, k):
        new, _ = td3.update(state, b, k)
        moved = jnp.any(new.actor_params["params"]["mlp"]["output"]["bias"]
                        != state.actor_params["params"]["mlp"]["output"]["bias"])
        return new, moved

    _, moved = jax.jit(lambda s: jax.lax.scan(body, s, jax.random.split(
        jax.random.PRNGKey(0), 7)))(s)
    assert moved.tolist() == [False, False, True, False, False, True, False]


def test_act_noise_clipping_and_traced_explore():
    s = _init(jax.random.PRNGKey(0), td3.TD3Config(hidden=(4,), exploration_noise=0.1), 3, 2)
    obs = jnp.zeros((2000, 3))
    greedy = td3.act(s, obs, jax.random.PRNGKey(1), False)
    np.testing.assert_allclose(greedy, td3.policy(s, obs))
    noisy = td3.act(s, obs, jax.random.PRNGKey(1), True)
    np.testing.assert_allclose(float(jnp.std(noisy - greedy)), 0.1, rtol=0.1)
    wide = td3.act(s.replace(config=s.config.replace(exploration_noise=jnp.float32(3.0))), obs,
                   jax.random.PRNGKey(1), True)
    assert float(jnp.max(jnp.abs(wide))) == 1.0
    traced = jax.jit(td3.act)(s, obs, jax.random.PRNGKey(1), jnp.bool_(False))
    np.testing.assert_allclose(traced, greedy, rtol=1e-6)


def test_twin_critics_are_two_independent_networks():
    s = _init(jax.random.PRNGKey(0), td3.TD3Config(hidden=(4,)), 3, 2)
    k = s.critic_params["params"]["mlp"]["hidden_0"]["kernel"]
    assert k.shape == (2, 5, 4) and not np.allclose(k[0], k[1])
    q = td3.twin_q(s, jnp.ones((7, 3)), jnp.zeros((7, 2)))
    assert q.shape == (2, 7)


@pytest.mark.slow
def test_normaliser_is_ddpgs_and_optional():
    learner = td3.build({"hidden": [4]}, Sizes(obs_size=3, action_size=1))
    assert learner.observe is None and learner.batch_size == 100  # off by default (TD3)
    assert learner.learning_starts == 0
    assert td3.build({"learning_starts": 500}, Sizes(3, 1)).learning_starts == 500
    learner = td3.build({"hidden": [4], "normalize_obs": True}, Sizes(obs_size=3, action_size=1))
    s = learner.init(jax.random.PRNGKey(0))
    x = 3.0 + 2.0 * jax.random.normal(jax.random.PRNGKey(1), (500, 3))
    s = learner.observe(s, x, None)
    np.testing.assert_allclose(s.obs_rms.mean, np.asarray(x).mean(0), rtol=1e-3, atol=1e-3)
    z = td3.normalize_obs(s, x)
    assert abs(float(jnp.mean(z))) < 0.05 and float(jnp.max(jnp.abs(z))) <= 5.0


def test_config_errors_and_registry():
    spec = registry.get("td3")
    assert (spec.table, spec.driver, spec.action_spaces, spec.schedule) == (
        "td3", "off-policy", ("continuous",), (100, 50))
    for bad, words in (({"tau": 2.0}, "tau"), ({"hidden": []}, "hidden"),
                       ({"policy_delay": 0}, "policy_delay"), ({"gamma": "x"}, "gamma"),
                       ({"activation": "sigmoid"}, "activation"),
                       ({"learning_starts": -1}, "learning_starts")):
        with pytest.raises(ValueError, match=words):
            spec.build(bad, Sizes(obs_size=3, action_size=1))
    with pytest.raises(TypeError):
        spec.build({"bogus": 1}, Sizes(obs_size=3, action_size=1))
    with pytest.raises(UserError, match="unknown key 'td3.bogus'.*td3.policy_delay"):
        resolve_config({"env": "swimmer-circle", "learner": "td3", "td3": {"bogus": 1}})
    cfg = resolve_config({"env": "swimmer-circle", "learner": "td3", "td3": {"hidden": [16]}})
    assert cfg.td3 == {"hidden": [16]}


def test_rejected_for_discrete_actions():
    import rmjax.envs
    from rmjax.train.drivers import learner_spec

    cfg = resolve_config({"env": "office-t3", "learner": "td3"})
    with pytest.raises(UserError, match="does not support the discrete actions"):
        learner_spec(cfg, rmjax.envs.make("office-t3"))


@pytest.mark.slow
def test_learns_continuous_bandit_and_vmaps_over_seeds():
    """1-step bandit: r = -(a - target(s))^2, terminal. The actor must output target(s)."""
    O, U, A = 2, 2, 1
    w = jnp.array([0.5, -0.3])
    cfg = td3.TD3Config(hidden=(32, 32), batch_size=64, actor_lr=3e-3, critic_lr=3e-3)

    def target(obs_env, u):
        return obs_env @ w + 0.2 * (2 * u - 1)  # depends on the RM state too

    def inputs(obs_env, u):
        return jnp.concatenate([obs_env, jax.nn.one_hot(u, U)], -1)

    def train(key):
        k0, key = jax.random.split(key)
        state = td3.init(k0, cfg, O + U, A)

        def body(state, k):
            kb, ka, ku, kt = jax.random.split(k, 4)
            obs = jax.random.uniform(kb, (64, O), minval=-1, maxval=1)
            u = jax.random.randint(ku, (64,), 0, U)
            a = jax.random.uniform(ka, (64, A), minval=-1, maxval=1)
            r = -jnp.square(a[:, 0] - target(obs, u))
            x = inputs(obs, u)
            state, m = td3.update(state, Transition(x, a, r, x, jnp.ones((64,), bool)), kt)
            return state, m["critic_loss"]

        state, _ = jax.lax.scan(body, state, jax.random.split(key, 1000))
        obs = jax.random.uniform(jax.random.PRNGKey(7), (256, O), minval=-1, maxval=1)
        u = jnp.arange(256) % U
        err = td3.act(state, inputs(obs, u), key, False)[:, 0] - target(obs, u)
        return jnp.sqrt(jnp.mean(jnp.square(err))), jnp.max(jnp.abs(err))

    rms, worst = jax.jit(jax.vmap(train))(jax.random.split(jax.random.PRNGKey(0), 2))
    # An untrained actor (a = 0) is off by 0.39 rms; the largest errors are at the corners,
    # where the target nears the edge of tanh's range.
    assert float(jnp.max(rms)) < 0.07 and float(jnp.max(worst)) < 0.25, (rms, worst)


@pytest.mark.slow
def test_short_crm_run_on_swimmer():
    from rmjax.train.config import merge
    from rmjax.train.defaults import task_defaults
    from rmjax.train.run import train

    cfg = resolve_config(merge(task_defaults("swimmer-circle", "td3"), {
        "env": "swimmer-circle", "algo": "crm", "learner": "td3", "steps": 160,
        "steps_per_iteration": 20, "updates_per_iteration": 4, "eval_points": 2,
        "eval_episodes": 0, "replay_capacity": 1000,
        "td3": {"hidden": [16, 16], "batch_size": 8}}))
    result = train(cfg)
    assert [r["step"] for r in result.rows] == [80, 160]
    state = result.carry.learner.learner
    assert int(np.asarray(state.step).reshape(-1)[0]) == 32
    for leaf in jax.tree.leaves((state.actor_params, state.critic_params)):
        assert np.all(np.isfinite(np.asarray(leaf)))
