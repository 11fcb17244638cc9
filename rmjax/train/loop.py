"""The training run: one jitted chunk built from ``lax.scan``, vmapped over seeds.

One *iteration* collects ``steps_per_iteration`` steps from each of ``num_envs``
environments, then lets the learner learn from them (replay add + gradient steps for DDPG,
direct updates for tabular Q-learning). A *chunk* scans a fixed number of iterations; it is
jitted once and vmapped over seeds, with the seed axis sharded over the available devices.
The carry holds everything (learner, replay, environment states, RNG, episode statistics),
so a run resumed from a checkpoint continues bit-identically. A chunk also returns the
learner's diagnostics over it (:func:`rmjax.train.drivers.chunk_diagnostics`: the mean of the
update metrics over its iterations and state values such as epsilon at its end).

The host side (:mod:`rmjax.train.run`) calls the chunk repeatedly, evaluates, records
metrics, checkpoints and reports progress.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from rmjax.train.config import TrainConfig
from rmjax.train.drivers import LearnerAdapter, chunk_diagnostics, make_learner
from rmjax.train.stats import EpisodeStats, init_stats, summarize, update_stats


class Carry(NamedTuple):
    learner: Any
    env_state: Any  # product-env State, batched over num_envs
    key: jax.Array
    stats: EpisodeStats
    iteration: jax.Array  # i32: iterations done
    actor_state: Any  # the learner's per-env acting state (e.g. DDPG's perturbed actors)


@dataclasses.dataclass(frozen=True)
class Schedule:
    steps_per_iteration: int
    num_envs: int
    iterations_per_chunk: int
    num_chunks: int

    @property
    def steps_per_chunk(self) -> int:
        return self.steps_per_iteration * self.num_envs * self.iterations_per_chunk

    @property
    def total_steps(self) -> int:
        return self.steps_per_chunk * self.num_chunks


DEFAULT_EVAL_POINTS = 20  # when neither eval_points nor eval_every is set


def make_schedule(config: TrainConfig, steps_per_iteration: int) -> Schedule:
    """One chunk per evaluation point: ``eval_points`` chunks over the run when set, else
    chunks of at most ``eval_every`` steps (at least one iteration)."""
    per_iteration = steps_per_iteration * config.num_envs
    total_iterations = max(1, math.ceil(config.steps / per_iteration))
    if config.eval_points is None and config.eval_every is not None:
        # Never more than the run: a run shorter than eval_every is one chunk of its length.
        per_chunk = max(1, min(config.eval_every // per_iteration, total_iterations))
    else:
        points = config.eval_points or DEFAULT_EVAL_POINTS
        per_chunk = max(1, math.ceil(total_iterations / points))
    return Schedule(steps_per_iteration, config.num_envs, per_chunk,
                    math.ceil(total_iterations / per_chunk))


@dataclasses.dataclass
class Trainer:
    """What :func:`make_train` builds: pure functions plus the static facts about the run."""

    config: TrainConfig
    env: Any
    learner: LearnerAdapter
    schedule: Schedule
    init: Callable[[jax.Array], Carry]  # per-seed key -> carry
    chunk: Callable[[Carry], tuple[Carry, dict]]  # per seed: (carry, learner diagnostics)
    evaluate: Callable[[Carry, jax.Array], dict]  # per seed
    summary: Callable[[Carry], dict]  # per seed
    _batched: dict = dataclasses.field(default_factory=dict, repr=False)

    # -- vmapped, sharded versions over the seed axis -----------------------------------------
    def seed_sharding(self, num_seeds: int):
        devices = jax.devices()
        n = len(devices)
        while n > 1 and num_seeds % n:
            n -= 1
        mesh = Mesh(np.array(devices[:n]), ("seeds",))
        return NamedSharding(mesh, PartitionSpec("seeds"))

    def batched(self, num_seeds: int):
        """jitted (init, chunk, evaluate, summary) over a leading seed axis (built once per
        seed count, so repeated ``train`` calls on one Trainer reuse the compiled code)."""
        if num_seeds not in self._batched:
            self._batched[num_seeds] = self._build_batched(num_seeds)
        return self._batched[num_seeds]

    def _build_batched(self, num_seeds: int):
        sharding = self.seed_sharding(num_seeds)
        seeds = PartitionSpec("seeds")

        def per_device(fn, n_args=1):
            # shard_map, not plain sharded jit: seeds are independent, so each device runs
            # its own block with no cross-device traffic. (Under plain GSPMD sharding the
            # vmapped MJX solver loops synchronise the devices every iteration: about half
            # the swimmer throughput on two CPU devices.)
            return jax.shard_map(jax.vmap(fn), mesh=sharding.mesh,
                                 in_specs=(seeds,) * n_args, out_specs=seeds, check_vma=False)

        init = jax.jit(per_device(self.init))
        chunk = jax.jit(per_device(self.chunk), donate_argnums=0)
        evaluate = jax.jit(per_device(self.evaluate, 2))
        summary = jax.jit(per_device(self.summary))
        return init, chunk, evaluate, summary, sharding


def eval_episode_count(eval_episodes: int, num_tasks: int) -> int:
    """Greedy episodes per evaluation point: ``eval_episodes``, rounded up to a multiple of a
    round robin's ``num_tasks`` so that every task of the cycle is evaluated equally often
    (episode ``i`` runs task ``i mod num_tasks``, as ``rmjax eval`` does); 0 stays 0."""
    return -(-eval_episodes // num_tasks) * num_tasks


def make_train(config: TrainConfig, env=None) -> Trainer:
    """Build the per-seed pure functions of a training run (PureJaxRL's ``make_train``)."""
    import rmjax.envs

    env = env if env is not None else rmjax.envs.make(config.env, **config.env_options)
    rm = env.rm
    learner = make_learner(config, env)
    K = config.steps_per_iteration or learner.steps_per_iteration
    schedule = make_schedule(config, K)
    N = config.num_envs
    event_names = env.event_names()
    episode_length = env.task.episode_length
    num_tasks = int(rm.initial_states.shape[0])  # > 1: a round robin

    def init(key: jax.Array) -> Carry:
        k_learn, k_env, k_run = jax.random.split(key, 3)
        # The actor-state key comes from k_learn so the environment and run keys stay the
        # same as without an actor state (tabular Q-learning's init ignores its key).
        k_learn, k_actor = jax.random.split(k_learn)
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, N))
        lstate = learner.init(k_learn)
        return Carry(
            learner=lstate,
            env_state=env_state,
            key=k_run,
            stats=init_stats(N, config.stats_window, event_names, num_tasks),
            iteration=jnp.int32(0),
            actor_state=learner.init_actor_state(lstate, k_actor, N),
        )

    def env_step(collect_carry, key, lstate):
        env_state, actor_state, stats = collect_carry
        info = env_state.info
        action, actor_state = learner.act(lstate, info["obs_env"], info["rm_state"],
                                          actor_state, key, True)
        nxt = jax.vmap(env.step)(env_state, action)
        ended = nxt.done > 0
        actor_state = learner.end_episodes(lstate, actor_state, ended)
        tr = nxt.info["transition"]
        stats = update_stats(stats, nxt.reward, ended, tr,
                             info["task_index"] if num_tasks > 1 else None)
        record = {"transition": tr, "crm": nxt.info["crm"], "action": action,
                  "reward": nxt.reward}
        return (nxt, actor_state, stats), record

    def iteration(carry: Carry, _):
        key, k_collect, k_learn = jax.random.split(carry.key, 3)
        keys = jax.random.split(k_collect, K)
        (env_state, actor_state, stats), steps = jax.lax.scan(
            lambda c, k: env_step(c, k, carry.learner),
            (carry.env_state, carry.actor_state, carry.stats), keys)
        lstate, actor_state, metrics = learner.learn_step(carry.learner, actor_state, steps,
                                                          k_learn)
        return Carry(lstate, env_state, key, stats, carry.iteration + 1, actor_state), metrics

    def chunk(carry: Carry) -> tuple[Carry, dict]:
        carry, metrics = jax.lax.scan(iteration, carry, None,
                                      length=schedule.iterations_per_chunk)
        return carry, chunk_diagnostics(metrics, learner.diagnostics(carry.learner,
                                                                     carry.actor_state))

    E = eval_episode_count(config.eval_episodes, num_tasks)

    def evaluate(carry: Carry, key: jax.Array) -> dict:
        """Greedy episodes from fresh resets: mean return and reward per step. Episode ``i``
        of a round robin runs task ``i mod n`` (:func:`eval_episode_count`), and
        ``eval_reward_per_step_parts`` f32[n] splits the mean reward per step by task."""
        k_reset, k_act = jax.random.split(key)
        reset_keys = jax.random.split(k_reset, E)
        if num_tasks > 1:
            tasks = jnp.arange(E, dtype=jnp.int32) % num_tasks
            state = jax.vmap(env.reset_task)(reset_keys, tasks)
        else:
            state = jax.vmap(env.reset)(reset_keys)

        def body(c, k):
            state, ret, length, alive, greedy_state = c
            info = state.info
            action, greedy_state = learner.act(carry.learner, info["obs_env"], info["rm_state"],
                                               greedy_state, k, False)
            nxt = jax.vmap(env.step)(state, action)
            ret = ret + jnp.where(alive, nxt.reward, 0.0)
            length = length + alive.astype(jnp.int32)
            alive = alive & (nxt.done == 0)
            return (nxt, ret, length, alive, greedy_state), None

        # Greedy acting keeps no state (None), except a learner's own (HRM: the current option).
        init_c = (state, jnp.zeros(E), jnp.zeros(E, jnp.int32), jnp.ones(E, bool),
                  learner.init_greedy_state(carry.learner, E))
        (_, ret, length, _, _), _ = jax.lax.scan(
            body, init_c, jax.random.split(k_act, episode_length))
        per_step = ret / jnp.maximum(length, 1)
        out = {
            "eval_return": jnp.mean(ret),
            "eval_reward_per_step": jnp.mean(per_step),
            "eval_length": jnp.mean(length.astype(jnp.float32)),
        }
        if num_tasks > 1:
            out["eval_reward_per_step_parts"] = (
                jnp.zeros((num_tasks,), jnp.float32).at[tasks].add(per_step) / E)
        return out

    def summary(carry: Carry) -> dict:
        out = summarize(carry.stats, num_tasks)
        out["learner_finite"] = learner.is_finite(carry.learner)
        return out

    return Trainer(config, env, learner, schedule, init, chunk, evaluate, summary)
