"""Experience: what a learner trains on under CPB, CRM, RS and CRM-RS; the one place that
knows the algorithms (:mod:`rmjax.experience.algorithms`: their names and rules).

- :mod:`rmjax.experience.rows`: the rows of one step (real, counterfactual, rebuilt, shaped);
- :mod:`rmjax.experience.replay` and :mod:`rmjax.experience.prioritized`: storing and
  sampling them;
- :mod:`rmjax.experience.abstract`: abstract-MDP shaping, a potential learned online;
- this module: the RS potential of a run (:func:`run_rm`), the learner's view of an
  observation (:func:`network_input`, :func:`product_index`) and :class:`Experience`, which
  the drivers (:mod:`rmjax.train.drivers`) use to turn what the product wrapper recorded into
  learner batches. What each algorithm trains on: docs/learners.md, "How CPB, CRM and RS
  reach a learner" and "Module notes: experience".
"""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np

from rmjax.experience import algorithms, prioritized, replay, rows
from rmjax.experience.rows import (Batch, Transition, counterfactual_rows, real_row,
                                   shape_rewards)
from rmjax.rm.compile import RMTables, value_iteration
from rmjax.rm.compiled import CompiledRM


def rs_potential(rm: CompiledRM, gamma_rs: float) -> jax.Array:
    """The RS potential ``Phi = V`` of ``rm`` under discount ``gamma_rs`` (SPEC 1.2)."""
    tables = RMTables(np.asarray(rm.next_state), np.asarray(rm.reward_const),
                      np.asarray(rm.reward_weights), np.asarray(rm.falls_off),
                      np.asarray(rm.is_terminal), np.asarray(rm.initial_states), rm.props,
                      rm.state_names, rm.feature_names)
    return jnp.asarray(value_iteration(tables, gamma_rs), jnp.float32)


def run_rm(rm: CompiledRM, gamma_rs: float) -> CompiledRM:
    """``rm`` with the run's RS potential (``gamma_rs``: the run's, ``TrainConfig.gamma_rs``).
    A task compiles its RM with the potential of its own ``gamma_rs`` option; a run replaces
    it with this one, computed once, which the experience rows and the learner both read."""
    return rm.replace(potential=rs_potential(rm, gamma_rs))


def network_input(rm_states: jax.Array, obs_env: jax.Array, num_rm_states: int) -> jax.Array:
    """``obs_env ++ one_hot(rm_state, U)``: what the product wrapper shows the agent."""
    one_hot = jax.nn.one_hot(rm_states, num_rm_states, dtype=obs_env.dtype)
    return jnp.concatenate([obs_env, one_hot], axis=-1)


def network_transition(batch: Batch, num_rm_states: int) -> Transition:
    """A network learner's view of experience rows: inputs ``obs_env ++ one_hot(rm_state)``."""
    f32 = jnp.float32
    U = num_rm_states
    # Shapes are checked when traced (no run-time cost): rows and their next rows line up.
    chex.assert_equal_shape([batch.obs_env, batch.next_obs_env])
    chex.assert_equal_shape([batch.rm_state, batch.next_rm_state, batch.reward, batch.terminal])
    return Transition(
        obs=network_input(batch.rm_state, batch.obs_env.astype(f32), U),
        action=batch.action.astype(f32), reward=batch.reward,
        next_obs=network_input(batch.next_rm_state, batch.next_obs_env.astype(f32), U),
        terminal=batch.terminal)


def cell_index(obs_env: jax.Array) -> jax.Array:
    """Integer cell of a tabular observation: itself if integer, else the one-hot's argmax."""
    obs_env = jnp.asarray(obs_env)
    if jnp.issubdtype(obs_env.dtype, jnp.integer):
        return obs_env.astype(jnp.int32)
    return jnp.argmax(obs_env, axis=-1).astype(jnp.int32)


def product_index(obs_env: jax.Array, rm_state: jax.Array, num_rm_states: int) -> jax.Array:
    """Tabular learners' state: ``cell * U + rm_state`` (the terminal index U, which is only
    ever seen transiently, maps to the last state; its rows are terminal)."""
    u = jnp.minimum(jnp.asarray(rm_state, jnp.int32), num_rm_states - 1)
    return cell_index(obs_env) * num_rm_states + u


