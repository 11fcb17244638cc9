"""PPO (rmjax.agents.ppo) on the on-policy driver: GAE and the clipped losses by hand, the
clipped Gaussian's likelihood, config checks, CRM refused, end-to-end runs on the slider (2
seeds, continuous), a deterministic learning check on the line task (discrete), abstract-MDP
shaping, and the host loop (the toy corridor; a short Doom run with the engine installed)."""

from __future__ import annotations

import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.agents import ppo, registry
from rmjax.agents.base import Sizes, Transition
from rmjax.errors import UserError
from rmjax.train.config import merge, resolve_config
from rmjax.train.defaults import task_defaults

ROOT = pathlib.Path(__file__).resolve().parents[1]
SLIDER = f"{ROOT / 'tests' / 'data' / 'slider_task.py'}:make_task"
LINE = f"{ROOT / 'examples' / 'line_task.py'}:make_task"


def _config(env: str, **values):
    return resolve_config(merge(task_defaults(env, "ppo"),
                                {"env": env, "learner": "ppo", **values}))


# -- GAE and the losses by hand --------------------------------------------------------------
def test_gae_by_hand_with_a_termination_and_a_truncation():
    gamma, lam = 0.9, 0.8
    # env 0: t1 terminates (no bootstrap, the sum is cut), t2 is truncated (bootstraps from its
    # own next state's value 0.6, the sum is cut), t4 is the rollout's last step (bootstraps)
    r = [1.0, 0.0, 2.0, 1.0, 0.0]
    v = [0.5, 0.4, 0.3, 0.2, 0.7]
    v_next = [0.4, 9.0, 0.6, 0.7, 0.1]  # 9.0: a terminal step's next value, never used
    terminal = [False, True, False, False, False]
    ended = [False, True, True, False, False]
    # by hand: deltas 0.86, -0.4, 2.24, 1.43, -0.61; A4 = -0.61, A3 = 1.43 + 0.72 * A4, A2 =
    # 2.24 (cut), A1 = -0.4, A0 = 0.86 + 0.72 * A1
    want = [0.86 - 0.72 * 0.4, -0.4, 2.24, 1.43 - 0.72 * 0.61, -0.61]
    # env 1: no episode end, every step bootstraps from the next one
    r1, v1 = [0.5, -1.0, 0.0, 1.0, 2.0], [0.1, 0.2, 0.3, 0.4, 0.5]
    v1_next = v1[1:] + [0.6]
    want1, acc = [0.0] * 5, 0.0
    for t in reversed(range(5)):
        acc = r1[t] + gamma * v1_next[t] - v1[t] + gamma * lam * acc
        want1[t] = acc
    col = lambda a, b: jnp.asarray(np.stack([a, b], axis=1))  # noqa: E731  [K, N]
    adv, target = ppo.gae(col(r, r1), col(v, v1), col(v_next, v1_next),
                          col(terminal, [False] * 5), col(ended, [False] * 5), gamma, lam)
    np.testing.assert_allclose(np.asarray(adv)[:, 0], want, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(adv)[:, 1], want1, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(target), np.asarray(adv) + col(v, v1), atol=1e-6)


def test_clipped_surrogate_and_value_losses_by_hand():
    ratio = jnp.array([0.5, 1.0, 1.5, 1.5, 0.7])
    adv = jnp.array([1.0, 2.0, 1.0, -1.0, -2.0])
    # min(rho A, clip(rho) A): 0.5, 2, 1.2 (clipped), -1.5, -1.6 (clipped) -> mean 0.12
    np.testing.assert_allclose(ppo.clipped_surrogate_loss(ratio, adv, 0.2), -0.12, atol=1e-6)
    value, old, target = jnp.array([1.0, 0.0]), jnp.array([0.5, 0.5]), jnp.array([2.0, 0.0])
    # V_clip = 0.7, 0.3: max((V - R)^2, (V_clip - R)^2) = 1.69, 0.09
    np.testing.assert_allclose(ppo.value_loss_fn(value, old, target, 0.2), 0.5 * 0.89, atol=1e-6)
    np.testing.assert_allclose(ppo.value_loss_fn(value, old, target, 0.2, clip=False), 0.25,
                               atol=1e-6)



