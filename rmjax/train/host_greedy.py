"""Greedy episodes of a stored host-task policy (ViZDoom, the toy corridor): what ``rmjax
eval`` runs for host tasks (:mod:`rmjax.train.host_loop` trained them).

- :func:`load_host_policy`: the run's host trainer and its learner state, from
  ``RUN_DIR/checkpoint.msgpack`` (a host run is one seed in one process).
- :func:`host_greedy_episodes`: ``N`` greedy episodes in a pool of one environment (its own
  worker process, as in training: the same preprocessing, labeller and RM side), one after
  another; episode ``i`` is the pool's ``i``-th episode of its row, seeded from ``key``
  (``rmjax.hostenv.pool.episode_seed``), and a round robin's episode ``i`` runs task
  ``i mod n``. Each episode is a dict as :func:`rmjax.train.greedy.greedy_episode` returns
  (``reward``, ``events``, ``rm_state``, ``label``, ``end``, ``task``; with ``frames``, the
  observation before each step as ``frame``), so :func:`~rmjax.train.greedy.episode_summary`
  and :func:`rmjax.render.episode_frames` take it as they are.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any

import numpy as np

from rmjax.errors import UserError


@dataclasses.dataclass
class HostPolicy:
    run_dir: pathlib.Path
    config: Any  # the run's TrainConfig
    trainer: Any  # rmjax.train.host_loop.HostTrainer
    lstate: Any  # the learner's state
    seed_index: int = 0

    @property
    def env(self):
        """The JAX side of the task (:class:`rmjax.hostenv.task.HostProduct`)."""
        return self.trainer.product

    @property
    def num_tasks(self) -> int:
        return int(self.env.rm.initial_states.shape[0])


def load_host_policy(run_dir: str | pathlib.Path, config, seed_index: int = 0) -> HostPolicy:
    """Restore the host run in ``run_dir`` (``config``: its resolved config)."""
    import jax
    import jax.numpy as jnp

    from rmjax.store import checkpoint
    from rmjax.train.host_loop import make_host_train

    run_dir = pathlib.Path(run_dir)
    if seed_index != 0:
        raise UserError(f"seed {seed_index} is out of range: the host-task run in {run_dir} "
                        "has 1 seed (0)")
    if not checkpoint.exists(run_dir):
        raise UserError(f"{run_dir}: no checkpoint ({checkpoint.CHECKPOINT_NAME}); the run "
                        "has not finished a chunk yet")
    trainer = make_host_train(config)
    template = jax.eval_shape(trainer.init, jax.random.PRNGKey(config.seed))
    carry, _ = checkpoint.restore(run_dir, template)
    return HostPolicy(run_dir, config, trainer, jax.tree.map(jnp.asarray, carry.learner))


def _end(step: dict, reward: float, dropped: bool) -> str:
    if dropped:
        return "dropped"  # the worker failed: the episode was lost
    if step["fell_off"]:
        return "fall-off"
    if step["env_terminated"]:
        return "env"
    if step["terminated"]:
        return "failure" if reward < 0 else "goal"
    return "time limit"


def host_greedy_episodes(policy: HostPolicy, episodes: int, key: int = 0,
                         frames_of_first: bool = False) -> list[dict[str, Any]]:
    """``episodes`` greedy episodes (see the module doc); the first with its frames when
    ``frames_of_first``."""
    import jax

    from rmjax.hostenv.pool import HostEnvPool
    from rmjax.train.stats import init_stats

    trainer, product, config = policy.trainer, policy.env, policy.config
    task, adapter = trainer.task, trainer.learner

    @jax.jit
    def act(lstate, actor_state, k, obs, rm_state):
        return adapter.act(lstate, obs, rm_state, actor_state, k, False)

    pool = HostEnvPool(task.env_fn, task.labeller, 1, obs_shape=task.obs_shape,
                       obs_dtype=task.obs_dtype, num_workers=1, seed=int(key),
                       step_timeout_s=float(task.pool.get("step_timeout_s", 60.0)))
    out = []
    try:
        hs = product.init_state(1)
        stats = init_stats(1, config.stats_window, product.event_names())
        obs = pool.obs
        k = jax.random.PRNGKey(int(key))
        for i in range(episodes):
            actor_state = adapter.init_greedy_state(policy.lstate, 1)
            keep = frames_of_first and i == 0
            task_index = int(np.asarray(hs.task_index)[0])
            rec: dict[str, list] = {"reward": [], "rm_state": [int(np.asarray(hs.rm_state)[0])],
                                    "label": [], "frame": []}
            events: dict[str, list] = {e: [] for e in product.event_names()}
            end = "time limit"
            for _ in range(task.episode_length):
                k, k_act = jax.random.split(k)
                if keep:
                    rec["frame"].append(np.asarray(obs[0]).copy())
                action, actor_state = act(policy.lstate, actor_state, k_act, obs, hs.rm_state)
                res = pool.step(np.asarray(action))
                hs, stats, actor_state, tr, _, reward, ended = trainer.post(
                    hs, stats, policy.lstate, actor_state, obs, res.obs, res.props,
                    res.features, res.terminated, res.truncated, res.dropped, res.events)
                step = jax.tree.map(lambda x: np.asarray(x)[0], jax.device_get(tr))
                r = float(np.asarray(reward)[0])
                rec["reward"].append(r)
                rec["rm_state"].append(int(step["next_rm_state"]))
                rec["label"].append(int(step["label"]))
                for e in events:
                    events[e].append(float(step["events"][e]))
                obs = res.obs
                if bool(np.asarray(ended)[0]):
                    dropped = bool(res.dropped[0])
                    end = _end(step, r, dropped)
                    if not dropped:  # a dropped row's pool already started a new episode
                        obs = pool.reset(np.ones(1, bool))
                    break
            ep = {"reward": np.asarray(rec["reward"], np.float32),
                  "rm_state": np.asarray(rec["rm_state"], np.int32),
                  "label": np.asarray(rec["label"], np.int32),
                  "events": {e: np.asarray(v, np.float32) for e, v in events.items()},
                  "end": end, "task": task_index}
            if keep:
                ep["frame"] = np.stack(rec["frame"])
            out.append(ep)
    finally:
        pool.close()
    return out
