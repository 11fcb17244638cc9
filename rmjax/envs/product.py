"""The RM product wrapper: environment x reward machine as one brax-style environment.

:class:`RMProductEnv` appends ``one_hot(rm_state, U)`` to the observation, replaces the
reward by the RM's and ends episodes at the RM's terminal, the environment's termination or
the time limit (a truncation, kept separate in ``info["truncation"]``); it auto-resets the
environment and the RM state, moving a round robin to its next task. Every step records the
ground transition (``info["transition"]``, with the reachable counterfactual rows
``crm_valid``, as the original's ``RewardMachineWrapper``) and the RM's ``step_all``
(``info["crm"]``) for the experience layer. The recorded fields in full:
docs/architecture.md, "rmjax/envs" and "Module notes: product".
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from rmjax.envs.base import Task
from rmjax.errors import UserError
from rmjax.experience.rows import reachable


class RMProductEnv(Env):
    """Product of ``task.env`` and ``task.rm``; see the module docstring."""

    def __init__(self, task: Task):
        if task.env is None:  # rmjax.hostenv.HostTask: its env lives in a worker pool
            raise UserError(f"task '{task.name}' is a host-environment task: it runs in "
                            "worker processes (rmjax train; docs/host_envs.md), not as a "
                            "JAX product env")
        self.task = task
        self.env = task.env
        self.rm = task.rm
        missing = [p for p in self.rm.props if p not in task.prop_names]
        if missing:
            raise UserError(
                f"task '{task.name}': the reward machine uses propositions {missing} that the "
                f"labelling function does not produce (it produces {list(task.prop_names)})"
            )
        # Bit i of the RM label is the env proposition at _prop_index[i].
        self._prop_index = jnp.array([task.prop_names.index(p) for p in self.rm.props], jnp.int32)
        self._prop_bits = jnp.left_shift(1, jnp.arange(len(self.rm.props), dtype=jnp.int32))

    # -- sizes -------------------------------------------------------------------------------
    @property
    def num_rm_states(self) -> int:
        return self.rm.num_states

    @property
    def env_observation_size(self) -> int:
        return int(self.env.observation_size)

    @property
    def observation_size(self) -> int:
        return self.env_observation_size + self.rm.num_states

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def backend(self) -> str:
        return self.env.backend

    @property
    def unwrapped(self) -> Env:
        return self.env.unwrapped

    # -- pieces ------------------------------------------------------------------------------
    def pack_label(self, props_true: jax.Array) -> jax.Array:
        """bool[len(task.prop_names)] -> int32 bitmask over ``rm.props``."""
        bits = jnp.where(props_true[self._prop_index], self._prop_bits, 0)
        return jnp.sum(bits).astype(jnp.int32)

    def feature_vector(self, features) -> jax.Array:
        names = self.rm.feature_names
        missing = [n for n in names if n not in features]
        if missing:
            raise UserError(
                f"task '{self.task.name}': the reward machine uses reward terms {missing} that "
                f"the environment does not provide (it provides {sorted(features)})"
            )
        if not names:
            return jnp.zeros((0,), jnp.float32)
        return jnp.stack([jnp.asarray(features[n], jnp.float32) for n in names])

    def observe(self, obs_env: jax.Array, rm_state: jax.Array) -> jax.Array:
        return jnp.concatenate([obs_env, self.rm.one_hot(rm_state)], axis=-1)

    def _empty_transition(self, obs_env: jax.Array, rm_state: jax.Array) -> dict:
        U = self.rm.num_states
        zero_f = jnp.zeros((len(self.rm.feature_names),), jnp.float32)
        return {
            "obs_env": obs_env,
            "next_obs_env": obs_env,
            "label": jnp.int32(0),
            "features": zero_f,
            "env_terminated": jnp.bool_(False),
            "truncated": jnp.bool_(False),
            "terminated": jnp.bool_(False),
            "fell_off": jnp.bool_(False),
            "rm_state": rm_state,
            "next_rm_state": rm_state,
            "crm_valid": jnp.ones((U,), bool),
            "events": {k: jnp.float32(0) for k in self.event_names()},
        }, {
            "next_state": jnp.zeros((U,), jnp.int32),
            "reward": jnp.zeros((U,), jnp.float32),
            "done": jnp.zeros((U,), bool),
        }

    def event_names(self) -> tuple[str, ...]:
        """Names of the task-specific event counts (e.g. laps) recorded every step."""
        z = jnp.int32(0)
        return tuple(sorted(jax.eval_shape(self.task.event_fn, z, z, z).keys()))

    # -- env API -----------------------------------------------------------------------------
    def _reset_env(self, key: jax.Array, task_index: jax.Array) -> tuple[State, jax.Array]:
        inner = self.env.reset(key)
        rm_state = self.rm.initial_states[task_index]
        return inner, rm_state

    @property
    def num_tasks(self) -> int:
        """Tasks of the round robin (the RM's initial states; 1 for a single task)."""
        return int(self.rm.initial_states.shape[0])

    def reset(self, rng: jax.Array) -> State:
        """A fresh episode of the cycle's first task (task 0)."""
        return self.reset_task(rng, jnp.int32(0))

    def reset_task(self, rng: jax.Array, task_index: jax.Array) -> State:
        """A fresh episode of the round robin's task ``task_index`` (``0 .. num_tasks - 1``);
        later auto-resets go on round the cycle from there. What greedy evaluation and
        ``rmjax eval`` use to start every task of the cycle, and ``rmjax.gym``'s reset."""
        key_env, key_next = jax.random.split(rng)
        task_index = jnp.asarray(task_index, jnp.int32)
        inner, rm_state = self._reset_env(key_env, task_index)
        transition, crm = self._empty_transition(inner.obs, rm_state)
        info = dict(inner.info)
        info.update(
            rm_state=rm_state,
            label=jnp.int32(0),
            truncation=jnp.float32(0),
            steps=jnp.int32(0),
            task_index=task_index,
            obs_env=inner.obs,
            rng=key_next,
            transition=transition,
            crm=crm,
        )
        return inner.replace(obs=self.observe(inner.obs, rm_state), reward=jnp.float32(0),
                             done=jnp.float32(0), info=info)

    def step(self, state: State, action: jax.Array) -> State:
        info = state.info
        rm_state = info["rm_state"]
        # The inner env sees its own observation and a fresh done/reward: brax envs that never
        # terminate leave ``done`` as they receive it, so passing the product's ``done`` (1 on
        # the step that ended the previous episode) would end every new episode at once.
        inner = state.replace(obs=info["obs_env"], reward=jnp.zeros_like(state.reward),
                              done=jnp.zeros_like(state.done))
        nxt = self.env.step(inner, action)

        label = self.pack_label(self.task.label_fn(inner, action, nxt))
        features = self.feature_vector(self.task.feature_fn(inner, action, nxt))
        rm_step = self.rm.step(rm_state, label, features)
        crm = self.rm.step_all(label, features)._asdict()
        crm.pop("fell_off")
        # info["label"] is the previous step's label; steps == 0 on an episode's first step.
        crm_valid = reachable(self.rm, info["label"], info["steps"] == 0)

        steps = info["steps"] + 1
        time_up = steps >= self.task.episode_length
        env_terminated = nxt.done > 0
        if self.task.time_limit_terminal:  # Python-level: off, the traced program is unchanged
            env_terminated = env_terminated | time_up
        terminated = rm_step.done | env_terminated
        truncated = time_up & ~terminated
        ended = terminated | truncated
        events = {k: jnp.asarray(v, jnp.float32) for k, v in
                  self.task.event_fn(rm_state, rm_step.next_state, label).items()}

        transition = {
            "obs_env": info["obs_env"],
            "next_obs_env": nxt.obs,
            "label": label,
            "features": features,
            "env_terminated": env_terminated,
            "truncated": truncated,
            "terminated": terminated,
            "fell_off": rm_step.fell_off,
            "rm_state": rm_state,
            "next_rm_state": rm_step.next_state,
            "crm_valid": crm_valid,
            "events": events,
        }

        # Auto-reset (computed always, selected where the episode ended: vmap-friendly).
        key_reset, key_next = jax.random.split(info["rng"])
        next_task = jnp.where(ended, (info["task_index"] + 1) % self.rm.initial_states.shape[0],
                              info["task_index"])
        fresh, fresh_rm_state = self._reset_env(key_reset, next_task)
        pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(ended, x, y), a, b)  # noqa: E731
        pipeline_state = pick(fresh.pipeline_state, nxt.pipeline_state)
        obs_env = jnp.where(ended, fresh.obs, nxt.obs)
        new_rm_state = jnp.where(ended, fresh_rm_state, rm_step.next_state)
        inner_info = {k: v for k, v in nxt.info.items() if k in fresh.info}
        inner_info = pick({k: fresh.info[k] for k in inner_info}, inner_info)

        new_info = dict(info)
        new_info.update(inner_info)
        new_info.update(
            rm_state=new_rm_state,
            label=label,
            truncation=truncated.astype(jnp.float32),
            steps=jnp.where(ended, 0, steps),
            task_index=next_task,
            obs_env=obs_env,
            rng=key_next,
            transition=transition,
            crm=crm,
        )
        return nxt.replace(
            pipeline_state=pipeline_state,
            obs=self.observe(obs_env, new_rm_state),
            reward=rm_step.reward,
            done=ended.astype(jnp.float32),
            info=new_info,
        )