def test_dropped_steps_take_no_part_in_gae_or_the_losses():
    """A host env's dropped step (weight 0; it also ends its episode): zero TD error, so the
    step before keeps its one-step estimate; the losses are the means over the other rows."""
    gamma, lam = 0.9, 0.8
    r, v, v_next = [1.0, 0.5, 7.0, 0.2], [0.3, 0.1, 0.4, 0.2], [0.1, 0.4, 0.4, 0.6]
    ended = [False, False, True, False]  # step 2 is the dropped one (truncated)
    valid = [True, True, False, True]
    c = lambda a: jnp.asarray(a)[:, None]  # noqa: E731  [K, N = 1]
    adv, _ = ppo.gae(c(r), c(v), c(v_next), c([False] * 4), c(ended), gamma, lam, c(valid))
    d = [r[t] + gamma * v_next[t] - v[t] for t in range(4)]
    want = [d[0] + gamma * lam * d[1], d[1], 0.0, d[3]]
    np.testing.assert_allclose(np.asarray(adv)[:, 0], want, rtol=1e-6, atol=1e-6)
    ratio = jnp.array([0.5, 1.0, 9.0, 1.5])
    a = jnp.array([1.0, 2.0, 50.0, -1.0])
    mask = jnp.array(valid)
    keep = jnp.array([0, 1, 3])
    np.testing.assert_allclose(ppo.clipped_surrogate_loss(ratio, a, 0.2, mask),
                               ppo.clipped_surrogate_loss(ratio[keep], a[keep], 0.2), atol=1e-6)
    value, old, target = jnp.array([1.0, 0.0, 9.0, 2.0]), jnp.zeros(4), jnp.ones(4)
    np.testing.assert_allclose(ppo.value_loss_fn(value, old, target, 0.2, True, mask),
                               ppo.value_loss_fn(value[keep], old[keep], target[keep], 0.2),
                               atol=1e-6)

def test_clipped_gaussian_likelihood():
    mean, log_std = jnp.array([0.3, -0.5, 0.9]), jnp.log(jnp.array([0.5, 0.2, 2.0]))
    a = jnp.array([0.1, -1.0, 1.0])  # inside, at the lower bound, at the upper bound
    std = np.exp(np.asarray(log_std))
    cdf = lambda x: 0.5 * (1 + math.erf(x / math.sqrt(2)))  # noqa: E731
    want = (-0.5 * ((0.1 - 0.3) / std[0]) ** 2 - math.log(std[0]) - 0.5 * math.log(2 * math.pi)
            + math.log(cdf((-1.0 + 0.5) / std[1]))  # P(x <= -1)
            + math.log(1 - cdf((1.0 - 0.9) / std[2])))  # P(x >= 1)
    np.testing.assert_allclose(ppo.gaussian_log_prob(mean, log_std, a), want, rtol=1e-5)
    # far in the tails the bound's log-mass stays finite and its gradient too
    g = jax.grad(lambda m: ppo.gaussian_log_prob(m, jnp.zeros(1), jnp.ones(1)))(jnp.array([-30.]))
    assert np.isfinite(np.asarray(g)).all()


