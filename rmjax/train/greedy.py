"""A stored policy: restore one seed's learner from a run directory and roll out greedy
episodes with it (what ``rmjax eval`` and :func:`rmjax.report.plots.rollout_greedy` share).

- :func:`load_policy`: the run's config and trainer, and seed ``i``'s learner state, from
  ``RUN_DIR/checkpoint.msgpack`` (single-process runs) or ``RUN_DIR/workers/<g>/``
  (process-layout runs, :func:`rmjax.train.processes.locate_seed`). Every problem a user can
  cause (no such directory, no config or checkpoint, seed out of range) is a
  :class:`~rmjax.errors.UserError`.
- :func:`greedy_episode`: one greedy episode as numpy arrays, per step: reward, done, RM
  state before and after, label, event counts (laps ...) and how the episode ended, plus the
  environment observations and, with ``frames=True``, what a renderer needs (the grid cell,
  or MuJoCo's ``qpos``) for every step.

Episode ``i`` of a round-robin task (office, craft-m1) runs the cycle's task ``i mod n``, so
that ``N >= n`` episodes cover every task.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Any

import numpy as np

from rmjax.errors import UserError


@dataclasses.dataclass
class Policy:
    run_dir: pathlib.Path
    config: Any  # the run's TrainConfig
    trainer: Any  # rmjax.train.loop.Trainer
    lstate: Any  # one seed's learner state
    seed_index: int
    _episode_fn: dict = dataclasses.field(default_factory=dict, repr=False)

    @property
    def env(self):
        return self.trainer.env

    @property
    def num_tasks(self) -> int:
        return int(self.env.rm.initial_states.shape[0])


def read_config(run_dir: str | pathlib.Path):
    """The resolved config of the run in ``run_dir`` (one-line errors for a bad directory)."""
    from rmjax.train.config import resolve_config

    run_dir = pathlib.Path(run_dir)
    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: no such run directory")
    path = run_dir / "config.json"
    if not path.is_file():
        raise UserError(f"{run_dir}: not a run directory (no config.json)")
    try:
        record = json.loads(path.read_text())["config"]
    except (ValueError, KeyError) as exc:
        raise UserError(f"{path}: not a run's config.json ({exc})") from None
    from rmjax.train import inputs

    # The run's own copies of its RM / map files (rmjax.train.inputs), wherever we are now.
    return resolve_config(inputs.localize(record, run_dir), source=str(path))


def load_stored_policy(run_dir: str | pathlib.Path, seed_index: int = 0):
    """Seed ``seed_index`` of any stored run: a :class:`Policy` for a JAX task, a
    :class:`rmjax.train.host_greedy.HostPolicy` for a host task (ViZDoom)."""
    from rmjax.hostenv import is_host_task

    config = read_config(run_dir)
    if is_host_task(config.env):
        from rmjax.train import host_greedy

        return host_greedy.load_host_policy(run_dir, config, seed_index)
    return load_policy(run_dir, seed_index, config=config)


def load_policy(run_dir: str | pathlib.Path, seed_index: int = 0, config=None) -> Policy:
    """Restore seed ``seed_index`` of the run in ``run_dir`` (see the module doc)."""
    import jax
    import jax.numpy as jnp

    from rmjax.store import checkpoint
    from rmjax.train import processes as seed_processes
    from rmjax.train.loop import make_train
    from rmjax.train.run import seed_keys

    run_dir = pathlib.Path(run_dir)
    if config is None:
        config = read_config(run_dir)
    from rmjax.hostenv import is_host_task

    if is_host_task(config.env):
        raise UserError(f"{run_dir}: '{config.env}' is a host-environment task; rmjax eval "
                        "runs JAX tasks only")
    if not 0 <= seed_index < config.seeds:
        raise UserError(f"seed {seed_index} is out of range: the run in {run_dir} has "
                        f"{config.seeds} seed(s) (0..{config.seeds - 1})")
    try:
        ckpt_dir, sub_config, index = seed_processes.locate_seed(run_dir, config, seed_index)
    except IndexError as exc:
        raise UserError(str(exc)) from None
    if not checkpoint.exists(ckpt_dir):
        raise UserError(f"{ckpt_dir}: no checkpoint ({checkpoint.CHECKPOINT_NAME}); the run "
                        "has not finished a chunk yet")
    trainer = make_train(sub_config)
    template = jax.eval_shape(jax.vmap(trainer.init), seed_keys(sub_config))  # shapes only
    carry, _ = checkpoint.restore(ckpt_dir, template)
    lstate = jax.tree.map(lambda x: jnp.asarray(x[index]), carry.learner)
    return Policy(run_dir, config, trainer, lstate, seed_index)


def _frame_source(pipeline_state):
    """What a renderer needs of an inner env state: MuJoCo's qpos, or the grid cell."""
    return pipeline_state.qpos if hasattr(pipeline_state, "qpos") else pipeline_state


