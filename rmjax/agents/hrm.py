"""Tabular hierarchical RL over reward machines (HRM; the original code's
``HierarchicalRMWrapper`` and tabular ``hrm`` agent), on the ``hierarchical`` driver
(:func:`rmjax.train.drivers.make_hierarchical`).

One option per RM edge, each a Q-table learnt off-policy from every step with the RM's
pseudo-reward; a semi-MDP controller chooses among the current RM state's options. The
shared parts (options, targets, the epsilon-greedy option choice) are
:mod:`rmjax.agents.hrm_options`; the deep variant is :mod:`rmjax.agents.hrm_deep`. The options,
rewards, controller, defaults and the original's readings: docs/learners.md, "HRM" and
"Module notes: hrm".
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from rmjax.agents.base import Learner, LearnerSpec, Sizes, all_finite
from rmjax.agents.hrm_options import (Options, choose_option, controller_reward,  # noqa: F401
                                     masked_max, option_targets, rm_options)
from rmjax.agents.qlearning import TABULAR_RUN_DEFAULTS
from rmjax.rm.compiled import CompiledRM


@struct.dataclass
class HRMConfig:
    """HRM's settings (the ``hrm`` table)."""

    lr: Any = 0.5  # option Q-tables
    controller_lr: Any = 0.5  # the original's hrl_lr
    epsilon: Any = 0.1  # both levels
    gamma: Any = 0.9
    init_value: Any = 2.0  # the original's q_init (hrm/defaults.py), both tables
    r_min: Any = 0.0
    r_max: Any = 1.0
    use_self_loops: bool = struct.field(pytree_node=False, default=False)

    @classmethod
    def make(cls, **values) -> "HRMConfig":
        cfg = cls(**values)
        if not isinstance(cfg.use_self_loops, bool):
            raise ValueError(f"use_self_loops must be true or false, got {cfg.use_self_loops!r}")
        out = {}
        for name in ("lr", "controller_lr", "epsilon", "gamma", "init_value", "r_min", "r_max"):
            v = getattr(cfg, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"{name} must be a number, got {v!r}")
            out[name] = jnp.float32(v)
        for name in ("lr", "controller_lr", "epsilon"):
            if not 0.0 <= float(getattr(cfg, name)) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(cfg, name)}")
        if not 0.0 <= float(cfg.gamma) <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {cfg.gamma}")
        return cls(**out, use_self_loops=cfg.use_self_loops)


@struct.dataclass
class HRMState:
    q_options: jax.Array  # f32[cells * O, A]
    q_controller: jax.Array  # f32[cells * U, O] (invalid options never read)
    config: HRMConfig
    updates: jax.Array  # int32: option rows applied


class ActingState(NamedTuple):
    """Per environment: the running option (-1: none) and its SMDP bookkeeping."""

    option: jax.Array  # int32[N]
    start: jax.Array  # int32[N]: controller state (cell * U + u) where it started
    ret: jax.Array  # f32[N]: discounted reward so far
    steps: jax.Array  # int32[N]: steps so far


def option_rows(transition: dict, action, rm: CompiledRM, opts: Options, cfg: HRMConfig,
                shaping: bool = False):
    """The option rows of one step: ``(s, a, r, s2, done, valid)``, each ``[O]``; ``s`` and
    ``s2`` are option-table indices ``cell * O + o``."""
    from rmjax.experience import cell_index

    O = opts.u1.shape[0]
    r, done, valid = option_targets(transition, rm, opts, cfg, shaping)
    o = jnp.arange(O, dtype=jnp.int32)
    s = cell_index(transition["obs_env"]) * O + o
    s2 = cell_index(transition["next_obs_env"]) * O + o
    a = jnp.broadcast_to(jnp.asarray(action, jnp.int32), (O,))
    return s, a, r, s2, done, valid


