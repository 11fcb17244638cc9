"""Learner adapters: one interface the training loop drives, whatever the learner.

An adapter owns the learner's data path (replay buffer for DDPG, the just-collected steps for
online tabular Q-learning) so the loop stays generic:

- ``init(key) -> state``
- ``init_actor_state(state, key, N) -> actor_state``: what acting keeps per environment
  between steps (DDPG with parameter noise: each env's perturbed actor; ``()`` otherwise).
- ``act(state, obs_env [N, ...], rm_state [N], actor_state, key, explore)
  -> (actions [N, ...], actor_state)``; greedy acting (``explore=False``) needs no actor
  state (pass ``None``).
- ``end_episodes(state, actor_state, ended bool[N]) -> actor_state``: called after every step
  with the environments whose episode just ended (DDPG: their next perturbed actor).
- ``learn(state, steps, key) -> (state, metrics)`` where ``steps`` holds what the product
  wrapper recorded over one iteration (``transition``, ``crm``, ``action``, ``reward``; leading
  axes ``[K, N]``).
- ``is_finite(state) -> bool``: no NaN/inf in the parameters.

The algorithm decides which rows a learner sees: ``cpb`` the real row, ``crm`` all
counterfactual rows, ``rs``/``crm-rs`` the same with RM-potential shaping.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from rmjax.agents import ddpg, qlearning, replay
from rmjax.agents.experience import network_input
from rmjax.errors import UserError
from rmjax.rm.compile import RMTables, value_iteration
from rmjax.train.config import TrainConfig, check_learner_keys
from rmjax.train.defaults import learner_for

# Baselines' ``param_noise_adaption_interval``: adapt the noise before every 50th update.
PARAM_NOISE_ADAPTION_INTERVAL = 50


def _no_actor_state(state, key, num_envs):
    return ()


def _keep_actor_state(state, actor_state, ended):
    return actor_state


@dataclasses.dataclass(frozen=True)
class LearnerAdapter:
    name: str
    init: Callable[[jax.Array], Any]
    act: Callable[..., tuple[jax.Array, Any]]
    learn: Callable[[Any, dict, jax.Array], tuple[Any, dict]]
    is_finite: Callable[[Any], jax.Array]
    steps_per_iteration: int
    updates_per_iteration: int
    info: dict = dataclasses.field(default_factory=dict)  # static facts for the run record
    init_actor_state: Callable[[Any, jax.Array, int], Any] = _no_actor_state
    end_episodes: Callable[[Any, Any, jax.Array], Any] = _keep_actor_state


def _all_finite(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)
              if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.bool_(True)


def _learner_options(config: TrainConfig, table: str) -> dict:
    values = dict(getattr(config, table))
    check_learner_keys(table, values, "config")  # also for configs built without resolve_config
    return values


def _base_algo(algo: str) -> str:
    return "crm" if algo in ("crm", "crm-rs") else "cpb"


def rs_potential(env, config: TrainConfig) -> jax.Array:
    """The RS potential ``Phi = V`` of the task's RM for ``config.gamma_rs`` (SPEC 1.2)."""
    rm = env.rm
    tables = RMTables(np.asarray(rm.next_state), np.asarray(rm.reward_const),
                      np.asarray(rm.reward_weights), np.asarray(rm.falls_off),
                      np.asarray(rm.is_terminal), np.asarray(rm.initial_states), rm.props,
                      rm.state_names, rm.feature_names)
    return jnp.asarray(value_iteration(tables, config.gamma_rs), jnp.float32)