def _episode_fn(policy: Policy, frames: bool):
    import jax
    import jax.numpy as jnp

    if frames in policy._episode_fn:
        return policy._episode_fn[frames]
    env, learner = policy.env, policy.trainer.learner
    length = env.task.episode_length

    def episode(lstate, key, task_index):
        k_reset, k_act = jax.random.split(key)
        # The cycle's task ``task_index`` (the product env's plain reset starts task 0).
        state = jax.vmap(env.reset_task)(k_reset[None], jnp.full((1,), task_index, jnp.int32))
        u0 = state.info["rm_state"]

        def body(c, k):
            state, gstate = c
            info = state.info
            action, gstate = learner.act(lstate, info["obs_env"], info["rm_state"], gstate, k,
                                         False)
            nxt = jax.vmap(env.step)(state, action)
            tr = nxt.info["transition"]
            out = {"next_obs_env": tr["next_obs_env"][0], "rm_state": tr["rm_state"][0],
                   "next_rm_state": tr["next_rm_state"][0], "label": tr["label"][0],
                   "reward": nxt.reward[0], "done": nxt.done[0],
                   "terminated": tr["terminated"][0], "fell_off": tr["fell_off"][0],
                   "env_terminated": tr["env_terminated"][0],
                   "events": {k: v[0] for k, v in tr["events"].items()}}
            if frames:
                out["frame"] = _frame_source(jax.tree.map(lambda x: x[0],
                                                          state.pipeline_state))
            return (nxt, gstate), out

        init = (state, learner.init_greedy_state(lstate, 1))
        _, traj = jax.lax.scan(body, init, jax.random.split(k_act, length))
        return state.info["obs_env"][0], u0[0], traj

    fn = jax.jit(episode)
    policy._episode_fn[frames] = fn
    return fn


def greedy_episode(policy: Policy, key: int = 0, episode: int = 0,
                   frames: bool = False) -> dict[str, Any]:
    """One greedy episode (task ``episode mod num_tasks`` of a round robin), trimmed to its
    length T: ``obs_env`` and ``rm_state`` ``[T + 1]`` (from the reset through the last step),
    ``reward``, ``done``, ``label``, ``terminated``, ``fell_off``, ``env_terminated`` ``[T]``,
    ``events`` ``{name: [T]}``, ``end`` (``goal``, ``failure``, ``fall-off``, ``env`` or
    ``time limit``) and ``task`` (the cycle index); with ``frames``, ``frame`` ``[T, ...]``:
    the inner state before each step (the grid cell, or MuJoCo's ``qpos``; the state after
    the last step is not kept, the product env auto-resets it)."""
    import jax

    task = episode % policy.num_tasks
    fn = _episode_fn(policy, frames)
    obs0, u0, traj = jax.device_get(fn(policy.lstate, jax.random.PRNGKey(key), task))
    done = np.asarray(traj["done"]) > 0
    T = int(np.argmax(done)) + 1 if done.any() else len(done)
    cut = lambda x: np.asarray(x)[:T]  # noqa: E731
    out = {
        "obs_env": np.concatenate([np.asarray(obs0)[None], cut(traj["next_obs_env"])]),
        "rm_state": np.concatenate([np.asarray(u0).reshape(1), cut(traj["next_rm_state"])]),
        "reward": cut(traj["reward"]), "done": done[:T], "label": cut(traj["label"]),
        "terminated": cut(traj["terminated"]), "fell_off": cut(traj["fell_off"]),
        "env_terminated": cut(traj["env_terminated"]),
        "events": {k: cut(v) for k, v in traj["events"].items()},
        "task": task,
    }
    last = T - 1
    if out["fell_off"][last]:
        end = "fall-off"
    elif out["env_terminated"][last]:
        end = "env"
    elif out["terminated"][last]:
        end = "failure" if out["reward"][last] < 0 else "goal"
    else:
        end = "time limit"
    out["end"] = end
    if frames:
        out["frame"] = cut(traj["frame"])
    return out


def episode_summary(ep: dict) -> dict:
    """The numbers ``rmjax eval`` prints for one episode."""
    steps = int(len(ep["reward"]))
    ret = float(np.sum(ep["reward"]))
    return {"task": int(ep["task"]), "steps": steps, "return": ret,
            "reward_per_step": ret / max(steps, 1), "end": ep["end"],
            "events": {k: float(np.sum(v)) for k, v in ep["events"].items()}}
