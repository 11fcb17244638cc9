"""The training loop of host tasks (:mod:`rmjax.hostenv`: ViZDoom): environments in a worker
pool, the reward machine, the learner and its replay in jitted JAX.

One iteration is the jitted loop's (:mod:`rmjax.train.loop`) with the environment step on the
host: ``act`` (jitted) picks the actions, the :class:`HostEnvPool` steps the environments,
``post`` (jitted, :meth:`HostProduct.step`) steps the RM and records the step, ended episodes
are reset in the pool; then ``learn`` (jitted) stores the steps and runs the driver's
updates. Chunks, metric rows, diagnostics and checkpoints are as :func:`rmjax.train.run.train`;
environment states are not checkpointed, so a resumed run starts new episodes. One seed per
run; no greedy evaluation. The steps in order and what resuming keeps: docs/host_envs.md, "How
the training loop differs from the JAX-env loop" and "Module notes: host_loop".
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rmjax.errors import UserError
from rmjax.store import checkpoint
from rmjax.train.config import TrainConfig
from rmjax.train.drivers import LearnerAdapter, chunk_diagnostics, make_learner
from rmjax.train.loop import Schedule, make_schedule
from rmjax.train.run import (TrainingDiverged, TrainResult, _rows_for_chunk,
                             learner_rows_for_chunk, summarize_rows)
from rmjax.train.stats import EpisodeStats, init_stats, summarize, update_stats

HOST_COUNTERS = ("worker_restarts", "dropped_episodes", "interrupted_episodes")


class HostCarry(NamedTuple):
    """What a host-task checkpoint holds (the environments live in the pool)."""

    learner: Any
    key: jax.Array
    stats: EpisodeStats
    actor_state: Any


@dataclasses.dataclass
class HostTrainer:
    config: TrainConfig
    task: Any  # HostTask
    product: Any  # HostProduct
    learner: LearnerAdapter
    schedule: Schedule
    init: Callable
    act: Callable
    post: Callable
    learn: Callable
    summary: Callable
    diagnostics: Callable  # (stacked iteration metrics, learner, actor state) -> dict

    def make_pool(self, episode_counts=None):
        from rmjax.hostenv.pool import HostEnvPool

        t, pool = self.task, self.task.pool
        return HostEnvPool(t.env_fn, t.labeller, self.config.num_envs, obs_shape=t.obs_shape,
                           obs_dtype=t.obs_dtype, num_workers=pool.get("workers"),
                           seed=self.config.seed, episode_counts=episode_counts,
                           step_timeout_s=float(pool.get("step_timeout_s", 60.0)))


def make_host_train(config: TrainConfig) -> HostTrainer:
    """The jitted pieces of a host-task run (see the module doc)."""
    import rmjax.envs
    from rmjax.hostenv.task import HostProduct, HostTask

    if config.seeds != 1:
        raise UserError(f"seeds: host tasks ({config.env}) train one seed per run (a pool of "
                        f"environments per seed); got {config.seeds}: run the seeds as "
                        "separate runs (e.g. a sweep over seed)")
    task = rmjax.envs.make_task(config.env, **config.env_options)
    if not isinstance(task, HostTask):
        raise UserError(f"environment '{config.env}' is not a host task")
    product = HostProduct(task)
    adapter = make_learner(config, product)
    K = config.steps_per_iteration or adapter.steps_per_iteration
    schedule = make_schedule(config, K)
    N = config.num_envs

    @jax.jit  # fresh buffers (learn donates them; an unjitted init may return constants)
    def init(key):
        k_learn, k_run = jax.random.split(key)
        k_learn, k_actor = jax.random.split(k_learn)
        lstate = adapter.init(k_learn)
        return HostCarry(lstate, k_run, init_stats(N, config.stats_window,
                                                   product.event_names()),
                         adapter.init_actor_state(lstate, k_actor, N))

    @jax.jit
    def act(lstate, actor_state, key, obs, rm_state):
        key, k = jax.random.split(key)
        action, actor_state = adapter.act(lstate, obs, rm_state, actor_state, k, True)
        return action, actor_state, key

    @jax.jit
    def post(hs, stats, lstate, actor_state, obs, next_obs, props, features, terminated,
             truncated, dropped, events):
        hs, tr, crm, reward, ended = product.step(hs, obs, next_obs, props, features,
                                                  terminated, truncated, dropped, events)
        stats = update_stats(stats, reward, ended & ~dropped, tr)
        stats = stats._replace(  # a dropped episode is not a finished one
            episode_return=jnp.where(dropped, 0.0, stats.episode_return),
            episode_length=jnp.where(dropped, 0, stats.episode_length))
        actor_state = adapter.end_episodes(lstate, actor_state, ended)
        return hs, stats, actor_state, tr, crm, reward, ended

    def _learn(lstate, actor_state, records, key, updates=None):
        key, k = jax.random.split(key)
        steps = jax.tree.map(lambda *xs: jnp.stack(xs), *records)  # [K, N, ...]
        if adapter.learn_acting is not None:  # hierarchical (HRM): it updates the actor state
            lstate, actor_state, metrics = adapter.learn_step(lstate, actor_state, steps, k)
            return lstate, actor_state, metrics, key
        gate = {} if updates is None else {"updates": updates}
        lstate, metrics = adapter.learn(lstate, steps, k, **gate)
        return lstate, actor_state, metrics, key

    # ``updates`` (static): whether the replay holds ``learning_starts`` steps, counted here on
    # the host, so that the program has no cond around the update (see drivers.make_off_policy)
    learn = jax.jit(_learn, donate_argnums=0, static_argnames="updates")

    @jax.jit
    def summary(carry: HostCarry):
        out = summarize(carry.stats)
        out["learner_finite"] = adapter.is_finite(carry.learner)
        return out

    @jax.jit
    def diagnostics(metrics, lstate, actor_state):
        return chunk_diagnostics(metrics, adapter.diagnostics(lstate, actor_state))

    return HostTrainer(config, task, product, adapter, schedule, init, act, post, learn,
                       summary, diagnostics)


def _restart_episodes(stats: EpisodeStats) -> EpisodeStats:
    return stats._replace(episode_return=jnp.zeros_like(stats.episode_return),
                          episode_length=jnp.zeros_like(stats.episode_length))


def train_host(config: TrainConfig, *, out_dir: str | None = None,
               progress_fn: Callable[[dict], None] | None = None,
               trainer: HostTrainer | None = None,
               stop_after_chunks: int | None = None,
               on_pool: Callable[[Any], None] | None = None) -> TrainResult:
    """Train a host task (see the module doc); the arguments as :func:`rmjax.train.run.train`.
    ``on_pool(pool)`` is called once the pool runs (tests kill its workers)."""
    trainer = trainer or make_host_train(config)
    schedule, product = trainer.schedule, trainer.product
    K, N = schedule.steps_per_iteration, config.num_envs
    key0 = jax.random.PRNGKey(config.seed)
    resuming = out_dir is not None and checkpoint.exists(out_dir)
    carry = jax.eval_shape(trainer.init, key0) if resuming else trainer.init(key0)
    rows: list[dict] = []
    learner_rows: list[dict] = []
    start_chunk, elapsed_before = 0, 0.0
    counters = {k: 0 for k in HOST_COUNTERS}
    episode_counts = None
    if resuming:
        carry, progress = checkpoint.restore(out_dir, carry)
        carry = jax.tree.map(jnp.asarray, carry)
        rows, start_chunk = progress["rows"], progress["chunks_done"]
        learner_rows = progress.get("learner_rows", [])
        elapsed_before = progress.get("wall_time_s", 0.0)
        host = progress.get("host", {})
        counters.update({k: host.get(k, 0) for k in HOST_COUNTERS})
        if start_chunk < schedule.num_chunks:
            # The episodes running at the checkpoint are lost with their games: start anew.
            counters["interrupted_episodes"] += N
            episode_counts = [e + 1 for e in host.get("episodes", [0] * N)]
            carry = carry._replace(stats=_restart_episodes(carry.stats))

    chunks_this_call = 0
    pool = None
    try:
        if start_chunk < schedule.num_chunks and (stop_after_chunks is None
                                                  or stop_after_chunks > 0):
            pool = trainer.make_pool(episode_counts)
            if on_pool is not None:
                on_pool(pool)
        base = dict(counters)
        obs = pool.obs if pool is not None else None
        hs = product.init_state(N)
        lstate, key, stats, actor_state = carry
        # steps in the replay so far, as the learner counts them (OffPolicyState.steps)
        stored = (int(jax.device_get(lstate.steps)) if trainer.learner.learning_starts else 0)
        t0 = time.perf_counter()
        for c in range(start_chunk, schedule.num_chunks):
            if stop_after_chunks is not None and chunks_this_call >= stop_after_chunks:
                break
            t_chunk = time.perf_counter()
            learn_metrics = []
            for _ in range(schedule.iterations_per_chunk):
                records = []
                for _ in range(K):
                    action, actor_state, key = trainer.act(lstate, actor_state, key, obs,
                                                           hs.rm_state)
                    res = pool.step(np.asarray(action))
                    hs, stats, actor_state, tr, crm, reward, ended = trainer.post(
                        hs, stats, lstate, actor_state, obs, res.obs, res.props,
                        res.features, res.terminated, res.truncated, res.dropped, res.events)
                    records.append({"transition": tr, "crm": crm, "action": action,
                                    "reward": reward})
                    reset = np.asarray(ended) & ~res.dropped
                    obs = res.obs
                    if reset.any():
                        fresh = pool.reset(reset)
                        obs = np.where(reset.reshape((N,) + (1,) * (obs.ndim - 1)), fresh, obs)
                gate = {}
                if trainer.learner.learning_starts:
                    stored += K * N
                    gate["updates"] = stored >= trainer.learner.learning_starts
                lstate, actor_state, metrics, key = trainer.learn(lstate, actor_state,
                                                                  tuple(records), key, **gate)
                learn_metrics.append(metrics)
            carry = HostCarry(lstate, key, stats, actor_state)
            summary = jax.device_get(trainer.summary(carry))
            chunk_s = time.perf_counter() - t_chunk
            if not bool(summary.pop("learner_finite")):
                kept = (f"the last good checkpoint in {out_dir} was kept"
                        if out_dir is not None and checkpoint.exists(out_dir)
                        else "no checkpoint had been written yet")
                raise TrainingDiverged(
                    f"training diverged: NaN/inf in the learner parameters of seed "
                    f"{config.seed} during chunk {c + 1}/{schedule.num_chunks}; {kept}")
            counters.update({k: base[k] + v for k, v in pool.counters().items()})
            steps = (c + 1) * schedule.steps_per_chunk
            elapsed = elapsed_before + time.perf_counter() - t0
            batched = {k: np.asarray(v)[None] for k, v in summary.items()}
            evals = {k: np.full(1, np.nan) for k in
                     ("eval_return", "eval_reward_per_step", "eval_length")}
            new_rows = _rows_for_chunk(config, steps, batched, evals, elapsed, None)
            for row in new_rows:
                row.update(counters)
                row["env_steps_per_s"] = schedule.steps_per_chunk / max(chunk_s, 1e-9)
            rows.extend(new_rows)
            stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *learn_metrics)
            diag = trainer.diagnostics(stacked, lstate, actor_state)
            new_learner_rows = learner_rows_for_chunk(
                config, steps, {k: np.asarray(v)[None] for k, v in diag.items()})
            learner_rows.extend(new_learner_rows)
            chunks_this_call += 1
            if out_dir is not None:
                checkpoint.save(out_dir, carry, {
                    "rows": rows, "chunks_done": c + 1, "wall_time_s": elapsed,
                    "host": {**counters, "episodes": list(pool.episodes)},
                    "learner_rows": learner_rows})
            if progress_fn is not None:
                progress_fn({"rows_so_far": rows, "config": config, "chunk": c + 1,
                             "num_chunks": schedule.num_chunks, "step": steps,
                             "total_steps": schedule.total_steps, "elapsed_s": elapsed,
                             "rows": new_rows, "learner_rows_so_far": learner_rows,
                             "learner_rows": new_learner_rows})
        carry = HostCarry(lstate, key, stats, actor_state)
    finally:
        if pool is not None:
            pool.close()
    summary = summarize_rows(rows, config)
    summary["chunks_done"] = start_chunk + chunks_this_call
    summary["num_chunks"] = schedule.num_chunks
    summary["complete"] = summary["chunks_done"] == schedule.num_chunks
    summary.update(counters)
    return TrainResult(config, rows, summary, carry, start_chunk, learner_rows)