def make_ddpg(config: TrainConfig, env) -> LearnerAdapter:
    opts = _learner_options(config, "ddpg")
    noise = opts.pop("noise", None)
    for key in ("hidden",):
        if key in opts:
            opts[key] = tuple(opts[key])
    if noise is not None:
        try:
            dcfg = ddpg.DDPGConfig.from_noise_string(str(noise), **opts)
        except ValueError as exc:
            raise UserError(f"ddpg.noise: {exc}") from None
    else:
        try:
            dcfg = ddpg.DDPGConfig(**opts)
        except (ValueError, TypeError) as exc:
            raise UserError(f"ddpg: {exc}") from None
    rm = env.rm
    U = rm.num_states
    algo = _base_algo(config.algo)
    # The reachability filter concerns counterfactual rows only (the real row is reachable).
    reachable_only = config.crm_reachable_only and algo == "crm"
    rcfg = replay.ReplayConfig(mode=config.replay_mode, capacity=config.replay_capacity,
                               batch_size=dcfg.batch_size,
                               scale_with_rm_states=config.scale_with_rm_states,
                               crm_reachable_only=reachable_only)
    sizes = replay.effective_sizes(rcfg, U, algo)
    batch_size = sizes["batch_size"]
    param_noise = dcfg.noise_type == "adaptive-param"
    K = config.steps_per_iteration or 100
    M = 50 if config.updates_per_iteration is None else config.updates_per_iteration
    shaping_gamma = dcfg.gamma if config.uses_shaping else None
    potential = rs_potential(env, config)
    rm_for_sampling = rm.replace(potential=potential)

    example = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).info["transition"]
    example_action = jax.ShapeDtypeStruct((env.action_size,), jnp.float32)

    def init(key):
        state = ddpg.init(key, dcfg, env.observation_size, env.action_size)
        buf = replay.init(rcfg.mode, sizes["capacity_steps"], example, rm,
                          example_action=example_action, algo=algo,
                          crm_reachable_only=reachable_only)
        return state, buf

    def init_actor_state(lstate, key, num_envs):
        if not param_noise:
            return ()
        return ddpg.init_perturbed_actors(lstate[0], key, num_envs)

    def act(lstate, obs_env, rm_state, actor_state, key, explore):
        state, _ = lstate
        perturbed = actor_state if (param_noise and explore is not False) else None
        action = ddpg.act(state, network_input(rm_state, obs_env, U), key, explore, perturbed)
        return action, actor_state

    def end_episodes(lstate, actor_state, ended):
        if not param_noise:
            return actor_state
        return ddpg.redraw_perturbed_actors(lstate[0], actor_state, ended)

    def stored_inputs(tr):
        """The network inputs of the rows the rows layout stores, and which of them count."""
        if algo == "cpb":
            return network_input(tr["rm_state"], tr["obs_env"], U), None
        lead = tr["obs_env"].shape[:-1]
        obs_env = jnp.broadcast_to(tr["obs_env"][..., None, :],
                                   lead + (U, tr["obs_env"].shape[-1]))
        states = jnp.broadcast_to(jnp.arange(U, dtype=jnp.int32), lead + (U,))
        inputs = network_input(states, obs_env, U)  # [..., U, D]: every row u of every step
        return inputs, (tr["crm_valid"] if reachable_only else None)

    def adapt_param_noise(state, buf, index, key):
        # Baselines: once the memory holds a batch (``nb_entries >= batch_size``).
        k_probe, k_adapt = jax.random.split(key)
        probe = replay.sample(buf, k_probe, batch_size, rm, algo, index=index)
        adapted, _ = ddpg.adapt_param_noise(
            state, network_input(probe.rm_state, probe.obs_env, U), k_adapt)
        ready = replay.num_rows(buf, rm, algo, index=index) >= batch_size
        return state.replace(param_noise_stddev=jnp.where(
            ready, adapted.param_noise_stddev, state.param_noise_stddev))

    def learn(lstate, steps, key):
        state, buf = lstate
        tr = steps["transition"]
        if dcfg.normalize_obs:
            state = ddpg.update_obs_normaliser(state, *stored_inputs(tr))
        buf = replay.add_steps(buf, tr, steps["crm"], steps["action"], rm)
        # Ground-mode sampling over valid (step, state) pairs: index the buffer once for all
        # the batches drawn from it this iteration.
        index = replay.row_index(buf) if replay.uses_row_index(buf, algo) else None

        def one_update(state, k):
            k_sample, k_update = jax.random.split(k)
            batch = replay.sample(buf, k_sample, batch_size, rm_for_sampling, algo,
                                  shaping_gamma=shaping_gamma, index=index)
            return ddpg.update(state, batch, k_update, U)

        def adapt_then_update(state, key, n):
            # One Baselines adaption interval: adapt (before update t % 50 == 0), then n updates.
            k_adapt, k_updates = jax.random.split(key)
            if param_noise:
                state = adapt_param_noise(state, buf, index, k_adapt)
            return jax.lax.scan(one_update, state, jax.random.split(k_updates, n))

        full, rest = divmod(M, PARAM_NOISE_ADAPTION_INTERVAL)
        k_full, k_rest = jax.random.split(key)
        metrics = []
        if full:
            state, m = jax.lax.scan(
                lambda s, k: adapt_then_update(s, k, PARAM_NOISE_ADAPTION_INTERVAL), state,
                jax.random.split(k_full, full))
            metrics.append(jax.tree.map(lambda x: x.reshape(-1), m))
        if rest:
            state, m = adapt_then_update(state, k_rest, rest)
            metrics.append(m)
        metrics = (jax.tree.map(lambda *xs: jnp.mean(jnp.concatenate(xs)), *metrics)
                   if metrics else {})
        return (state, buf), metrics

    def is_finite(lstate):
        state, _ = lstate
        return _all_finite((state.actor_params, state.critic_params))

    return LearnerAdapter("ddpg", init, act, learn, is_finite, K, M, info={
        "replay": dict(sizes, mode=rcfg.mode, crm_reachable_only=reachable_only),
        "ddpg": {f.name: getattr(dcfg, f.name) for f in dataclasses.fields(dcfg)},
    }, init_actor_state=init_actor_state, end_episodes=end_episodes)