def test_update_on_a_tiny_rollout_moves_towards_the_better_action():
    """A 2-armed bandit, one state: action 1 pays 1, action 0 nothing. One update raises pi(1);
    the first minibatch sees ratio 1 (the old log-probabilities are the acting policy's)."""
    sizes = Sizes(obs_size=3, action_size=1, num_actions=2, num_envs=2)
    learner = registry.get("ppo").build({"hidden": [8], "lr": 1e-2, "normalize_obs": False,
                                         "normalize_reward": False, "anneal_lr": False,
                                         "epochs": 2, "minibatches": 2}, sizes)
    state = learner.init(jax.random.PRNGKey(0))
    K, N = 8, 2
    obs = jnp.broadcast_to(jnp.array([1.0, 0.0, 1.0]), (K, N, 3))
    action = jax.random.bernoulli(jax.random.PRNGKey(1), 0.5, (K, N)).astype(jnp.float32)
    rollout = Transition(obs=obs, action=action, reward=action, next_obs=obs,
                         terminal=jnp.ones((K, N), bool), ended=jnp.ones((K, N), bool))
    probs = lambda s: jax.nn.softmax(ppo.forward(s, s.params, obs[0, :1])[0])[0, 1]  # noqa: E731
    new, metrics = jax.jit(learner.update)(state, rollout, jax.random.PRNGKey(2))
    assert float(probs(new)) > float(probs(state)) + 0.01
    assert all(np.isfinite(float(v)) for v in metrics.values())
    assert float(new.steps) == K * N


def test_config_checks_and_spec():
    spec = registry.get("ppo")
    assert spec.driver == "on-policy" and set(spec.action_spaces) == {"continuous", "discrete"}
    assert spec.schedule == (2048, 1)
    for bad, key in (({"epochs": 0}, "epochs"), ({"clip_eps": 0}, "clip_eps"),
                     ({"hidden": []}, "hidden"), ({"gae_lambda": 2.0}, "gae_lambda"),
                     ({"torso": {"frame_shape": [8, 8, 1]}}, "normalize_obs")):
        with pytest.raises(ValueError, match=key):
            spec.build(bad, Sizes(obs_size=3, action_size=1))
    with pytest.raises(UserError, match="ppo.epoch"):
        _config(SLIDER, ppo={"epoch": 3})


# -- through the loop ---------------------------------------------------------------------------
def test_crm_is_refused_in_one_line():
    from rmjax.train.loop import make_train

    for algo in ("crm", "crm-rs"):
        with pytest.raises(UserError, match="CRM needs an off-policy learner") as exc:
            make_train(_config(LINE, algo=algo))
        assert "\n" not in str(exc.value)
    with pytest.raises(UserError, match="updates_per_iteration"):
        make_train(_config(LINE, algo="cpb", updates_per_iteration=4))


@pytest.mark.slow
def test_slider_end_to_end_with_two_seeds():
    from rmjax.train.run import train

    cfg = _config(SLIDER, algo="rs", seeds=2, steps=512, num_envs=4, steps_per_iteration=32,
                  eval_points=2, eval_episodes=2,
                  ppo={"hidden": [8, 8], "epochs": 2, "minibatches": 4})
    res = train(cfg)
    assert res.summary["complete"] if "complete" in res.summary else True
    assert {r["seed"] for r in res.rows} == {0, 1}
    assert [r["step"] for r in res.rows if r["seed"] == 0] == [256, 512]
    for r in res.learner_rows:
        assert {"policy_loss", "value_loss", "approx_kl", "entropy", "lr",
                "log_std_mean"} <= set(r)
        assert all(np.isfinite(v) for k, v in r.items() if isinstance(v, float))
    assert all(np.isfinite(r["eval_return"]) for r in res.rows)
    lstate = res.carry.learner
    assert np.asarray(lstate.steps).tolist() == [512.0, 512.0]
    # the two seeds learn different policies
    ls = np.asarray(lstate.params["log_std"])
    assert ls.shape == (2, 1) and np.isfinite(ls).all()
    assert not np.allclose(jax.tree.leaves(lstate.params["net"])[0][0],
                           jax.tree.leaves(lstate.params["net"])[0][1])


