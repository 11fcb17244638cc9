"""DDPG: hand-computed update, soft targets, normaliser, noise, and a probe task it must learn."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.agents import ddpg
from rmjax.experience import network_input, network_transition
from rmjax.experience.rows import Batch

# Jitted entry points: compiled once and kept in the persistent compilation cache.
_init = jax.jit(ddpg.init, static_argnums=(2, 3))
_adapt = jax.jit(ddpg.adapt_param_noise)
_act = jax.jit(ddpg.act, static_argnums=3)
_perturbed_actor = jax.jit(ddpg.perturbed_actor)
_init_perturbed = jax.jit(ddpg.init_perturbed_actors, static_argnums=2)


@jax.jit
def _row_policy(s, obs, params, i):
    """Row ``i``'s action from its own actor (``params`` stacked over rows), clipped."""
    row_actor = jax.tree.map(lambda x: x[i], params)
    return jnp.clip(ddpg.policy(s, obs[i][None], row_actor)[0], -1, 1)


def _batch(key, n, obs_env_size, num_rm_states, action_size, terminal=None):
    ks = jax.random.split(key, 6)
    return Batch(
        obs_env=jax.random.normal(ks[0], (n, obs_env_size)),
        rm_state=jax.random.randint(ks[1], (n,), 0, num_rm_states),
        action=jax.random.uniform(ks[2], (n, action_size), minval=-1, maxval=1),
        reward=jax.random.normal(ks[3], (n,)),
        next_obs_env=jax.random.normal(ks[4], (n, obs_env_size)),
        next_rm_state=jax.random.randint(ks[5], (n,), 0, num_rm_states),
        terminal=(jnp.arange(n) % 3 == 0) if terminal is None else terminal,
    )


# -- a hand implementation of the same maths, from the raw parameter arrays ----------------------
def _dense(p, x):
    return x @ p["kernel"] + p["bias"]


def _mlp(p, x):
    h = jax.nn.relu(_dense(p["hidden_0"], x))
    return _dense(p["output"], h)


def _hand_actor(params, x):
    return jnp.tanh(_mlp(params["params"]["mlp"], x))


def _hand_critic(params, x, a):
    return _mlp(params["params"]["mlp"], jnp.concatenate([x, a], -1))[..., 0]


def _norm(mean, var, x):
    return np.clip((x - mean) / np.sqrt(np.maximum(var, 1e-2)), -5, 5)


@jax.jit  # one program for both steps (op by op it compiled ~80 small ones)
def _hand_grads(p, x0, x1, a, r, terminal, gamma, l2):
    q1 = _hand_critic(p["tc"], x1, _hand_actor(p["ta"], x1))
    y = r + gamma * (1 - terminal) * q1

    def critic_loss(cp):
        q = _hand_critic(cp, x0, a)
        w = cp["params"]["mlp"]["hidden_0"]["kernel"]
        return jnp.mean((q - y) ** 2) + l2 * 0.5 * jnp.sum(w ** 2)

    def actor_loss(ap):
        return -jnp.mean(_hand_critic(p["c"], x0, _hand_actor(ap, x0)))

    lc, gc = jax.value_and_grad(critic_loss)(p["c"])
    return lc, gc, jax.grad(actor_loss)(p["a"])