def build(options: dict, sizes: Sizes, *, rm: CompiledRM | None = None,
          shaping: bool = False) -> Learner:
    """Tabular HRM for the RM ``rm`` (with the run's RS potential) over ``sizes.obs_size``
    product states (``cells * U``) and ``sizes.num_actions`` actions."""
    if rm is None:
        raise ValueError("HRM is built with the task's reward machine (the hierarchical driver)")
    options = dict(options)
    options.pop("kind", None)
    deep_only = sorted(set(options) - {f.name for f in dataclasses.fields(HRMConfig)})
    if deep_only:
        raise ValueError(f"{', '.join(deep_only)}: deep HRM settings (this run is tabular HRM; "
                         "hrm.kind = \"deep\" picks deep HRM)")
    cfg = HRMConfig.make(**options)
    opts = rm_options(rm, cfg.use_self_loops)
    U, O, A = rm.num_states, int(opts.u1.shape[0]), int(sizes.num_actions)
    cells = int(sizes.obs_size) // U
    valid_j = jnp.asarray(opts.valid)
    u1_j = jnp.asarray(opts.u1)

    def init(key):
        del key
        return HRMState(
            q_options=jnp.full((cells * O, A), 1.0, jnp.float32) * cfg.init_value,
            q_controller=jnp.full((cells * U, O), 1.0, jnp.float32) * cfg.init_value,
            config=cfg, updates=jnp.int32(0))

    def init_actor_state(state, key, num_envs):
        return ActingState(jnp.full(num_envs, -1, jnp.int32), jnp.zeros(num_envs, jnp.int32),
                           jnp.zeros(num_envs, jnp.float32), jnp.zeros(num_envs, jnp.int32))

    def act(state, obs, actor_state, key, explore):
        # obs: the product-state index cell * U + u (the experience layer's "index" view).
        obs = jnp.asarray(obs, jnp.int32)
        cell, u = obs // U, obs % U
        k_opt, k_act = jax.random.split(key)
        n = obs.shape[0]
        eps = state.config.epsilon
        greedy = explore is False
        eps = 0.0 if greedy else jnp.where(jnp.asarray(explore), eps, 0.0)
        chosen = jax.vmap(lambda q, v, k: choose_option(q, v, k, eps, not greedy))(
            state.q_controller[obs], valid_j[u], jax.random.split(k_opt, n))
        if actor_state is None:
            # Stateless greedy acting: the controller's greedy option at every step.
            option, new_actor = chosen, None
        else:
            # A new option where none runs, or where the RM left its start state (greedy
            # evaluation: nothing else clears it; training: learn_record already has).
            cur = actor_state.option
            need = (cur < 0) | (u1_j[jnp.maximum(cur, 0)] != u)
            option = jnp.where(need, chosen, cur)
            new_actor = ActingState(option, jnp.where(need, obs, actor_state.start),
                                    jnp.where(need, 0.0, actor_state.ret),
                                    jnp.where(need, 0, actor_state.steps))
        q_rows = state.q_options[cell * O + option]
        all_valid = jnp.ones((A,), bool)
        actions = jax.vmap(lambda q, k: choose_option(q, all_valid, k, eps))(
            q_rows, jax.random.split(k_act, n))
        return actions, new_actor

    def learn_record(state, actor_state, steps, key):
        del key
        c = state.config
        # The loop's record of one iteration: leading axes [K=1, N].
        first = lambda x: x[0]  # noqa: E731
        tr = jax.tree.map(first, steps["transition"])
        action, reward = steps["action"][0], steps["reward"][0]

        # -- options: every valid option's row, option order within an env, envs in order ----
        s, a, r, s2, done, valid = jax.vmap(
            lambda t, act_: option_rows(t, act_, rm, opts, c, shaping))(tr, action)
        flat = lambda x: x.reshape(-1)  # noqa: E731

        def option_update(q, row):
            s_, a_, r_, s2_, d_, v_ = row
            td = r_ + c.gamma * jnp.where(d_, 0.0, jnp.max(q[s2_])) - q[s_, a_]
            return q.at[s_, a_].add(jnp.where(v_, c.lr * td, 0.0)), jnp.where(v_, td, 0.0)

        q_opt, td = jax.lax.scan(option_update, state.q_options,
                                 tuple(map(flat, (s, a, r, s2, done, valid))))

        # -- controller: the step's reward goes to each env's option; SMDP update at its end --
        from rmjax.experience import cell_index, replay

        u, un = tr["rm_state"], tr["next_rm_state"]
        terminated = tr["terminated"]
        r_c = controller_reward(reward, u, un, terminated, rm, c.gamma, shaping)
        ret = actor_state.ret + c.gamma ** actor_state.steps.astype(jnp.float32) * r_c
        k = actor_state.steps + 1
        ends = (un != u) | terminated | tr["truncated"]
        u_next = jnp.minimum(un, U - 1)
        s_next = cell_index(tr["next_obs_env"]) * U + u_next
        # a host env's dropped step ends the option, but its SMDP row is no experience
        real = replay.real_steps(tr)
        learn_end = ends if real is None else ends & real

        def controller_update(qc, row):
            start, o, ret_, k_, s2_, u2_, term_, end_ = row
            boot = masked_max(qc[s2_], valid_j[u2_])
            target = ret_ + jnp.where(term_, 0.0, c.gamma ** k_.astype(jnp.float32) * boot)
            td = target - qc[start, o]
            return qc.at[start, o].add(jnp.where(end_, c.controller_lr * td, 0.0)), \
                jnp.where(end_, jnp.abs(td), 0.0)

        q_ctrl, td_c = jax.lax.scan(controller_update, state.q_controller,
                                    (actor_state.start, actor_state.option, ret, k, s_next,
                                     u_next, terminated, learn_end))
        new_actor = ActingState(jnp.where(ends, -1, actor_state.option), actor_state.start,
                                jnp.where(ends, 0.0, ret), jnp.where(ends, 0, k))
        n_rows = jnp.maximum(jnp.sum(valid), 1)
        metrics = {"option_td_abs_mean": jnp.sum(jnp.abs(td)) / n_rows,
                   "option_rows": jnp.sum(valid).astype(jnp.float32),
                   "controller_updates": jnp.sum(learn_end).astype(jnp.float32),
                   "controller_td_abs_mean": jnp.sum(td_c) / jnp.maximum(jnp.sum(learn_end),
                                                                         1)}
        new = state.replace(q_options=q_opt, q_controller=q_ctrl,
                            updates=state.updates + jnp.sum(valid).astype(jnp.int32))
        return new, new_actor, metrics

    def no_update(state, batch, key):
        raise TypeError("hrm learns through learn_record (the hierarchical driver)")

    info = {"hrm": {**{k: float(getattr(cfg, k)) for k in
                       ("lr", "controller_lr", "epsilon", "gamma", "init_value", "r_min",
                        "r_max")},
                    "use_self_loops": cfg.use_self_loops, "shaping": bool(shaping),
                    "options": [[int(a_), int(b_)] for a_, b_ in zip(opts.u1, opts.u2)]}}
    return Learner(init=init, act=act, update=no_update, gamma=cfg.gamma,
                   init_actor_state=init_actor_state,
                   is_finite=lambda st: all_finite((st.q_options, st.q_controller)),
                   learn_record=learn_record, info=info)


