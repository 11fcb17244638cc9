"""Learner adapters: one interface the training loop drives, whatever the learner.

An adapter owns the learner's data path (replay buffer for DDPG, the just-collected steps for
online tabular Q-learning) so the loop stays generic:

- ``init(key) -> state``
- ``act(state, obs_env [N, ...], rm_state [N], key, explore) -> actions [N, ...]``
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


@dataclasses.dataclass(frozen=True)
class LearnerAdapter:
    name: str
    init: Callable[[jax.Array], Any]
    act: Callable[..., jax.Array]
    learn: Callable[[Any, dict, jax.Array], tuple[Any, dict]]
    is_finite: Callable[[Any], jax.Array]
    steps_per_iteration: int
    updates_per_iteration: int
    info: dict = dataclasses.field(default_factory=dict)  # static facts for the run record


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
    rcfg = replay.ReplayConfig(mode=config.replay_mode, capacity=config.replay_capacity,
                               batch_size=dcfg.batch_size,
                               scale_with_rm_states=config.scale_with_rm_states)
    sizes = replay.effective_sizes(rcfg, U, algo)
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
                          example_action=example_action, algo=algo)
        return state, buf

    def act(lstate, obs_env, rm_state, key, explore):
        state, _ = lstate
        return ddpg.act(state, network_input(rm_state, obs_env, U), key, explore)

    def learn(lstate, steps, key):
        state, buf = lstate
        tr = steps["transition"]
        if dcfg.normalize_obs:
            obs = network_input(tr["rm_state"], tr["obs_env"], U)
            state = ddpg.update_obs_normaliser(state, obs.reshape(-1, obs.shape[-1]))
        buf = replay.add_steps(buf, tr, steps["crm"], steps["action"], rm)
        k_noise, k_perturb, k_updates = jax.random.split(key, 3)
        if dcfg.noise_type == "adaptive-param":
            probe = replay.sample(buf, k_noise, sizes["batch_size"], rm, algo)
            obs_probe = network_input(probe.rm_state, probe.obs_env, U)
            state, _ = ddpg.adapt_param_noise(state, obs_probe, k_noise)
            state = ddpg.perturb_actor(state, k_perturb)

        def one_update(state, k):
            k_sample, k_update = jax.random.split(k)
            batch = replay.sample(buf, k_sample, sizes["batch_size"], rm_for_sampling, algo,
                                  shaping_gamma=shaping_gamma)
            return ddpg.update(state, batch, k_update, U)

        if M > 0:
            state, metrics = jax.lax.scan(one_update, state, jax.random.split(k_updates, M))
            metrics = jax.tree.map(jnp.mean, metrics)
        else:
            metrics = {}
        return (state, buf), metrics

    def is_finite(lstate):
        state, _ = lstate
        return _all_finite((state.actor_params, state.critic_params))

    return LearnerAdapter("ddpg", init, act, learn, is_finite, K, M, info={
        "replay": dict(sizes, mode=rcfg.mode),
        "ddpg": {f.name: getattr(dcfg, f.name) for f in dataclasses.fields(dcfg)},
    })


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

    def act(state, obs_env, rm_state, key, explore):
        keys = jax.random.split(key, obs_env.shape[0])
        return jax.vmap(lambda o, u, k: qlearning.act(state, o, u, k, explore))(
            obs_env, rm_state, keys)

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