def _hand_update(p, opt, batch, U, rms, hp, t):
    """One DDPG step written out: returns new (actor, critic, target actor, target critic),
    the Adam moments and the critic loss."""
    oh = lambda u: np.eye(U, dtype=np.float32)[np.asarray(u)]  # noqa: E731
    x0 = _norm(*rms, np.concatenate([np.asarray(batch.obs_env), oh(batch.rm_state)], -1))
    x1 = _norm(*rms, np.concatenate([np.asarray(batch.next_obs_env), oh(batch.next_rm_state)], -1))
    lc, gc, ga = _hand_grads(p, x0, x1, np.asarray(batch.action), np.asarray(batch.reward),
                             np.asarray(batch.terminal, np.float32), hp["gamma"], hp["l2"])
    out, new_opt = {}, {}
    for name, g, lr in (("c", gc, hp["clr"]), ("a", ga, hp["alr"])):
        m0, v0 = opt[name]
        m = jax.tree.map(lambda m_, g_: 0.9 * m_ + 0.1 * np.asarray(g_), m0, g)
        v = jax.tree.map(lambda v_, g_: 0.999 * v_ + 0.001 * np.asarray(g_) ** 2, v0, g)
        out[name] = jax.tree.map(
            lambda p_, m_, v_: np.asarray(p_) - lr * (m_ / (1 - 0.9 ** t)) /
            (np.sqrt(v_ / (1 - 0.999 ** t)) + 1e-8), p[name], m, v)
        new_opt[name] = (m, v)
    tau = hp["tau"]
    out["ta"] = jax.tree.map(lambda t_, o: (1 - tau) * np.asarray(t_) + tau * o, p["ta"], out["a"])
    out["tc"] = jax.tree.map(lambda t_, o: (1 - tau) * np.asarray(t_) + tau * o, p["tc"], out["c"])
    return out, new_opt, float(lc)


def test_update_matches_hand_computation():
    U, O, A = 2, 2, 1
    cfg = ddpg.DDPGConfig(hidden=(3,), actor_lr=1e-2, critic_lr=3e-2, tau=0.1, gamma=0.9,
                          critic_l2=0.05)
    state = _init(jax.random.PRNGKey(0), cfg, O + U, A)
    # Give the targets different values from the online nets, and non-trivial obs statistics.
    state = state.replace(
        target_actor_params=jax.tree.map(lambda x: x + 0.1, state.target_actor_params),
        target_critic_params=jax.tree.map(lambda x: x * 1.3 - 0.05, state.target_critic_params))
    state = ddpg.update_obs_normaliser(state, 2.0 * jax.random.normal(jax.random.PRNGKey(9),
                                                                      (50, O + U)) + 0.5)
    rms = (np.asarray(state.obs_rms.mean), np.asarray(state.obs_rms.var))
    hp = dict(gamma=0.9, l2=0.05, clr=3e-2, alr=1e-2, tau=0.1)
    p = {"a": state.actor_params, "c": state.critic_params, "ta": state.target_actor_params,
         "tc": state.target_critic_params}
    zeros = lambda tree: (jax.tree.map(np.zeros_like, tree),) * 2  # noqa: E731
    opt = {"a": zeros(p["a"]), "c": zeros(p["c"])}
    step = jax.jit(lambda s, b, k: ddpg.update(s, network_transition(b, U), k))
    for t in (1, 2):  # two steps: Adam's first step alone is sign-like
        batch = _batch(jax.random.PRNGKey(t), 8, O, U, A)
        state, metrics = step(state, batch, jax.random.PRNGKey(0))
        p, opt, loss = _hand_update(p, opt, batch, U, rms, hp, t)
        np.testing.assert_allclose(float(metrics["critic_loss"]), loss, rtol=1e-5)
        for mine, hand in ((state.actor_params, p["a"]), (state.critic_params, p["c"]),
                           (state.target_actor_params, p["ta"]),
                           (state.target_critic_params, p["tc"])):
            jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=2e-5, atol=2e-6),
                         mine, hand)
    assert int(state.step) == 2


def test_soft_update_and_l2_selection():
    t = {"w": jnp.array([1.0, 2.0])}
    o = {"w": jnp.array([3.0, -2.0])}
    np.testing.assert_allclose(ddpg.soft_update(t, o, 0.25)["w"], [1.5, 1.0])
    cfg = ddpg.DDPGConfig(hidden=(4, 4), layer_norm=True)
    s = _init(jax.random.PRNGKey(0), cfg, 3, 1)
    mlp = s.critic_params["params"]["mlp"]
    want = 0.5 * 0.3 * sum(float(jnp.sum(mlp[f"hidden_{i}"]["kernel"] ** 2)) for i in (0, 1))
    np.testing.assert_allclose(float(ddpg.critic_l2_penalty(s.critic_params, 0.3)), want,
                               rtol=1e-6)