KINDS = ("auto", "tabular", "deep")


def kind_for(own: LearnerSpec | None, space: str | None, table: dict) -> str:
    """``"tabular"`` or ``"deep"``: ``hrm.kind`` when it is set, else (``auto``) deep for
    continuous actions and for tasks whose own learner ``own`` (the driver looks it up; None:
    no task or an unknown one) is a network learner (water), tabular for the grid worlds
    (office, craft: a tabular default learner) and for discrete-action tasks of unknown
    kind."""
    kind = table.get("kind", "auto")
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if kind != "auto":
        return kind
    if own is not None and own.name != "hrm":
        if space is None:
            space = own.action_spaces[0]
        if space == "discrete":
            return "tabular" if own.obs_kind == "index" else "deep"
    return "deep" if space == "continuous" else "tabular"


def variant(own: LearnerSpec | None, space: str | None, table: dict) -> LearnerSpec:
    """The HRM spec a run uses (:func:`kind_for`; ``own``: the task's own learner's spec):
    tabular (this module) or deep (:mod:`rmjax.agents.hrm_deep`), whose run defaults follow
    the action space."""
    if kind_for(own, space, table) == "tabular":
        return TABULAR
    from rmjax.agents import dqn, ddpg, hrm_deep

    if space is None and own is not None:
        space = own.action_spaces[0]
    base = ddpg.LEARNER if space == "continuous" else dqn.LEARNER
    defaults = {k: v for k, v in base.task_defaults.items() if k not in ("ddpg", "dqn")}
    defaults.update(steps_per_iteration=1, updates_per_iteration=1, hrm={})
    return dataclasses.replace(
        LEARNER, build=hrm_deep.build, obs_kind="vector", variant=None,
        action_spaces=("continuous",) if space == "continuous" else ("discrete",),
        task_defaults=defaults)


LEARNER = LearnerSpec(
    name="hrm", table="hrm", config_cls=HRMConfig, build=build,
    action_spaces=("discrete", "continuous"), driver="hierarchical", obs_kind="index",
    schedule=(1, 1), variant=variant,
    extra_keys=("kind", "buffer_size", "scale_with_options", "options", "controller"),
    export_note="its options and controller act through a per-episode option",
    # The tabular tasks' run settings, as Q-learning's (SPEC 2.3).
    task_defaults={**TABULAR_RUN_DEFAULTS, "hrm": {}})

TABULAR = dataclasses.replace(LEARNER, action_spaces=("discrete",), variant=None)
