"""Host tasks: a host environment (a factory the pool's workers call), its labeller and a
compiled reward machine; and :class:`HostProduct`, the RM product of the JAX side.

:meth:`HostProduct.step` (jitted, vmapped over the environments) packs the labeller's
propositions into the RM's label, steps the RM (``step`` and the CRM rows of ``step_all``) and
records the same ``transition`` and ``crm`` dicts as the JAX product wrapper
(:mod:`rmjax.envs.product`), so the experience layer and the drivers consume them unchanged;
it also has the attributes the drivers read from an environment. Episode ends, how a dropped
step is recorded, and the attributes: docs/host_envs.md, "Module notes: task".
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State

from rmjax.envs.base import Task
from rmjax.errors import UserError
from rmjax.experience.rows import reachable
from rmjax.rm.compiled import CompiledRM


@dataclasses.dataclass(frozen=True)
class HostTask(Task):
    """Everything the host loop needs to run ``rm`` over a host environment.

    A :class:`~rmjax.envs.Task` for the registry (``env``, ``label_fn`` and ``feature_fn``
    are ``None``: the environment lives in the pool's workers, the labeller labels there);
    :class:`~rmjax.envs.RMProductEnv` cannot wrap it, :class:`HostProduct` does.

    ``env_fn() -> env`` and ``labeller`` are pickled to the pool's workers. ``obs_shape`` /
    ``obs_dtype`` describe one observation (a flat vector: the learners' network input is
    ``obs ++ one_hot(u)``); ``frame_shape`` (H, W, C) says that its first ``H*W*C`` values
    are frames (conv networks, :mod:`rmjax.agents.conv`) and ``byte_inputs`` how many leading
    values are bytes. ``pool`` holds the pool's settings (``workers``, ``step_timeout_s``).
    """

    env_fn: Callable[[], Any] | None = None
    labeller: Any = None
    obs_shape: tuple[int, ...] = ()
    num_actions: int = 0
    obs_dtype: Any = np.uint8
    frame_shape: tuple[int, int, int] | None = None
    byte_inputs: int | None = None
    pool: dict = dataclasses.field(default_factory=dict)
    rm_sources: tuple[str, ...] = ()


def host_task(name: str, env_fn, labeller, rm: CompiledRM, obs_shape, num_actions: int,
              episode_length: int, **kw) -> HostTask:
    """A :class:`HostTask` (the Task fields filled in from the labeller)."""
    return HostTask(name=name, env=None, prop_names=tuple(labeller.prop_names), label_fn=None,
                    feature_fn=None, rm=rm, episode_length=int(episode_length), env_fn=env_fn,
                    labeller=labeller, obs_shape=tuple(obs_shape), num_actions=int(num_actions),
                    **kw)


def register_host_task(name: str, factory: Callable[..., HostTask], *,
                       default_learner: str, overwrite: bool = False, **entry) -> None:
    """Register a host task with the task registry (and mark it for the host loop);
    ``entry``: further registry settings (``run_defaults``, ``learner_defaults``), passed
    where the registry takes them."""
    import inspect

    from rmjax.envs import registry

    accepted = inspect.signature(registry.register).parameters
    extra = {k: v for k, v in entry.items() if k in accepted}
    registry.register(name, factory, overwrite=overwrite, default_learner=default_learner,
                      host=True, **extra)


class HostRMState(NamedTuple):
    """The RM side of ``N`` host environments (what the product wrapper keeps in ``info``)."""

    rm_state: jax.Array  # i32[N]
    label: jax.Array  # i32[N]: the previous step's label
    steps: jax.Array  # i32[N]: steps into the episode
    task_index: jax.Array  # i32[N]: round robin over the RM's tasks


class HostProduct:
    """The JAX side of a host task; see the module doc."""

    # Its steps can be dropped (a failed worker): the online and on-policy drivers then give
    # those rows weight 0 (rmjax.experience.rows.row_weights). JAX envs never drop.
    drops_steps = True

    def __init__(self, task: HostTask):
        self.task, self.rm = task, task.rm
        lab = task.labeller
        missing = [p for p in self.rm.props if p not in lab.prop_names]
        if missing:
            raise UserError(f"task '{task.name}': the reward machine uses propositions "
                            f"{missing} that the labelling function does not produce (it "
                            f"produces {list(lab.prop_names)})")
        unknown = [f for f in self.rm.feature_names if f not in lab.feature_names]
        if unknown:
            raise UserError(f"task '{task.name}': the reward machine uses reward terms "
                            f"{unknown} that the environment does not provide (it provides "
                            f"{list(lab.feature_names)})")
        self._prop_index = np.array([list(lab.prop_names).index(p) for p in self.rm.props],
                                    np.int32)
        self._prop_bits = (1 << np.arange(len(self.rm.props))).astype(np.int32)
        self._feature_index = np.array(
            [list(lab.feature_names).index(f) for f in self.rm.feature_names], np.int32)
        self.num_actions = int(task.num_actions)
        self.obs_dtype = np.dtype(task.obs_dtype)  # what learners store (uint8: frames)

    # -- what the drivers read from an environment -----------------------------------------
    @property
    def unwrapped(self):
        return self

    @property
    def num_rm_states(self) -> int:
        return self.rm.num_states

    @property
    def env_observation_size(self) -> int:
        return int(math.prod(self.task.obs_shape))

    @property
    def observation_size(self) -> int:
        return self.env_observation_size + self.num_rm_states

    @property
    def action_size(self) -> int:
        return 1

    def event_names(self) -> tuple[str, ...]:
        return tuple(self.task.labeller.event_names)

    def example_transition(self) -> tuple[dict, dict]:
        """One step's ``transition`` and ``crm`` (zeros, no batch axes)."""
        U = self.num_rm_states
        obs = jnp.zeros(self.task.obs_shape, self.task.obs_dtype)
        u = jnp.int32(0)
        f = jnp.zeros((len(self.rm.feature_names),), jnp.float32)
        transition = {
            "obs_env": obs, "next_obs_env": obs, "label": jnp.int32(0), "features": f,
            "env_terminated": jnp.bool_(False), "truncated": jnp.bool_(False),
            "terminated": jnp.bool_(False), "fell_off": jnp.bool_(False), "rm_state": u,
            "next_rm_state": u, "crm_valid": jnp.ones((U,), bool),
            "events": {k: jnp.float32(0) for k in self.event_names()}}
        crm = {"next_state": jnp.zeros((U,), jnp.int32), "reward": jnp.zeros((U,), jnp.float32),
               "done": jnp.zeros((U,), bool)}
        return transition, crm

    def reset(self, key: jax.Array) -> State:
        """A product-env-like state holding an example transition (for ``jax.eval_shape`` in
        the drivers: the replay's shapes); host environments are reset by the pool."""
        transition, crm = self.example_transition()
        obs = transition["obs_env"]
        return State(pipeline_state=None, obs=obs, reward=jnp.float32(0), done=jnp.float32(0),
                     metrics={}, info={"transition": transition, "crm": crm, "obs_env": obs,
                                       "rm_state": jnp.int32(0)})

    # -- the RM side -----------------------------------------------------------------------
    def init_state(self, num_envs: int) -> HostRMState:
        z = jnp.zeros((num_envs,), jnp.int32)
        return HostRMState(jnp.full((num_envs,), self.rm.initial_states[0], jnp.int32), z, z, z)

    def pack_label(self, props: jax.Array) -> jax.Array:
        """bool[P_env] -> int32 bitmask over ``rm.props``."""
        bits = jnp.where(props[self._prop_index], self._prop_bits, 0)
        return jnp.sum(bits).astype(jnp.int32)

    def _step_one(self, s: HostRMState, obs_env, next_obs_env, props, features_all,
                  env_terminated, env_truncated, dropped, events):
        rm = self.rm
        label = jnp.where(dropped, 0, self.pack_label(props))
        features = jnp.where(dropped, 0.0, features_all[self._feature_index])
        rm_step = rm.step(s.rm_state, label, features)
        crm = rm.step_all(label, features)._asdict()
        crm.pop("fell_off")
        crm_valid = reachable(rm, s.label, s.steps == 0) & ~dropped
        env_terminated = env_terminated & ~dropped
        terminated = (rm_step.done | env_terminated) & ~dropped
        fell_off = rm_step.fell_off & ~dropped
        next_u = jnp.where(dropped, s.rm_state, rm_step.next_state)
        steps = s.steps + 1
        truncated = ((steps >= self.task.episode_length) | env_truncated | dropped) & ~terminated
        ended = terminated | truncated
        reward = jnp.where(dropped, 0.0, rm_step.reward)
        transition = {
            "obs_env": obs_env, "next_obs_env": jnp.where(dropped, obs_env, next_obs_env),
            "label": label, "features": features, "env_terminated": env_terminated,
            "truncated": truncated, "terminated": terminated, "fell_off": fell_off,
            "rm_state": s.rm_state, "next_rm_state": next_u, "crm_valid": crm_valid,
            "events": {k: jnp.where(dropped, 0.0, events[i])
                       for i, k in enumerate(self.event_names())}}
        T = rm.initial_states.shape[0]
        next_task = jnp.where(ended, (s.task_index + 1) % T, s.task_index)
        new = HostRMState(jnp.where(ended, rm.initial_states[next_task], next_u), label,
                          jnp.where(ended, 0, steps), next_task)
        return new, transition, crm, reward, ended

    @functools.partial(jax.jit, static_argnums=0)
    def step(self, s: HostRMState, obs_env, next_obs_env, props, features, env_terminated,
             env_truncated, dropped, events):
        """Step the RMs of ``N`` environments on what the pool returned (leading axis N).
        Returns ``(new_state, transition, crm, reward, ended)``; ``new_state`` already holds
        the next episode's RM state where ``ended``."""
        return jax.vmap(self._step_one)(s, obs_env, next_obs_env, props, features,
                                        env_terminated, env_truncated, dropped, events)

    def __hash__(self):
        return id(self)

    def __eq__(self, other):
        return self is other
