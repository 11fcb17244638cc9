"""Per-task defaults, the evaluation schedule and the episode statistics (no compilation)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.train.config import merge, parse_set_options, resolve_config
from rmjax.train.defaults import task_defaults
from rmjax.train.loop import make_schedule, make_train
from rmjax.train.stats import init_stats, summarize, update_stats


def config_for(env, **values):
    return resolve_config(merge(task_defaults(env), {"env": env, **values}))


@pytest.mark.parametrize("env", ["swimmer-circle", "cheetah-rm1", "cheetah-rm2"])
def test_ddpg_tasks_evaluate_every_10k_steps_on_5_greedy_episodes(env):
    cfg = config_for(env)
    assert cfg.eval_episodes == 5 and cfg.eval_points is None
    schedule = make_schedule(cfg, 100)
    assert schedule.steps_per_chunk == 10_000 and schedule.total_steps == 3_000_000
    # Many envs per iteration: chunks stay at most 10k steps (at least one iteration).
    assert make_schedule(config_for(env, num_envs=64), 100).steps_per_chunk == 6_400
    assert make_schedule(config_for(env, num_envs=256), 100).steps_per_chunk == 25_600
    # An explicit eval_points wins over the task's eval_every.
    assert make_schedule(config_for(env, eval_points=30), 100).steps_per_chunk == 100_000
    # A run shorter than eval_every is not rounded up to a whole eval_every chunk.
    short = make_schedule(config_for(env, steps=200), 100)
    assert short.total_steps == 200 and short.num_chunks == 1


def test_office_schedule_is_unchanged():
    cfg = config_for("office-t3")
    assert cfg.eval_points == 50 and cfg.eval_every is None and cfg.eval_episodes == 1
    assert make_schedule(cfg, 1).steps_per_chunk == 2_000
    assert make_schedule(config_for("office-t3", eval_points=None), 1).num_chunks == 20


def test_cheetah_uses_the_original_batch_and_no_normalisation():
    trainer = make_train(config_for("cheetah-rm1"))  # builds the MJX env, compiles nothing
    info = trainer.learner.info
    assert info["ddpg"]["batch_size"] == 100 and info["ddpg"]["normalize_obs"] is False
    assert info["ddpg"]["noise_type"] == "adaptive-param"
    U = trainer.env.num_rm_states
    assert info["replay"]["batch_size"] == U * 100  # CRM, the original scaling
    override = config_for("cheetah-rm2", **parse_set_options(["ddpg.batch_size=32"]))
    assert override.ddpg == {"noise": "adaptive-param_0.2", "batch_size": 32,
                             "normalize_obs": False}
    # The swimmer keeps Baselines' own defaults.
    assert config_for("swimmer-circle").ddpg == {"noise": "adaptive-param_0.2"}


def test_rm_terminals_split_into_goals_and_failures():
    # Five envs ending differently on one step: goal edge (+1), failure edge (-1000, e.g. the
    # swimmer's kill zone), fall-off, environment termination, and one still running.
    stats = init_stats(5, 4, ())
    terminated = jnp.array([True, True, True, True, False])
    transition = {"terminated": terminated,
                  "fell_off": jnp.array([False, False, True, False, False]),
                  "env_terminated": jnp.array([False, False, False, True, False]),
                  "events": {}}
    reward = jnp.array([1.0, -1000.0, 0.0, -1000.0, -1000.0])
    stats = update_stats(stats, reward, terminated, transition)
    out = {k: int(np.asarray(v)) for k, v in summarize(stats).items()
           if k in ("rm_goal_terminals", "rm_failure_terminals", "fall_offs",
                    "env_terminations", "episodes")}
    assert out == {"rm_goal_terminals": 1, "rm_failure_terminals": 1, "fall_offs": 1,
                   "env_terminations": 1, "episodes": 4}
    assert "rm_terminals" not in summarize(stats)
