"""SAC: the squashed-Gaussian log-density against a numerical reference, the soft target and
the update written out by hand, the temperature's gradient sign, config checks, a continuous
bandit it must learn (vmapped over seeds), and (slow) a short CRM run on the swimmer."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.agents import registry, sac
from rmjax.agents.base import Sizes, Transition
from rmjax.train.config import resolve_config

_init = jax.jit(sac.init, static_argnums=(2, 3))
_update = jax.jit(sac.update)


# -- references ---------------------------------------------------------------------------------
def _norm_cdf(x):
    return 0.5 * (1.0 + np.vectorize(math.erf)(x / math.sqrt(2.0)))


def _numerical_log_density(a, mean, std, h=1e-6):
    """log p(a) of a = tanh(u), u ~ N(mean, std): d/da P(tanh(u) <= a) by central differences
    (float64), summed over the independent action dimensions."""
    cdf = lambda x: _norm_cdf((np.arctanh(x) - mean) / std)  # noqa: E731
    return np.sum(np.log((cdf(a + h) - cdf(a - h)) / (2 * h)), axis=-1)


def _hand_log_prob(u, mean, log_std):
    """float64: log N(u) - log sech^2(u), with log sech^2(u) = log 4 - 2 logaddexp(u, -u)."""
    u, mean, log_std = (np.asarray(x, np.float64) for x in (u, mean, log_std))
    log_n = -0.5 * ((u - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
    return np.sum(log_n - (np.log(4.0) - 2 * np.logaddexp(u, -u)), axis=-1)


def _mlp(p, x):
    h = jax.nn.relu(x @ p["hidden_0"]["kernel"] + p["hidden_0"]["bias"])
    return h @ p["output"]["kernel"] + p["output"]["bias"]


def _hand_dist(params, x):
    out = _mlp(params["params"]["mlp"], x)
    mean, log_std = jnp.split(out, 2, axis=-1)
    return mean, jnp.clip(log_std, -20.0, 2.0)


def _hand_sample(params, x, key):
    mean, log_std = _hand_dist(params, x)
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    return u, mean, log_std


def _hand_critic(params, i, x, a):
    p = jax.tree.map(lambda leaf: leaf[i], params)["params"]["mlp"]
    return _mlp(p, jnp.concatenate([x, a], -1))[..., 0]


@functools.partial(jax.jit, static_argnums=(1, 2, 3))  # one program, not one per op
def _batch(key, n, obs_size, action_size):
    ks = jax.random.split(key, 4)
    return Transition(
        obs=jax.random.normal(ks[0], (n, obs_size)),
        action=jax.random.uniform(ks[1], (n, action_size), minval=-1, maxval=1),
        reward=jax.random.normal(ks[2], (n,)),
        next_obs=jax.random.normal(ks[3], (n, obs_size)),
        terminal=jnp.arange(n) % 3 == 0)


@jax.jit
def _state(cfg, log_alpha=math.log(0.3)):
    state = _init(jax.random.PRNGKey(0), cfg, 3, 2)
    # A log_std output above the clip on the second action dimension; targets unlike the
    # online critics, and unlike each other.
    ap = state.actor_params
    out = ap["params"]["mlp"]["output"]
    ap = {"params": {"mlp": {**ap["params"]["mlp"], "output": {
        "kernel": out["kernel"] * 100.0, "bias": jnp.array([0.3, -0.2, -0.5, 3.0])}}}}
    tc = jax.tree.map(lambda x: x * 1.5 - 0.02, state.target_critic_params)
    tc_out = tc["params"]["mlp"]["output"]
    tc_out = {"kernel": tc_out["kernel"].at[0].multiply(40.0).at[1].multiply(-40.0),
              "bias": tc_out["bias"].at[0].add(4.5)}
    tc = {"params": {"mlp": {**tc["params"]["mlp"], "output": tc_out}}}
    return state.replace(actor_params=ap, target_critic_params=tc,
                         log_alpha=jnp.float32(log_alpha))


def test_squashed_gaussian_log_prob_matches_numerical_density():
    rng = np.random.default_rng(0)
    mean = rng.uniform(-1.5, 1.5, (200, 3))
    log_std = rng.uniform(-1.5, 0.5, (200, 3))
    u = np.clip(mean + np.exp(log_std) * rng.normal(size=(200, 3)), -3.0, 3.0)
    got = sac.squashed_gaussian_log_prob(jnp.asarray(u, jnp.float32),
                                         jnp.asarray(mean, jnp.float32),
                                         jnp.asarray(log_std, jnp.float32))
    want = _numerical_log_density(np.tanh(u), mean, np.exp(log_std))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=2e-4)
    # Stable where 1 - tanh(u)^2 underflows in float32: log sech^2(u) ~ 2 (log 2 - |u|).
    big = jnp.array([15.0, -40.0, 0.0])
    np.testing.assert_allclose(sac.log_one_minus_tanh_sq(big),
                               [2 * (math.log(2) - 15), 2 * (math.log(2) - 40), 0.0], rtol=1e-6)


def test_sample_and_act():
    cfg = sac.SACConfig(hidden=(4,))
    s = _state(cfg)
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 3))
    key = jax.random.PRNGKey(2)
    a, logp = sac.sample_action(s, obs, key)
    u, mean, log_std = _hand_sample(s.actor_params, obs, key)
    assert float(jnp.max(log_std)) == 2.0  # the clip is in play
    np.testing.assert_allclose(a, np.tanh(u), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(logp, _hand_log_prob(u, mean, log_std), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(sac.act(s, obs, key, True), a, rtol=1e-6)
    np.testing.assert_allclose(sac.act(s, obs, key, False), np.tanh(mean), rtol=1e-6)
    traced = jax.jit(sac.act)(s, obs, key, jnp.bool_(False))
    np.testing.assert_allclose(traced, np.tanh(mean), rtol=1e-6)


def test_soft_target_with_entropy_term():
    cfg = sac.SACConfig(hidden=(4,), gamma=0.9)
    s = _state(cfg)
    b = _batch(jax.random.PRNGKey(1), 6, 3, 2)
    key = jax.random.PRNGKey(5)
    y = sac.soft_target(s, b.reward, b.next_obs, b.terminal, key)

    u, mean, log_std = _hand_sample(s.actor_params, b.next_obs, key)
    a1 = jnp.tanh(u)
    logp = _hand_log_prob(u, mean, log_std)
    q1 = np.asarray(_hand_critic(s.target_critic_params, 0, b.next_obs, a1))
    q2 = np.asarray(_hand_critic(s.target_critic_params, 1, b.next_obs, a1))
    assert np.any(q1 < q2) and np.any(q2 < q1)
    soft_v = np.minimum(q1, q2) - 0.3 * logp
    want = np.asarray(b.reward) + 0.9 * (1 - np.asarray(b.terminal)) * soft_v
    np.testing.assert_allclose(y, want, rtol=1e-4, atol=1e-4)


def _leaves_equal(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def _np(tree):
    return jax.tree.map(np.asarray, tree)


# The hand computations, jitted: op by op they compiled ~140 small programs.
@jax.jit
def _hand_critic_grad(s0, b, k_target):
    y = sac.soft_target(s0, b.reward, b.next_obs, b.terminal, k_target)

    def critic_loss(cp):
        return sum(0.5 * jnp.mean((_hand_critic(cp, i, b.obs, b.action) - y) ** 2)
                   for i in (0, 1))

    return jax.value_and_grad(critic_loss)(s0.critic_params)


@jax.jit
def _hand_actor_grad(actor_params, critic_params, obs, k_actor):
    def actor_loss(ap):
        mean, log_std = _hand_dist(ap, obs)
        u = mean + jnp.exp(log_std) * jax.random.normal(k_actor, mean.shape)
        z = (u - mean) / jnp.exp(log_std)
        logp = jnp.sum(-0.5 * z ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi)
                       - (jnp.log(4.0) - 2 * jnp.logaddexp(u, -u)), -1)
        q = jnp.minimum(_hand_critic(critic_params, 0, obs, jnp.tanh(u)),
                        _hand_critic(critic_params, 1, obs, jnp.tanh(u)))
        return jnp.mean(0.3 * logp - q), logp

    (la, logp), ga = jax.value_and_grad(actor_loss, has_aux=True)(actor_params)
    return la, logp, ga


def test_update_by_hand():
    cfg = sac.SACConfig(hidden=(4,), gamma=0.9, tau=0.1, critic_lr=3e-2, actor_lr=1e-2,
                        alpha_lr=1e-2)
    s0 = _state(cfg)
    b = _batch(jax.random.PRNGKey(2), 8, 3, 2)
    key = jax.random.PRNGKey(3)
    s1, m = _update(s0, b, key)
    k_target, k_actor = jax.random.split(key)

    # Critics: 0.5 * sum_i mean((Q_i - y)^2) at the soft target, one Adam step.
    lc, gc = _hand_critic_grad(s0, b, k_target)
    np.testing.assert_allclose(float(m["critic_loss"]), float(lc), rtol=1e-5)
    c1 = jax.tree.map(lambda p, g: np.asarray(p) - 3e-2 * g / (np.abs(g) + 1e-8),
                      s0.critic_params, _np(gc))
    jax.tree.map(lambda a, w: np.testing.assert_allclose(a, w, rtol=1e-5, atol=1e-6),
                 s1.critic_params, c1)
    # Targets: a soft update towards the new critics, every update.
    jax.tree.map(lambda t, o, n: np.testing.assert_allclose(t, 0.9 * o + 0.1 * n, rtol=1e-5,
                                                            atol=1e-7),
                 s1.target_critic_params, _np(s0.target_critic_params), _np(s1.critic_params))

    # Actor: mean(alpha log pi - min_i Q_i) against the updated critics.
    la, logp, ga = _hand_actor_grad(s0.actor_params, s1.critic_params, b.obs, k_actor)
    np.testing.assert_allclose(float(m["actor_loss"]), float(la), rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(float(m["entropy"]), -float(np.mean(logp)), rtol=1e-3, atol=1e-3)
    a1 = jax.tree.map(lambda p, g: np.asarray(p) - 1e-2 * g / (np.abs(g) + 1e-8),
                      s0.actor_params, _np(ga))
    jax.tree.map(lambda a, w: np.testing.assert_allclose(a, w, rtol=1e-4, atol=1e-5),
                 s1.actor_params, a1)
    np.testing.assert_allclose(float(m["alpha"]), 0.3, rtol=1e-6)
    assert int(s1.step) == 1


def test_temperature_gradient_sign():
    # d/d log_alpha of -mean(log_alpha * (log pi + target)) is -mean(log pi + target).
    logp = jnp.array([0.5, -1.0, 2.0])
    g = jax.grad(sac.alpha_loss)(jnp.float32(0.2), logp, -2.0)
    np.testing.assert_allclose(float(g), -float(jnp.mean(logp - 2.0)), rtol=1e-6)
    assert float(g) > 0  # entropy (-log pi) above the target: alpha must shrink

    b = _batch(jax.random.PRNGKey(2), 8, 3, 2)
    key = jax.random.PRNGKey(3)
    moved = {}
    for target in (-20.0, 20.0):  # far below / above the policy's entropy
        s = _state(sac.SACConfig(hidden=(4,), alpha_lr=1e-2, target_entropy=target))
        s1, _ = _update(s, b, key)
        moved[target] = float(s1.log_alpha - s.log_alpha)
    # Adam's first step moves log_alpha by lr against the gradient's sign.
    np.testing.assert_allclose(moved[-20.0], -1e-2, rtol=1e-4)  # alpha shrinks
    np.testing.assert_allclose(moved[20.0], 1e-2, rtol=1e-4)  # alpha grows
    fixed = _state(sac.SACConfig(hidden=(4,), auto_alpha=False))
    s1, m = _update(fixed, b, key)
    assert float(s1.log_alpha) == float(fixed.log_alpha)
    # The default target entropy is -dim(A).
    assert float(sac.target_entropy(fixed)) == -2.0


def test_init_alpha_config_errors_and_registry():
    spec = registry.get("sac")
    assert (spec.table, spec.driver, spec.action_spaces, spec.schedule) == (
        "sac", "off-policy", ("continuous",), (100, 50))
    learner = spec.build({"hidden": [4], "init_alpha": 0.2}, Sizes(obs_size=3, action_size=1))
    assert learner.observe is None and learner.batch_size == 256 and learner.learning_starts == 0
    s = jax.jit(learner.init)(jax.random.PRNGKey(0))  # op by op: ~45 programs
    np.testing.assert_allclose(float(sac.alpha(s)), 0.2, rtol=1e-6)
    assert bool(jax.jit(learner.is_finite)(s))
    for bad, words in (({"tau": 0.0}, "tau"), ({"init_alpha": 0}, "init_alpha"),
                       ({"hidden": [8, -1]}, "hidden"), ({"auto_alpha": "yes"}, "auto_alpha"),
                       ({"target_entropy": "auto"}, "target_entropy"),
                       ({"learning_starts": 1.5}, "learning_starts")):
        with pytest.raises(ValueError, match=words):
            spec.build(bad, Sizes(obs_size=3, action_size=1))
    cfg = resolve_config({"env": "swimmer-circle", "learner": "sac", "sac": {"alpha_lr": 1e-3}})
    assert cfg.sac == {"alpha_lr": 1e-3}


@pytest.mark.slow
def test_learns_continuous_bandit_and_vmaps_over_seeds():
    """1-step bandit: r = -(a - target(s))^2, terminal. The greedy action must be target(s),
    and the temperature must fall as the policy narrows."""
    O, U, A = 2, 2, 1
    w = jnp.array([0.4, -0.2])
    cfg = sac.SACConfig(hidden=(32, 32), batch_size=64, actor_lr=3e-3, critic_lr=3e-3,
                        alpha_lr=3e-3)

    def target(obs_env, u):
        return obs_env @ w + 0.15 * (2 * u - 1)  # depends on the RM state too

    def inputs(obs_env, u):
        return jnp.concatenate([obs_env, jax.nn.one_hot(u, U)], -1)

    def train(key):
        k0, key = jax.random.split(key)
        state = sac.init(k0, cfg, O + U, A)

        def body(state, k):
            kb, ka, ku, kt = jax.random.split(k, 4)
            obs = jax.random.uniform(kb, (64, O), minval=-1, maxval=1)
            u = jax.random.randint(ku, (64,), 0, U)
            a = jax.random.uniform(ka, (64, A), minval=-1, maxval=1)
            r = -jnp.square(a[:, 0] - target(obs, u))
            x = inputs(obs, u)
            state, m = sac.update(state, Transition(x, a, r, x, jnp.ones((64,), bool)), kt)
            return state, m["alpha"]

        state, alphas = jax.lax.scan(body, state, jax.random.split(key, 1000))
        obs = jax.random.uniform(jax.random.PRNGKey(7), (256, O), minval=-1, maxval=1)
        u = jnp.arange(256) % U
        err = sac.act(state, inputs(obs, u), key, False)[:, 0] - target(obs, u)
        return jnp.sqrt(jnp.mean(jnp.square(err))), jnp.max(jnp.abs(err)), alphas[-1]

    rms, worst, alpha = jax.jit(jax.vmap(train))(jax.random.split(jax.random.PRNGKey(0), 2))
    # An untrained policy (a = 0) is off by 0.3 rms.
    assert float(jnp.max(rms)) < 0.06 and float(jnp.max(worst)) < 0.2, (rms, worst)
    assert float(jnp.max(alpha)) < 0.5, alpha


@pytest.mark.slow
def test_short_crm_run_on_swimmer():
    from rmjax.train.config import merge
    from rmjax.train.defaults import task_defaults
    from rmjax.train.run import train

    cfg = resolve_config(merge(task_defaults("swimmer-circle", "sac"), {
        "env": "swimmer-circle", "algo": "crm", "learner": "sac", "steps": 160,
        "steps_per_iteration": 20, "updates_per_iteration": 4, "eval_points": 2,
        "eval_episodes": 0, "replay_capacity": 1000,
        "sac": {"hidden": [16, 16], "batch_size": 8}}))
    result = train(cfg)
    assert [r["step"] for r in result.rows] == [80, 160]
    state = result.carry.learner.learner
    assert int(np.asarray(state.step).reshape(-1)[0]) == 32
    for leaf in jax.tree.leaves((state.actor_params, state.critic_params, state.log_alpha)):
        assert np.all(np.isfinite(np.asarray(leaf)))