def step_rows(algo: str, transition: dict, crm: dict, action: jax.Array, reward: jax.Array,
              rm: CompiledRM, gamma: float | jax.Array = 0.9) -> Batch:
    """The rows one environment step contributes under ``algo`` (online learners): ``cpb`` and
    ``rs`` one row, ``crm`` and ``crm-rs`` a ``[U]`` batch (all U counterfactual rows)."""
    a = algorithms.get(algo)
    batch = (counterfactual_rows(transition, crm, action) if a.counterfactual
             else real_row(transition, action, reward))
    return shape_rewards(batch, rm.potential, gamma) if a.shaped else batch


@dataclasses.dataclass(frozen=True)
class Experience:
    """The experience path of one run: algorithm, RM (with the run's RS potential), the
    learner's observation kind and discount, and (off-policy learners) the replay settings.

    ``rm.potential`` is the run's potential (:func:`run_rm`); ``gamma`` the learner's
    discount, used by the shaping term.
    """

    algo: str
    rm: CompiledRM
    obs_kind: str  # "vector" or "index"
    gamma: float | jax.Array
    replay: replay.ReplayConfig | None = None

    @property
    def num_rm_states(self) -> int:
        return self.rm.num_states

    @property
    def algorithm(self) -> algorithms.Algorithm:
        return algorithms.get(self.algo)

    @property
    def base(self) -> str:
        return self.algorithm.base

    @property
    def reachable_only(self) -> bool:
        """The reachability filter concerns counterfactual rows only (the real row is reachable)."""
        return bool(self.replay is not None and self.replay.crm_reachable_only
                    and self.base == "crm")

    # -- the learner's view ---------------------------------------------------------------
    def learner_obs(self, obs_env: jax.Array, rm_state: jax.Array) -> jax.Array:
        """What the learner acts on: the network input, or the product-state index."""
        U = self.num_rm_states
        if self.obs_kind == "index":
            return product_index(obs_env, rm_state, U)
        return network_input(rm_state, obs_env, U)

    def transition(self, batch: Batch) -> Transition:
        """The learner's batch of experience rows (``Batch`` keeps obs and RM state apart)."""
        U = self.num_rm_states
        if self.obs_kind == "index":
            return Transition(
                obs=product_index(batch.obs_env, batch.rm_state, U), action=batch.action,
                reward=batch.reward,
                next_obs=product_index(batch.next_obs_env, batch.next_rm_state, U),
                terminal=batch.terminal | (batch.next_rm_state >= U))
        return network_transition(batch, U)

    # -- online learners: every step's rows, in order ---------------------------------------
    def step_rows(self, transition: dict, crm: dict, action, reward) -> Batch:
        return step_rows(self.algo, transition, crm, action, reward, self.rm, self.gamma)

    def row_weights(self, transition: dict, *, reachable_only: bool = False,
                    drops_steps: bool = True) -> jax.Array | None:
        """f32 weights of the rows :meth:`step_rows` builds from ``transition`` (leading axes
        as its, ``[..., U]`` under CRM), :func:`rmjax.experience.rows.row_weights`: by default
        1 for a real step's rows, 0 for a host environment's dropped step (its worker failed:
        no transition exists), which an online or on-policy learner must not apply; ``None``
        when every step is real (no ``crm_valid`` recorded)."""
        return rows.row_weights(transition, counterfactual=self.algorithm.counterfactual,
                                reachable_only=reachable_only, drops_steps=drops_steps)

    # -- off-policy learners: the replay ----------------------------------------------------
    def sizes(self) -> dict[str, int]:
        """Effective replay sizes (``capacity_steps``, ``slots``, ``batch_size``, ...)."""
        return replay.effective_sizes(self._replay_config(), self.num_rm_states, self.base)

    def _replay_config(self) -> replay.ReplayConfig:
        if self.replay is None:
            raise ValueError("this experience path has no replay (an online learner)")
        return dataclasses.replace(self.replay, crm_reachable_only=self.reachable_only)

    def init_replay(self, example_transition: dict, example_action,
                    tags_example=None) -> replay.ReplayBuffer:
        """An empty replay; ``tags_example``: one row's tags (stored with every row and
        returned in sampled rows' ``tags``; ``None``: none)."""
        return replay.init(self.replay.mode, self.sizes()["capacity_steps"], example_transition,
                           self.rm, example_action=example_action, algo=self.base,
                           crm_reachable_only=self.reachable_only, tags_example=tags_example)

    def stored_inputs(self, transition: dict):
        """The learner inputs of the rows the rows layout stores, and which of them count
        (``None``: all); what an input normaliser is fed (Baselines: every stored row)."""
        U = self.num_rm_states
        tr = transition
        real = rows.real_steps(tr)  # a host env's dropped steps are not stored
        if self.base == "cpb":
            return self.learner_obs(tr["obs_env"], tr["rm_state"]), real
        lead = tr["obs_env"].shape[:-1]
        obs_env = jnp.broadcast_to(tr["obs_env"][..., None, :],
                                   lead + (U, tr["obs_env"].shape[-1]))
        states = jnp.broadcast_to(jnp.arange(U, dtype=jnp.int32), lead + (U,))
        inputs = self.learner_obs(obs_env, states)  # [..., U, D]: every row u of every step
        if self.reachable_only:
            return inputs, tr["crm_valid"]
        return inputs, (None if real is None else jnp.broadcast_to(real[..., None], lead + (U,)))

    def add(self, buf: replay.ReplayBuffer, steps: dict, tags=None) -> replay.ReplayBuffer:
        """Store one iteration's steps (the loop's record: leading axes ``[K, N]``), with
        their rows' ``tags`` when the buffer keeps them (``[K, N]``, ``[K, N, U]`` under CRM)."""
        return replay.add_steps(buf, steps["transition"], steps["crm"], steps["action"],
                                self.rm, tags)

    def row_index(self, buf: replay.ReplayBuffer):
        """Ground-mode sampling over valid (step, state) pairs: index the buffer once for all
        the batches drawn from one buffer state (``None`` when sampling needs none)."""
        return replay.row_index(buf) if replay.uses_row_index(buf, self.base) else None

    def sample_rows(self, buf: replay.ReplayBuffer, key: jax.Array, n: int, index=None,
                    *, shaped: bool = True) -> Batch:
        gamma = self.gamma if (shaped and self.algorithm.shaped) else None
        return replay.sample(buf, key, n, self.rm, self.base, shaping_gamma=gamma, index=index)

    def sample(self, buf: replay.ReplayBuffer, key: jax.Array, n: int, index=None, *,
               shape=None) -> Transition:
        """``n`` rows as the learner trains on them (shaped under RS; ``shape(rows) -> rows``
        applied before the learner's view when given: abstract-MDP shaping at sample time)."""
        batch = self.sample_rows(buf, key, n, index)
        return self.transition(batch if shape is None else shape(batch))

    # -- prioritized replay (rmjax.experience.prioritized) -----------------------------------
    def init_priorities(self, buf: replay.ReplayBuffer) -> prioritized.Priorities:
        return prioritized.init(buf, self.num_rm_states, self.base)

    def add_priorities(self, pri: prioritized.Priorities, buf: replay.ReplayBuffer, steps: dict,
                       alpha) -> prioritized.Priorities:
        """The max priority for the rows :meth:`add` is about to write into ``buf`` (call it
        before the add)."""
        return prioritized.add_steps(pri, buf, steps["transition"], alpha)

    def sample_prioritized(self, pri: prioritized.Priorities, buf: replay.ReplayBuffer,
                           key: jax.Array, n: int, beta, *,
                           shape=None) -> tuple[Transition, jax.Array]:
        """``n`` rows drawn by priority as the learner trains on them (shaped under RS, and by
        ``shape`` as :meth:`sample`), with their importance-sampling weights in
        ``Transition.weight``; and their leaves."""
        gamma = self.gamma if self.algorithm.shaped else None
        batch, weights, leaves = prioritized.sample(pri, buf, key, n, self.rm, self.base, beta,
                                                    shaping_gamma=gamma)
        batch = batch if shape is None else shape(batch)
        return self.transition(batch)._replace(weight=weights), leaves

    def num_rows(self, buf: replay.ReplayBuffer, index=None) -> jax.Array:
        """Rows held, as the rows layout counts them (Baselines' ``memory.nb_entries``)."""
        return replay.num_rows(buf, self.rm, self.base, index=index)


def make(algo: str, rm: CompiledRM, *, obs_kind: str, gamma,
         replay_config: replay.ReplayConfig | None = None) -> Experience:
    """The experience path of a run; ``rm`` carries the run's RS potential (:func:`run_rm`)."""
    algorithms.get(algo)  # ValueError for an unknown name
    return Experience(algo, rm, obs_kind, gamma, replay_config)
