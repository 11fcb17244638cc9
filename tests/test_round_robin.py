"""Round robins (office: t1..t4 in turn) in the training loop: greedy evaluation covers every
task of the cycle, and both normalisations divide each episode by its own task's optimum
before averaging (the original code's export), not the mean by the cycle's rate."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rmjax.envs
from rmjax.train.config import merge, resolve_config
from rmjax.train.defaults import task_defaults
from rmjax.train.loop import eval_episode_count, make_train
from rmjax.envs.grid_oracle import reference_rates
from rmjax.train.run import normalized_metrics, seed_keys, train
from rmjax.train.stats import init_stats, summarize, update_stats


def office_rr_config(**values):
    return resolve_config(merge(task_defaults("office"), {"env": "office", "algo": "crm",
                                                          **values}))


@pytest.fixture(scope="module")
def rr_trainer():
    cfg = office_rr_config(seeds=1, steps=4000, eval_points=2)
    return cfg, make_train(cfg)


def test_reset_task_starts_the_chosen_task():
    env = rmjax.envs.make("office")
    key = jax.random.PRNGKey(3)
    for t in range(env.num_tasks):
        s = env.reset_task(key, t)
        u0 = int(env.rm.initial_states[t])
        assert int(s.info["rm_state"]) == u0 and int(s.info["task_index"]) == t
        assert int(s.info["transition"]["rm_state"]) == u0
        np.testing.assert_array_equal(s.obs, env.observe(s.info["obs_env"], jnp.int32(u0)))
    # The plain reset is task 0's, leaf for leaf.
    for a, b in zip(jax.tree.leaves(env.reset(key)), jax.tree.leaves(env.reset_task(key, 0))):
        np.testing.assert_array_equal(a, b)


def test_eval_episode_count_rounds_up_to_whole_cycles():
    assert [eval_episode_count(e, 4) for e in (0, 1, 4, 5, 8)] == [0, 4, 4, 8, 8]
    assert [eval_episode_count(e, 1) for e in (0, 1, 5)] == [0, 1, 5]


def test_greedy_evaluation_of_the_oracle_covers_every_task_and_scores_one(rr_trainer):
    """The optimal policy's greedy evaluation: one episode of each task (eval_episodes = 1
    becomes 4), each as long as its task's shortest episode, normalised to exactly 1 (it
    was 1.72 when every evaluation episode ran t1)."""
    cfg, trainer = rr_trainer
    assert cfg.eval_episodes == 1
    oracle_q = reference_oracle(trainer)
    carry = jax.vmap(trainer.init)(seed_keys(cfg))
    carry = carry._replace(learner=carry.learner.replace(
        q=jnp.asarray(oracle_q.reshape(1, -1, 4), jnp.float32)))
    evals = jax.device_get(jax.jit(jax.vmap(trainer.evaluate))(carry, seed_keys(cfg)))
    steps = np.array([15, 29, 29, 30])
    np.testing.assert_allclose(evals["eval_length"], [steps.mean()])
    np.testing.assert_allclose(evals["eval_reward_per_step_parts"][0], 1 / steps / 4, rtol=1e-6)
    row = {"reward_per_step": float("nan"),
           "eval_reward_per_step": float(evals["eval_reward_per_step"][0])}
    parts = {"eval_reward_per_step_parts": evals["eval_reward_per_step_parts"][0]}
    out = normalized_metrics(row, parts, reference_rates(trainer.env))
    assert out["normalized_eval_reward_per_step"] == pytest.approx(1.0, abs=1e-6)
    assert out["normalized_reward_per_step"] != out["normalized_reward_per_step"]  # NaN


def reference_oracle(trainer):
    from rmjax.envs.grid_oracle import grid_oracle_of

    return grid_oracle_of(trainer.env).q_values


def test_per_task_normalisation_of_a_hand_made_window():
    """Three finished episodes in a window of 8: t0 pays 1 in 10 steps, t1 pays 1 in 40, t0
    times out with 0. Per-episode normalisation by each task's epsilon optimum (0.05, 0.02):
    (0.1/0.05 + 0.025/0.02 + 0/0.05) / 3 = 13/12; the ratio of means would give
    (0.125/3) / 0.035 = 1.19."""
    stats = init_stats(2, 8, (), num_tasks=2)
    tr = {"env_terminated": jnp.zeros(2, bool), "terminated": jnp.zeros(2, bool),
          "fell_off": jnp.zeros(2, bool), "events": {}}
    tasks = jnp.array([0, 1], jnp.int32)
    update = jax.jit(update_stats)  # one program; op by op the 1,000 steps took ~5 s
    for t in range(1, 1001):  # env 0: 10 steps (reward 1), then 990 (0); env 1: 40 (1)
        reward = jnp.array([1.0 if t == 10 else 0.0, 1.0 if t == 40 else 0.0])
        ended = jnp.array([t in (10, 1000), t == 40])
        stats = update(stats, reward, ended, tr, tasks)
        if t == 40:
            tasks = jnp.array([0, 0], jnp.int32)  # env 1's next episode (never ends here)
    out = jax.device_get(summarize(stats, num_tasks=2))
    assert int(out["episodes"]) == 3
    np.testing.assert_array_equal(np.asarray(stats.recent_tasks)[:3], [0, 1, 0])
    # Episode lengths: 10, 40 and 990 (the second t0 episode ran steps 11..1000).
    per_step = np.array([1 / 10, 1 / 40, 0 / 990])
    assert float(out["reward_per_step"]) == pytest.approx(per_step.mean())
    np.testing.assert_allclose(out["reward_per_step_parts"],
                               [(per_step[0] + per_step[2]) / 3, per_step[1] / 3], rtol=1e-6)
    reference = {"epsilon_reward_per_step": 0.035, "optimal_reward_per_step": 0.1,
                 "task_epsilon_reward_per_step": [0.05, 0.02],
                 "task_optimal_reward_per_step": [0.1, 0.05]}
    row = {"reward_per_step": float(out["reward_per_step"]), "eval_reward_per_step": 0.0}
    norm = normalized_metrics(row, {"reward_per_step_parts": out["reward_per_step_parts"]},
                              reference)
    assert norm["normalized_reward_per_step"] == pytest.approx(13 / 12, rel=1e-6)
    # The best episode per task (t0: 1/10 beats 0/990; t1: 1/40) and overall.
    np.testing.assert_allclose(out["best_reward_per_step_parts"], [0.1, 0.025], rtol=1e-6)
    assert float(out["best_reward_per_step"]) == pytest.approx(0.1)
    # A single task (no parts) divides the mean, as before.
    assert normalized_metrics(row, {}, reference)["normalized_reward_per_step"] == (
        row["reward_per_step"] / 0.035)


def test_single_task_best_episode_survives_the_ring():
    """A window of 2: the best episode (reward 1 in 4 steps) leaves the ring, its rate stays
    the best; NaN before any episode ends."""
    stats = init_stats(1, 2, ())
    assert np.isnan(float(summarize(stats)["best_reward_per_step"]))
    assert "best_reward_per_step_parts" not in summarize(stats)
    tr = {"env_terminated": jnp.zeros(1, bool), "terminated": jnp.zeros(1, bool),
          "fell_off": jnp.zeros(1, bool), "events": {}}
    ends = {4: 1.0, 14: 1.0, 34: 0.0, 44: 0.5}  # lengths 4, 10, 20, 10
    for t in range(1, 45):
        stats = update_stats(stats, jnp.array([ends.get(t, 0.0)]), jnp.array([t in ends]), tr)
    out = jax.device_get(summarize(stats))
    assert float(out["reward_per_step"]) == pytest.approx((0.0 + 0.05) / 2)
    assert float(out["best_reward_per_step"]) == pytest.approx(0.25)


def test_training_normalises_each_recent_episode_by_its_task(rr_trainer):
    """A short round-robin run: the ring of recent episodes records the cycle's tasks in
    order (one env: t1, t2, t3, t4, t1, ...) and the row's normalised training reward is the
    mean over those episodes of reward/length over that task's epsilon optimum."""
    cfg, trainer = rr_trainer
    result = train(cfg, trainer=trainer)
    stats = jax.tree.map(lambda x: np.asarray(x[0]), result.carry.stats)
    n = int(stats.recent_count)
    assert int(stats.episodes) == n >= 4  # the window (400) is not full yet
    np.testing.assert_array_equal(stats.recent_tasks[:n], np.arange(n) % 4)
    eps = np.array(reference_rates(trainer.env)["task_epsilon_reward_per_step"])
    per_step = stats.recent_returns[:n] / stats.recent_lengths[:n]
    row = result.rows[-1]
    assert row["normalized_reward_per_step"] == pytest.approx(
        np.mean(per_step / eps[stats.recent_tasks[:n]]), rel=1e-5)
    assert not any(k.endswith("_parts") for k in row)


def test_rows_record_each_tasks_share_and_best_episode(rr_trainer):
    """The columns the report's normalise = "best" reads: each task's share of the window's
    mean reward per step (they add up to it) and the best reward per step of any of the
    task's episodes so far; here every episode is still in the ring (the window is not
    full), so the best is the ring's maximum per task."""
    cfg, trainer = rr_trainer
    result = train(cfg, trainer=trainer)
    stats = jax.tree.map(lambda x: np.asarray(x[0]), result.carry.stats)
    n = int(stats.recent_count)
    assert int(stats.episodes) == n
    per_step = stats.recent_returns[:n] / stats.recent_lengths[:n]
    tasks = stats.recent_tasks[:n]
    row = result.rows[-1]
    shares = [row[f"reward_per_step_share_t{t}"] for t in range(4)]
    assert sum(shares) == pytest.approx(row["reward_per_step"], rel=1e-5)
    for t in range(4):
        assert shares[t] == pytest.approx(per_step[tasks == t].sum() / n, rel=1e-5, abs=1e-9)
        assert row[f"best_reward_per_step_t{t}"] == pytest.approx(per_step[tasks == t].max())
    assert row["best_reward_per_step"] == pytest.approx(per_step.max())
    assert "reward_per_step_share_t4" not in row