def test_target_bootstraps_unless_terminal():
    cfg = ddpg.DDPGConfig(hidden=(4,), gamma=0.5, reward_scale=2.0, normalize_obs=False)
    s = _init(jax.random.PRNGKey(0), cfg, 3, 1)
    s = s.replace(target_critic_params=jax.tree.map(lambda x: x + 1.0, s.target_critic_params))
    x1 = jnp.ones((2, 3))
    q1 = ddpg.q_value(s, x1, ddpg.policy(s, x1, s.target_actor_params), s.target_critic_params)
    y = ddpg.td_target(s, jnp.array([1.0, 1.0]), x1, jnp.array([False, True]))
    np.testing.assert_allclose(y, [2.0 + 0.5 * q1[0], 2.0], rtol=1e-6)
    clipped = ddpg.td_target(s.replace(config=s.config.replace(clip_returns=True, return_max=0.5)),
                             jnp.array([1.0, 1.0]), x1, jnp.array([False, True]))
    np.testing.assert_allclose(clipped, [0.5, 0.5])


def test_obs_normaliser_matches_baselines_sums():
    s = _init(jax.random.PRNGKey(0), ddpg.DDPGConfig(hidden=(2,)), 3, 1)
    xs = [np.random.default_rng(i).normal(i, 1 + i, (20, 3)).astype(np.float32) for i in range(3)]
    for x in xs:
        s = ddpg.update_obs_normaliser(s, jnp.asarray(x))
    allx = np.concatenate(xs)
    count = len(allx) + 1e-2  # Baselines: sum = 0, sumsq = count = 1e-2 initially
    mean = allx.sum(0) / count
    var = (np.square(allx).sum(0) + 1e-2) / count - mean ** 2
    np.testing.assert_allclose(s.obs_rms.mean, mean, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(s.obs_rms.var, var, rtol=1e-4)
    z = ddpg.normalize_obs(s, jnp.asarray(allx * 100))
    assert float(jnp.max(jnp.abs(z))) <= 5.0


def test_unnormalised_inputs_are_clipped_as_baselines_observation_range():
    # Baselines clips the network input to observation_range (-5, 5) with or without the
    # normaliser; the half-cheetah's root x runs to 10, so this changes what the cheetah sees.
    s = _init(jax.random.PRNGKey(0), ddpg.DDPGConfig(hidden=(4,), normalize_obs=False), 3, 2)
    big = jnp.array([[9.0, -7.5, 0.3], [4.9, 100.0, -5.2]])
    clipped = jnp.array([[5.0, -5.0, 0.3], [4.9, 5.0, -5.0]])
    np.testing.assert_array_equal(ddpg.network_input(s, big), clipped)
    np.testing.assert_array_equal(ddpg.policy(s, big), ddpg.policy(s, clipped))
    a = jnp.array([[0.5, -0.5], [0.1, 0.2]])
    np.testing.assert_array_equal(ddpg.q_value(s, big, a), ddpg.q_value(s, clipped, a))
    assert not np.allclose(ddpg.policy(s, big), ddpg.policy(s, big / 20))  # inputs matter


def test_act_noise_and_clipping():
    obs = jnp.zeros((1000, 3))
    s = _init(jax.random.PRNGKey(0), ddpg.DDPGConfig(hidden=(4,), noise_stddev=0.5), 3, 2)
    greedy = ddpg.act(s, obs, jax.random.PRNGKey(1), False)
    np.testing.assert_allclose(greedy, ddpg.policy(s, obs))
    noisy = ddpg.act(s, obs, jax.random.PRNGKey(1), True)
    assert float(jnp.max(jnp.abs(noisy))) <= 1.0
    np.testing.assert_allclose(float(jnp.std(noisy - greedy)), 0.5, rtol=0.1)
    traced = jax.jit(ddpg.act)(s, obs, jax.random.PRNGKey(1), jnp.bool_(False))
    np.testing.assert_allclose(traced, greedy, rtol=1e-6)


def test_param_noise_adapts_in_right_direction_and_skips_layer_norm():
    cfg = ddpg.DDPGConfig.from_noise_string("adaptive-param_0.2", hidden=(16, 16),
                                            layer_norm=True)
    assert cfg.noise_type == "adaptive-param" and cfg.param_noise_desired_stddev == 0.2
    s = _init(jax.random.PRNGKey(0), cfg, 4, 2)
    obs = jax.random.normal(jax.random.PRNGKey(1), (64, 4))
    big = s.replace(param_noise_stddev=jnp.float32(5.0))
    big, dist = _adapt(big, obs, jax.random.PRNGKey(2))
    assert float(dist) > 0.2
    np.testing.assert_allclose(float(big.param_noise_stddev), 5.0 / 1.01, rtol=1e-6)
    small = s.replace(param_noise_stddev=jnp.float32(1e-4))
    small, dist = _adapt(small, obs, jax.random.PRNGKey(2))
    assert float(dist) < 0.2
    np.testing.assert_allclose(float(small.param_noise_stddev), 1e-4 * 1.01, rtol=1e-6)
    # A perturbed actor differs from the actor everywhere but in the layer norms.
    perturbed = _perturbed_actor(s, jax.random.PRNGKey(4))
    p, q = s.actor_params["params"]["mlp"], perturbed["params"]["mlp"]
    assert not np.allclose(p["hidden_0"]["kernel"], q["hidden_0"]["kernel"])
    assert not np.allclose(p["output"]["bias"], q["output"]["bias"])
    np.testing.assert_array_equal(p["layer_norm_0"]["scale"], q["layer_norm_0"]["scale"])
    # Exploring acts with each row's own perturbed actor.
    actors = _init_perturbed(s, jax.random.PRNGKey(6), 4)
    explored = _act(s, obs[:4], jax.random.PRNGKey(3), True, actors)
    for i in (0, 3):
        np.testing.assert_allclose(explored[i], _row_policy(s, obs, actors.params, i),
                                   rtol=1e-5, atol=1e-6)
    assert not np.allclose(explored[0], explored[3])
    with pytest.raises(ValueError, match="perturbed"):
        _act(s, obs, jax.random.PRNGKey(3), True)
    # Repeated adaptation converges near the desired distance.
    s = s.replace(param_noise_stddev=jnp.float32(1.0))
    s, dists = jax.lax.scan(lambda s, k: ddpg.adapt_param_noise(s, obs, k), s,
                            jax.random.split(jax.random.PRNGKey(5), 400))
    assert 0.1 < float(jnp.mean(dists[-100:])) < 0.3


def test_redraw_replaces_only_the_ended_envs_actors():
    cfg = ddpg.DDPGConfig.from_noise_string("adaptive-param_0.2", hidden=(4,))
    s = _init(jax.random.PRNGKey(0), cfg, 3, 1)
    actors = ddpg.init_perturbed_actors(s, jax.random.PRNGKey(1), 3)
    kernel = lambda a: np.asarray(a.params["params"]["mlp"]["hidden_0"]["kernel"])  # noqa
    redraw = jax.jit(ddpg.redraw_perturbed_actors)
    same = redraw(s, actors, jnp.array([False, False, False]))
    np.testing.assert_array_equal(kernel(same), kernel(actors))
    np.testing.assert_array_equal(same.key, actors.key)  # no draw, no key consumed
    new = redraw(s, actors, jnp.array([True, False, True]))
    changed = [not np.allclose(kernel(new)[i], kernel(actors)[i]) for i in range(3)]
    assert changed == [True, False, True]
    # Draws are of the current actor with the current stddev (batched over seeds too).
    big = s.replace(param_noise_stddev=jnp.float32(10.0))
    new = redraw(big, actors, jnp.array([True, False, False]))
    base = np.asarray(s.actor_params["params"]["mlp"]["hidden_0"]["kernel"])
    np.testing.assert_allclose(np.std(kernel(new)[0] - base), 10.0, rtol=0.6)
    both = jax.jit(jax.vmap(ddpg.redraw_perturbed_actors, in_axes=(None, 0, 0)))(
        s, jax.tree.map(lambda x: jnp.stack([x, x]), actors),
        jnp.array([[False, False, False], [False, True, False]]))
    np.testing.assert_array_equal(kernel(both)[0], kernel(actors))
    assert not np.allclose(kernel(both)[1][1], kernel(actors)[1])


def test_obs_normaliser_mask_ignores_rows():
    s = _init(jax.random.PRNGKey(0), ddpg.DDPGConfig(hidden=(2,)), 3, 1)
    x = np.random.default_rng(0).normal(2.0, 3.0, (40, 3)).astype(np.float32)
    keep = np.arange(40) % 3 != 0
    masked = ddpg.update_obs_normaliser(s, jnp.asarray(x), jnp.asarray(keep))
    kept = ddpg.update_obs_normaliser(s, jnp.asarray(x[keep]))
    for a, b in zip(masked.obs_rms, kept.obs_rms):
        np.testing.assert_allclose(a, b, rtol=1e-5)
    none = ddpg.update_obs_normaliser(s, jnp.asarray(x), jnp.zeros(40, bool))
    for a, b in zip(none.obs_rms, s.obs_rms):
        np.testing.assert_allclose(a, b)


def test_noise_string_and_bad_values():
    assert ddpg.DDPGConfig.from_noise_string("normal_0.3").noise_stddev == 0.3
    assert ddpg.DDPGConfig.from_noise_string("none").noise_type == "none"
    with pytest.raises(ValueError):
        ddpg.DDPGConfig.from_noise_string("ou_0.2")
    with pytest.raises(ValueError):
        ddpg.DDPGConfig(noise_type="gaussian")


def test_learns_continuous_bandit_and_vmaps_over_seeds():
    """1-step bandit: r = -(a - target(s))^2, terminal. The actor must output target(s)."""
    O, U, A = 2, 2, 1
    w = jnp.array([0.5, -0.3])
    cfg = ddpg.DDPGConfig(hidden=(32, 32), actor_lr=1e-3, critic_lr=1e-3, critic_l2=0.0,
                          normalize_obs=False)

    def target(obs_env, u):
        return obs_env @ w + 0.2 * (2 * u - 1)  # depends on the RM state too

    def train(key):
        k0, key = jax.random.split(key)
        state = ddpg.init(k0, cfg, O + U, A)

        def body(state, k):
            kb, ka, ku = jax.random.split(k, 3)
            obs = jax.random.uniform(kb, (64, O), minval=-1, maxval=1)
            u = jax.random.randint(ku, (64,), 0, U)
            a = jax.random.uniform(ka, (64, A), minval=-1, maxval=1)
            r = -jnp.square(a[:, 0] - target(obs, u))
            b = Batch(obs, u, a, r, obs, u, jnp.ones((64,), bool))
            state, m = ddpg.update(state, network_transition(b, U), k)
            return state, m["critic_loss"]

        state, _ = jax.lax.scan(body, state, jax.random.split(key, 2000))
        obs = jax.random.uniform(jax.random.PRNGKey(7), (256, O), minval=-1, maxval=1)
        u = jnp.arange(256) % U
        err = ddpg.act(state, network_input(u, obs, U), key, False)[:, 0] - target(obs, u)
        return jnp.sqrt(jnp.mean(jnp.square(err))), jnp.max(jnp.abs(err))

    rms, worst = jax.jit(jax.vmap(train))(jax.random.split(jax.random.PRNGKey(0), 2))
    assert float(jnp.max(rms)) < 0.05 and float(jnp.max(worst)) < 0.15, (rms, worst)