def make_qlearning(config: TrainConfig, env) -> LearnerAdapter:
    opts = _learner_options(config, "qlearning")
    qcfg = qlearning.QConfig.make(**opts)
    spec = qlearning.TabularSpec.from_env(env)
    rm = env.rm.replace(potential=rs_potential(env, config))
    K = config.steps_per_iteration or 1
    M = 1 if config.updates_per_iteration is None else config.updates_per_iteration
    if M != 1:
        raise UserError("updates_per_iteration: tabular Q-learning learns online from every "
                        f"step (expected 1, got {M})")

    def init(key):
        return qlearning.init(key, spec, qcfg)

    def act(state, obs_env, rm_state, actor_state, key, explore):
        keys = jax.random.split(key, obs_env.shape[0])
        return jax.vmap(lambda o, u, k: qlearning.act(state, o, u, k, explore))(
            obs_env, rm_state, keys), actor_state

    def rows_of_step(tr, crm, action, reward):
        return qlearning.make_rows(config.algo, tr, crm, action, reward, rm, qcfg.gamma)

    def learn(state, steps, key):
        # [K, N] steps -> rows in time order (env-major within a step), applied sequentially.
        rows = jax.vmap(jax.vmap(rows_of_step))(steps["transition"], steps["crm"],
                                                steps["action"], steps["reward"])
        state, metrics = qlearning.update(state, rows, key)
        return state, metrics._asdict()

    return LearnerAdapter("qlearning", init, act, learn, lambda s: _all_finite(s.q), K, M,
                          info={"qlearning": {k: float(getattr(qcfg, k)) for k in
                                              ("lr", "epsilon", "gamma", "init_value")}})


def make_learner(config: TrainConfig, env) -> LearnerAdapter:
    kind = learner_for(config.env)
    if kind == "qlearning":
        if config.ddpg:
            raise UserError(f"ddpg.* settings do not apply to {config.env} (tabular Q-learning)")
        return make_qlearning(config, env)
    if config.qlearning:
        raise UserError(f"qlearning.* settings do not apply to {config.env} (DDPG)")
    return make_ddpg(config, env)