def test_ppo_learns_the_line_task():
    """Deterministic (fixed seed): the line task (right end, then left end: 9 steps at best,
    reward 1) from a near-uniform policy to the optimum within 4k steps."""
    from rmjax.train.run import train

    cfg = _config(LINE, algo="cpb", seeds=2, steps=4096, num_envs=4, steps_per_iteration=64,
                  eval_points=4, eval_episodes=4, stats_window=20,
                  ppo={"hidden": [16, 16], "epochs": 4, "minibatches": 4, "lr": 3e-3,
                       "normalize_obs": False, "anneal_lr": False})
    res = train(cfg)
    first = [r for r in res.rows if r["step"] == 1024]
    last = [r for r in res.rows if r["step"] == 4096]
    optimum = 1.0 / 9.0
    for f, l in zip(first, last):
        assert l["reward_per_step"] > 0.9 * optimum > f["reward_per_step"] + 0.01
        assert l["eval_return"] == 1.0


@pytest.mark.slow  # heavy compile; `make test-slow`
def test_abstract_mdp_shaping_with_ppo():
    from rmjax.train.run import train

    cfg = _config(LINE, algo="cpb", steps=512, num_envs=2, steps_per_iteration=32,
                  eval_points=1, eval_episodes=0, shaping="abstract-mdp",
                  abstract_mdp={"abstraction": "rm_state"},
                  ppo={"hidden": [8], "epochs": 1, "minibatches": 2})
    res = train(cfg)
    shaping = res.carry.learner.shaping
    assert float(np.asarray(shaping.counts).sum()) > 0  # the rollouts were counted
    assert np.isfinite(np.asarray(shaping.value)).all()
    assert all(np.isfinite(v) for k, v in res.learner_rows[-1].items() if isinstance(v, float))


@pytest.mark.slow  # heavy compile; `make test-slow`
def test_host_corridor_through_the_host_loop(tmp_path):
    from rmjax.train.host_loop import make_host_train, train_host

    values = merge(task_defaults("host-corridor", "ppo"),
                   {"env": "host-corridor", "learner": "ppo", "algo": "rs", "steps": 640,
                    "eval_points": 2, "num_envs": 4, "steps_per_iteration": 16,
                    "env_options": {"workers": 2, "length": 4, "max_steps": 12},
                    "ppo": {"hidden": [8], "epochs": 2, "minibatches": 2}})
    cfg = resolve_config(values)
    trainer = make_host_train(cfg)
    assert trainer.learner.name == "ppo" and trainer.schedule.steps_per_iteration == 16
    first = train_host(cfg, out_dir=str(tmp_path), trainer=trainer, stop_after_chunks=1)
    done = train_host(cfg, out_dir=str(tmp_path), trainer=trainer)  # resumes
    assert first.summary["chunks_done"] == 1 and done.summary["complete"]
    assert [r["step"] for r in done.rows] == [320, 640]
    assert done.rows[-1]["episodes"] > 0
    assert all(np.isfinite(v) for k, v in done.learner_rows[-1].items()
               if isinstance(v, float))


@pytest.mark.slow  # heavy compile; `make test-slow`
def test_short_doom_ppo_run():
    pytest.importorskip("vizdoom")
    from rmjax.train.host_loop import train_host

    values = merge(task_defaults("doom-basic", "ppo"),
                   {"env": "doom-basic", "learner": "ppo", "algo": "cpb", "steps": 32,
                    "eval_points": 1, "num_envs": 2, "steps_per_iteration": 16,
                    "env_options": {"workers": 2}})
    values["ppo"] = dict(values["ppo"], torso={**values["ppo"]["torso"], "dense": 32})
    cfg = resolve_config(values)
    res = train_host(cfg)
    assert res.summary["complete"] and res.rows[-1]["step"] == 32
    assert all(np.isfinite(v) for k, v in res.learner_rows[-1].items() if isinstance(v, float))


def test_experiment_file():
    from rmjax.sweep.experiment import load_experiment

    exp = load_experiment(ROOT / "experiments" / "ppo_swimmer.toml")
    assert [r.name for r in exp.runs] == ["swimmer-circle__cpb__ppo", "swimmer-circle__rs__ppo",
                                          "swimmer-circle__crm"]
    ppo_runs = [r.config for r in exp.runs if r.config.learner == "ppo"]
    assert len(ppo_runs) == 2 and all(c.steps_per_iteration == 2048 and c.seeds == 5
                                      for c in ppo_runs)
