"""Running episode statistics kept inside the jitted carry (one set per seed).

:class:`EpisodeStats` (:func:`init_stats`, :func:`update_stats`) counts how episodes end
(``rm_goal_terminals``, ``rm_failure_terminals``, ``fall_offs``, ``env_terminations``), keeps
a window of recent episodes' returns and lengths, for a round robin each one's task (so a
window's reward per step splits per task and normalises by each task's optimum), and the
best reward per step per task for ``normalise = "best"``; :func:`summarize` gives the metric
row's values. What each counter counts: docs/architecture.md, "Module notes: stats".
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class EpisodeStats(NamedTuple):
    episode_return: jax.Array  # f32[num_envs]: running return of the current episodes
    episode_length: jax.Array  # i32[num_envs]
    episodes: jax.Array  # i32: episodes completed
    recent_returns: jax.Array  # f32[W]: ring of the last W completed episodes
    recent_lengths: jax.Array  # i32[W]
    recent_count: jax.Array  # i32: how many of the W slots are filled
    recent_next: jax.Array  # i32: next slot to write
    total_reward: jax.Array  # f32
    rm_goal_terminals: jax.Array  # i32: RM terminal through an edge paying >= 0
    rm_failure_terminals: jax.Array  # i32: RM terminal through an edge paying < 0
    fall_offs: jax.Array  # i32
    env_terminations: jax.Array  # i32: the environment's own ends (e.g. NaN physics)
    events: dict  # name -> f32 totals (e.g. laps)
    recent_tasks: jax.Array | None = None  # i32[W]: each recent episode's task (round robins)
    # f32[num_tasks]: the best reward per step of a completed episode, per task (-inf: none)
    best_per_step: jax.Array | None = None


def init_stats(num_envs: int, window: int, event_names: tuple[str, ...],
               num_tasks: int = 1) -> EpisodeStats:
    z = jnp.int32(0)
    return EpisodeStats(
        episode_return=jnp.zeros((num_envs,), jnp.float32),
        episode_length=jnp.zeros((num_envs,), jnp.int32),
        episodes=z, recent_returns=jnp.zeros((window,), jnp.float32),
        recent_lengths=jnp.zeros((window,), jnp.int32), recent_count=z, recent_next=z,
        total_reward=jnp.float32(0), rm_goal_terminals=z, rm_failure_terminals=z,
        fall_offs=z, env_terminations=z,
        events={k: jnp.float32(0) for k in event_names},
        recent_tasks=jnp.zeros((window,), jnp.int32) if num_tasks > 1 else None,
        best_per_step=jnp.full((num_tasks,), -jnp.inf, jnp.float32),
    )


def update_stats(stats: EpisodeStats, reward: jax.Array, ended: jax.Array,
                 transition: dict, task_index: jax.Array | None = None) -> EpisodeStats:
    """Fold one step of ``num_envs`` environments into the statistics (``reward``: the RM
    reward of the real transition, unshaped; ``task_index``: i32[num_envs], the task of each
    env's episode, needed for a round robin's statistics)."""
    ret = stats.episode_return + reward
    length = stats.episode_length + 1
    window = stats.recent_returns.shape[0]
    # Write finished episodes into the ring in env order (few envs end on the same step).
    order = jnp.cumsum(ended.astype(jnp.int32)) - 1
    slots = (stats.recent_next + order) % window
    slots = jnp.where(ended, slots, window)  # out of range -> dropped
    recent_returns = stats.recent_returns.at[slots].set(ret, mode="drop")
    recent_lengths = stats.recent_lengths.at[slots].set(length, mode="drop")
    recent_tasks = stats.recent_tasks
    if recent_tasks is not None:
        recent_tasks = recent_tasks.at[slots].set(task_index, mode="drop")
    n_ended = jnp.sum(ended.astype(jnp.int32))
    best = stats.best_per_step
    if best is not None:
        rate = jnp.where(ended, ret / length, -jnp.inf)
        task = task_index if recent_tasks is not None else jnp.zeros_like(length)
        best = best.at[task].max(rate)
    env_term = transition["env_terminated"]
    rm_terminal = transition["terminated"] & ~transition["fell_off"] & ~env_term
    failure = rm_terminal & (reward < 0)
    goal = rm_terminal & ~failure
    return EpisodeStats(
        episode_return=jnp.where(ended, 0.0, ret),
        episode_length=jnp.where(ended, 0, length),
        episodes=stats.episodes + n_ended,
        recent_returns=recent_returns,
        recent_lengths=recent_lengths,
        recent_count=jnp.minimum(stats.recent_count + n_ended, window),
        recent_next=(stats.recent_next + n_ended) % window,
        total_reward=stats.total_reward + jnp.sum(reward),
        rm_goal_terminals=stats.rm_goal_terminals + jnp.sum(goal.astype(jnp.int32)),
        rm_failure_terminals=stats.rm_failure_terminals + jnp.sum(failure.astype(jnp.int32)),
        fall_offs=stats.fall_offs + jnp.sum(transition["fell_off"].astype(jnp.int32)),
        env_terminations=stats.env_terminations + jnp.sum(env_term.astype(jnp.int32)),
        events={k: v + jnp.sum(transition["events"][k]) for k, v in stats.events.items()},
        recent_tasks=recent_tasks,
        best_per_step=best,
    )


def summarize(stats: EpisodeStats, num_tasks: int = 1) -> dict[str, jax.Array]:
    """Scalars per seed: mean return and reward per step over the recent window; for a round
    robin (``num_tasks > 1``) also ``reward_per_step_parts`` f32[num_tasks]: task t's
    episodes' sum of reward per step over the window's episode count (the parts add up to
    ``reward_per_step``; NaN before the first episode); ``best_reward_per_step``: the best
    reward per step of any completed episode so far (NaN: none yet), for a round robin per
    task too (``best_reward_per_step_parts`` f32[num_tasks])."""
    window = stats.recent_returns.shape[0]
    filled = jnp.arange(window) < stats.recent_count
    n = jnp.maximum(stats.recent_count, 1)
    ret_sum = jnp.sum(jnp.where(filled, stats.recent_returns, 0.0))
    # Each episode's reward per step, averaged over the window (how SPEC 2.1/2.3 and the
    # original code plot it; the office normaliser is the same per-episode mean).
    per_step = stats.recent_returns / jnp.maximum(stats.recent_lengths, 1)
    per_step_sum = jnp.sum(jnp.where(filled, per_step, 0.0))
    has = stats.recent_count > 0
    out = {
        "episodes": stats.episodes,
        "episode_return": jnp.where(has, ret_sum / n, jnp.nan),
        "reward_per_step": jnp.where(has, per_step_sum / n, jnp.nan),
        "rm_goal_terminals": stats.rm_goal_terminals,
        "rm_failure_terminals": stats.rm_failure_terminals,
        "fall_offs": stats.fall_offs,
        "env_terminations": stats.env_terminations,
    }
    out.update({k: v for k, v in stats.events.items()})
    if stats.recent_tasks is not None:
        shares = jnp.where(filled, per_step, 0.0)
        sums = jnp.zeros((num_tasks,), jnp.float32).at[stats.recent_tasks].add(shares)
        out["reward_per_step_parts"] = jnp.where(has, sums / n, jnp.nan)
    if stats.best_per_step is not None:
        best = stats.best_per_step
        seen = jnp.isfinite(best)
        out["best_reward_per_step"] = jnp.where(jnp.any(seen), jnp.max(best), jnp.nan)
        if stats.recent_tasks is not None:
            out["best_reward_per_step_parts"] = jnp.where(seen, best, jnp.nan)
    return out
