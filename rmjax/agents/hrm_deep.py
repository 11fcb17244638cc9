"""Deep hierarchical RL over reward machines (deep HRM; the original reward_machines code's
``dhrm``), on the hierarchical driver (:func:`rmjax.train.drivers.make_hierarchical`). The
tabular learner and the option definitions are :mod:`rmjax.agents.hrm`; ``--learner hrm``
picks this one by the task (:func:`rmjax.agents.hrm.variant`, ``hrm.kind``).

**Options** are :func:`rmjax.agents.hrm.rm_options` (one per RM edge ``u1 -> u2``; self-loops
only with ``use_self_loops``). One options learner serves them all: its input is the
environment observation ``++ one_hot(option, O)``. For discrete actions it is a DQN
(:mod:`rmjax.agents.dqn`'s learner as it is, built over ``D + O`` inputs and the task's
actions), for continuous actions a DDPG (:mod:`rmjax.agents.ddpg`'s learner, Gaussian action
noise; parameter noise is not supported here). The ``hrm.options`` table is that learner's
table, over the defaults below.

**Option experience** (:func:`rmjax.agents.hrm.option_targets`, shared with tabular HRM):
every step gives one row per option whose start state ``u1`` is reachable (the CRM filter,
``crm_valid``): reward ``R(u1, label)`` (RS-shaped under ``--algo rs``) ``+ r_max`` if the
edge was taken, ``+ r_min`` if the option ended any other way; done when the environment
ended or the RM left ``u1``. The rows go to the options replay (a ring of
``buffer_size`` rows); each step then makes one update of the options learner on a uniform
batch of its ``batch_size``, once the options replay holds a batch and (DQN) the run has
stored its ``learning_starts`` environment steps.

**Controller**: a DQN network (:func:`rmjax.agents.dqn.make_network`) over the environment
observation ``++ one_hot(RM state)`` with one output per option, choosing epsilon-greedily
(fixed ``controller.epsilon``) among the options valid in the current RM state (the others
masked out of every choice and max). An option runs until the RM state changes or the
episode ends; then the controller stores the semi-MDP transition ``(s, o, R, k, s')`` with
``R`` the discounted sum of the real (under RS, shaped) rewards over the option's ``k``
steps, and trains on uniform batches of its own replay with the target
``R + gamma^k * max_{o' valid at s'} Q'(s', o')`` (no bootstrap when the episode terminated;
a time limit bootstraps), Huber loss, per-tensor gradient clipping 10, Adam, the target
network copied every ``target_update_every`` updates (one update per environment step once
its replay holds a batch and ``learning_starts`` environment steps were stored). The running
option of each environment, the controller input it started from, and the discounted reward
and steps so far are the actor state (:class:`DeepActingState`), with the options learner's
own acting state.

Defaults (the original ``dhrm/defaults.py`` and the tasks' run scripts): discrete actions
(water): options DQN 3 x 1024 as CRM's (:data:`rmjax.agents.dqn.WATER`) with final epsilon
0.02, controller 2 x 256, lr 1e-3, epsilon 0.05, buffer 50k, batch 32, learning starts 100,
target update 100, gamma 0.9, options buffer 50k rows; continuous actions (cheetah): options
DDPG 2 x 256, batch 100, no observation normalisation, Gaussian noise 0.2, options buffer
1M rows, controller 2 x 64, lr 1e-3, epsilon 0.1 (buffer, batch, learning starts and target
update as water's), gamma 0.99. ``r_min`` 0 and ``r_max`` 1 (the cheetah runs of the paper
use ``r_max = 1000``: set ``hrm.r_max``). One options update and one controller update per
environment step (the hierarchical driver's schedule: one step per iteration).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from rmjax.agents import dqn
from rmjax.agents.base import Learner, Sizes, Transition, all_finite
from rmjax.agents.hrm import _choose, option_targets, rm_options
from rmjax.rm.compiled import CompiledRM

DISCRETE_OPTIONS = {**dqn.WATER, "exploration_final_eps": 0.02}
CONTINUOUS_OPTIONS = {"hidden": [256, 256], "batch_size": 100, "normalize_obs": False}
CONTROLLER = {"hidden": [256, 256], "lr": 1e-3, "epsilon": 0.05, "buffer_size": 50_000,
              "batch_size": 32, "learning_starts": 100, "target_update_every": 100}
CONTINUOUS_CONTROLLER = {**CONTROLLER, "hidden": [64, 64], "epsilon": 0.1}
KEYS = ("kind", "gamma", "r_min", "r_max", "use_self_loops", "buffer_size", "options",
        "controller")
# The controller table: its acting and replay keys and a DQN's network and update keys (a
# conv ``torso`` over frames, ``reward_scale``, ...; not the DQN's own exploration and replay).
CONTROLLER_KEYS = tuple(CONTROLLER) + tuple(
    f.name for f in dataclasses.fields(dqn.DQNConfig)
    if f.name not in CONTROLLER and f.name not in (
        "gamma", "double", "prioritized", "alpha", "beta0", "eps", "exploration",
        "exploration_fraction", "exploration_initial_eps", "exploration_final_eps"))


@dataclasses.dataclass(frozen=True)
class DeepHRMConfig:
    """The ``hrm`` table of deep HRM (defaults by the action space: see the module doc)."""

    gamma: float
    r_min: float
    r_max: float
    use_self_loops: bool
    buffer_size: int  # options replay, rows
    options: dict  # the options learner's table (dqn or ddpg keys)
    controller: dict
    continuous: bool

    @classmethod
    def make(cls, values: dict, continuous: bool) -> "DeepHRMConfig":
        values = dict(values)
        values.pop("kind", None)
        bad = sorted(set(values) - set(KEYS))
        if bad:
            raise ValueError(f"{', '.join(bad)}: tabular HRM settings; deep HRM's keys are "
                             f"{', '.join(KEYS)}")
        gamma = values.get("gamma", 0.99 if continuous else 0.9)
        for k, v in (("gamma", gamma), ("r_min", values.get("r_min", 0.0)),
                     ("r_max", values.get("r_max", 1.0))):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{k} must be a number, got {v!r}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        loops = values.get("use_self_loops", False)
        if not isinstance(loops, bool):
            raise ValueError(f"use_self_loops must be true or false, got {loops!r}")
        size = values.get("buffer_size", 1_000_000 if continuous else 50_000)
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ValueError(f"buffer_size must be an integer >= 1, got {size!r}")
        tables = {}
        for name in ("options", "controller"):
            t = values.get(name, {})
            if not isinstance(t, dict):
                raise ValueError(f"{name} must be a table, got {t!r}")
            tables[name] = dict(t)
        if "gamma" in tables["options"] or "gamma" in tables["controller"]:
            raise ValueError("the discount is hrm.gamma (both levels), not options.gamma or "
                             "controller.gamma")
        base = CONTINUOUS_OPTIONS if continuous else DISCRETE_OPTIONS
        opts = {**base, **tables["options"], "gamma": float(gamma)}
        ctrl = {**(CONTINUOUS_CONTROLLER if continuous else CONTROLLER), **tables["controller"]}
        bad = sorted(set(ctrl) - set(CONTROLLER_KEYS))
        if bad:
            raise ValueError(f"unknown controller key(s) {', '.join(bad)} (valid: "
                             f"{', '.join(CONTROLLER_KEYS)})")
        eps = ctrl["epsilon"]
        if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not 0 <= eps <= 1:
            raise ValueError(f"controller.epsilon must be in [0, 1], got {eps!r}")
        size = ctrl["buffer_size"]
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ValueError(f"controller.buffer_size must be an integer >= 1, got {size!r}")
        return cls(float(gamma), float(values.get("r_min", 0.0)),
                   float(values.get("r_max", 1.0)), loops, size, opts, ctrl, continuous)

    def controller_dqn(self) -> dqn.DQNConfig:
        """The controller's network and update settings (a :class:`~rmjax.agents.dqn.DQNConfig`)."""
        c = {k: v for k, v in self.controller.items() if k not in ("epsilon", "buffer_size")}
        return dqn.DQNConfig(**c, gamma=self.gamma)


# -- a uniform ring replay of rows (any pytree of [C, ...] arrays) ------------------------------
class Ring(NamedTuple):
    data: Any
    ptr: jax.Array  # int32: next write position
    size: jax.Array  # int32: rows held


def ring_init(example: Any, capacity: int) -> Ring:
    data = jax.tree.map(lambda x: jnp.zeros((capacity,) + tuple(jnp.shape(x)),
                                            jnp.asarray(x).dtype), example)
    return Ring(data, jnp.int32(0), jnp.int32(0))


def ring_add(ring: Ring, rows: Any, valid: jax.Array) -> Ring:
    """Append the ``valid`` rows of ``rows`` (leading axis ``n``) in order, overwriting the
    oldest when full."""
    capacity = jax.tree.leaves(ring.data)[0].shape[0]
    valid = valid.reshape(-1)
    pos = ring.ptr + jnp.cumsum(valid.astype(jnp.int32)) - 1
    idx = jnp.where(valid, pos % capacity, capacity)  # invalid rows: out of range, dropped
    data = jax.tree.map(lambda d, r: d.at[idx].set(r.astype(d.dtype), mode="drop"),
                        ring.data, rows)
    n = jnp.sum(valid.astype(jnp.int32))
    return Ring(data, (ring.ptr + n) % capacity, jnp.minimum(ring.size + n, capacity))


def ring_sample(ring: Ring, key: jax.Array, n: int) -> Any:
    idx = jax.random.randint(key, (n,), 0, jnp.maximum(ring.size, 1))
    return jax.tree.map(lambda d: d[idx], ring.data)


# -- state --------------------------------------------------------------------------------------
class DeepHRMState(NamedTuple):
    options: Any  # the options learner's state (DQNState or DDPGState)
    controller: dqn.DQNState
    option_replay: Ring
    controller_replay: Ring
    env_steps: jax.Array  # int32: environment steps learnt from


class DeepActingState(NamedTuple):
    """Per environment: the running option (-1: none), the controller input where it started,
    the discounted reward and steps so far; and the options learner's acting state."""

    option: jax.Array  # int32[N]
    start: jax.Array  # f32[N, D + U]
    ret: jax.Array  # f32[N]
    steps: jax.Array  # int32[N]
    inner: Any


def controller_update(state: dqn.DQNState, batch: dict, valid_next: jax.Array,
                      cfg: dqn.DQNConfig, net) -> tuple[dqn.DQNState, dict]:
    """One semi-MDP DQN step: target ``reward_scale R + gamma^k (1 - terminal) max_{valid o'}
    Q'(s', o')``."""
    q_next = net.apply(state.target_params, batch["next_obs"])
    q_next = jnp.max(jnp.where(valid_next, q_next, -jnp.inf), axis=-1)
    disc = cfg.gamma ** batch["k"].astype(jnp.float32)
    y = cfg.reward_scale * batch["ret"] + jnp.where(batch["terminal"], 0.0, disc * q_next)
    y = jax.lax.stop_gradient(y)
    option = batch["option"]

    def loss_fn(params):
        q = net.apply(params, batch["obs"])
        q_sa = jnp.take_along_axis(q, option[:, None], axis=-1)[:, 0]
        td = q_sa - y
        return jnp.mean(dqn.row_loss(td, cfg)), (td, q_sa)

    (loss, (td, q_sa)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    if cfg.grad_norm_clip is not None:
        grads = dqn.clip_by_norm(grads, cfg.grad_norm_clip)
    upd, opt_state = dqn._adam().update(grads, state.opt_state)
    params = jax.tree.map(lambda p, u: p - cfg.lr * u, state.params, upd)
    updates = state.updates + 1
    refresh = updates % cfg.target_update_every == 0
    target = jax.tree.map(lambda o, t: jnp.where(refresh, o, t), params, state.target_params)
    new = state._replace(params=params, target_params=target, opt_state=opt_state,
                         updates=updates)
    return new, {"controller_loss": loss, "controller_td_abs_mean": jnp.mean(jnp.abs(td)),
                 "controller_q_mean": jnp.mean(q_sa)}


def _keep_if(ready, new, old):
    return jax.tree.map(lambda n, o: jnp.where(ready, n, o), new, old)


def build(options: dict, sizes: Sizes, *, rm: CompiledRM | None = None,
          shaping: bool = False) -> Learner:
    """Deep HRM for the RM ``rm`` over network inputs ``obs_env ++ one_hot(u)`` of
    ``sizes.obs_size`` and the task's actions (``sizes.num_actions``: DQN options; else
    ``sizes.action_size`` continuous: DDPG options)."""
    from rmjax.agents import ddpg

    if rm is None:
        raise ValueError("HRM is built with the task's reward machine (the hierarchical driver)")
    continuous = not sizes.num_actions
    cfg = DeepHRMConfig.make(options, continuous)
    opts = rm_options(rm, cfg.use_self_loops)
    U, O = rm.num_states, int(opts.u1.shape[0])
    D = int(sizes.obs_size) - U
    valid_j, u1_j = jnp.asarray(opts.valid), jnp.asarray(opts.u1)
    targets_cfg = _Targets(jnp.float32(cfg.gamma), jnp.float32(cfg.r_min),
                           jnp.float32(cfg.r_max))
    opt_sizes = dataclasses.replace(sizes, obs_size=D + O)
    if continuous:
        if str(cfg.options.get("noise", cfg.options.get("noise_type", "normal"))).startswith(
                "adaptive-param"):
            raise ValueError("options: deep HRM's DDPG options explore with Gaussian action "
                             "noise (parameter noise is not supported)")
        inner = ddpg.build(cfg.options, opt_sizes)
    else:
        inner = dqn.build(cfg.options, opt_sizes)
    opt_starts = int(inner.learning_starts)
    opt_batch = int(inner.batch_size)
    ccfg = cfg.controller_dqn()
    cnet = dqn.make_network(ccfg, O)
    c_eps = jnp.float32(cfg.controller["epsilon"])
    c_batch, c_starts = int(ccfg.batch_size), int(ccfg.learning_starts)
    a_shape = (int(sizes.action_size),) if continuous else ()
    a_dtype = jnp.float32 if continuous else jnp.int32
    obs_dtype = jnp.dtype(sizes.obs_dtype)

    def init(key):
        k_opt, k_ctrl = jax.random.split(key)
        orow = {"obs": jnp.zeros((D,), obs_dtype), "option": jnp.int32(0),
                "action": jnp.zeros(a_shape, a_dtype), "reward": jnp.float32(0),
                "next_obs": jnp.zeros((D,), obs_dtype), "done": jnp.bool_(False)}
        crow = {"obs_env": jnp.zeros((D,), obs_dtype), "u": jnp.int32(0),
                "option": jnp.int32(0), "ret": jnp.float32(0), "k": jnp.int32(0),
                "next_obs_env": jnp.zeros((D,), obs_dtype), "next_u": jnp.int32(0),
                "terminal": jnp.bool_(False)}
        return DeepHRMState(inner.init(k_opt), dqn.init(k_ctrl, ccfg, D + U, O),
                            ring_init(orow, cfg.buffer_size),
                            ring_init(crow, int(cfg.controller["buffer_size"])), jnp.int32(0))

    def init_actor_state(state, key, num_envs):
        return DeepActingState(jnp.full(num_envs, -1, jnp.int32),
                               jnp.zeros((num_envs, D + U), jnp.float32),
                               jnp.zeros(num_envs, jnp.float32), jnp.zeros(num_envs, jnp.int32),
                               inner.init_actor_state(state.options, key, num_envs))

    def option_input(obs_env, option):
        return jnp.concatenate([jnp.asarray(obs_env, jnp.float32),
                                jax.nn.one_hot(option, O, dtype=jnp.float32)], -1)

    def controller_input(obs_env, u):
        return jnp.concatenate([jnp.asarray(obs_env, jnp.float32),
                                jax.nn.one_hot(u, U, dtype=jnp.float32)], -1)

    def act(state, obs, actor_state, key, explore):
        # obs: the controller input obs_env ++ one_hot(u) (the experience layer's vector view).
        obs = jnp.asarray(obs, jnp.float32)
        obs_env, u = obs[:, :D], jnp.argmax(obs[:, D:], axis=-1).astype(jnp.int32)
        k_opt, k_act = jax.random.split(key)
        n = obs.shape[0]
        greedy = explore is False
        eps = 0.0 if greedy else jnp.where(jnp.asarray(explore), c_eps, 0.0)
        q = cnet.apply(state.controller.params, obs)
        chosen = jax.vmap(lambda q_, v, k: _choose(q_, v, k, eps, not greedy))(
            q, valid_j[u], jax.random.split(k_opt, n))
        if actor_state is None:
            option, new_actor, inner_actor = chosen, None, None
        else:
            cur = actor_state.option
            need = (cur < 0) | (u1_j[jnp.maximum(cur, 0)] != u)
            option = jnp.where(need, chosen, cur)
            inner_actor = actor_state.inner
            new_actor = DeepActingState(option, jnp.where(need[:, None], obs, actor_state.start),
                                        jnp.where(need, 0.0, actor_state.ret),
                                        jnp.where(need, 0, actor_state.steps), inner_actor)
        actions, inner_actor = inner.act(state.options, option_input(obs_env, option),
                                         inner_actor, k_act, explore)
        if new_actor is not None:
            new_actor = new_actor._replace(inner=inner_actor)
        return actions, new_actor

    def learn_record(state, actor_state, steps, key):
        k_opt, k_ctrl, k_csample = jax.random.split(key, 3)
        tr = jax.tree.map(lambda x: x[0], steps["transition"])  # the loop's [K=1, N] record
        action, reward = steps["action"][0], steps["reward"][0]
        n = reward.shape[0]
        f32 = jnp.float32
        # stored in the environment's dtype (uint8 frames: 1/4 of float32), fed as float32
        obs_env = jnp.asarray(tr["obs_env"]).reshape(n, D).astype(obs_dtype)
        next_env = jnp.asarray(tr["next_obs_env"]).reshape(n, D).astype(obs_dtype)
        env_steps = state.env_steps + n
        opt_state = state.options
        if inner.count_steps is not None:
            opt_state = inner.count_steps(opt_state, n)

        # -- options: every reachable option's row, option order within an env ---------------
        r, done, valid = jax.vmap(lambda t: option_targets(t, rm, opts, targets_cfg,
                                                           shaping))(tr)  # [N, O]
        rows = {"obs": jnp.repeat(obs_env, O, axis=0),
                "option": jnp.tile(jnp.arange(O, dtype=jnp.int32), n),
                "action": jnp.repeat(jnp.asarray(action, a_dtype), O, axis=0),
                "reward": r.reshape(-1), "next_obs": jnp.repeat(next_env, O, axis=0),
                "done": done.reshape(-1)}
        if inner.observe is not None:
            opt_state = inner.observe(opt_state, option_input(rows["obs"], rows["option"]),
                                      valid.reshape(-1))
        oreplay = ring_add(state.option_replay, rows, valid.reshape(-1))
        b = ring_sample(oreplay, k_opt, opt_batch)
        batch = Transition(obs=option_input(b["obs"], b["option"]), action=b["action"],
                           reward=b["reward"], next_obs=option_input(b["next_obs"], b["option"]),
                           terminal=b["done"])
        new_opt, om = inner.update(opt_state, batch, jax.random.fold_in(k_opt, 1))
        o_ready = (oreplay.size >= opt_batch) & (env_steps >= opt_starts)
        opt_state = _keep_if(o_ready, new_opt, opt_state)

        # -- controller: the step's reward to each env's option; an SMDP row at its end ------
        u, un = tr["rm_state"], tr["next_rm_state"]
        terminated = tr["terminated"]
        r_c = reward
        if shaping:
            pot = rm.potential
            r_c = r_c + cfg.gamma * jnp.where(terminated, 0.0, pot[un]) - pot[u]
        ret = actor_state.ret + cfg.gamma ** actor_state.steps.astype(f32) * r_c
        k = actor_state.steps + 1
        ends = (un != u) | terminated | tr["truncated"]
        u_next = jnp.minimum(un, U - 1)
        start = actor_state.start  # the controller input obs_env ++ one_hot(u) at the start
        crow = {"obs_env": start[:, :D].astype(obs_dtype),
                "u": jnp.argmax(start[:, D:], axis=-1).astype(jnp.int32),
                "option": jnp.maximum(actor_state.option, 0), "ret": ret, "k": k,
                "next_obs_env": next_env, "next_u": u_next, "terminal": terminated}
        stored = ends & (actor_state.option >= 0)
        from rmjax.experience import replay

        real = replay.real_steps(tr)  # a host env's dropped step: its SMDP row is not stored
        creplay = ring_add(state.controller_replay, crow, stored if real is None else stored & real)
        cb = ring_sample(creplay, k_csample, c_batch)
        cb = {"obs": controller_input(cb["obs_env"], cb["u"]), "option": cb["option"],
              "ret": cb["ret"], "k": cb["k"],
              "next_obs": controller_input(cb["next_obs_env"], cb["next_u"]),
              "next_u": cb["next_u"], "terminal": cb["terminal"]}
        new_ctrl, cm = controller_update(state.controller, cb, valid_j[cb["next_u"]], ccfg, cnet)
        c_ready = (creplay.size >= c_batch) & (env_steps >= c_starts)
        ctrl = _keep_if(c_ready, new_ctrl, state.controller)

        new_actor = actor_state._replace(option=jnp.where(ends, -1, actor_state.option),
                                         ret=jnp.where(ends, 0.0, ret),
                                         steps=jnp.where(ends, 0, k))
        nan = jnp.float32(jnp.nan)
        metrics = {**{f"option_{k_}": jnp.where(o_ready, v, nan) for k_, v in om.items()
                      if jnp.ndim(v) == 0},
                   **{k_: jnp.where(c_ready, v, nan) for k_, v in cm.items()},
                   "option_rows": jnp.sum(valid).astype(f32),
                   "controller_transitions": jnp.sum(ends).astype(f32)}
        new = DeepHRMState(opt_state, ctrl, oreplay, creplay, env_steps)
        return new, new_actor, metrics

    def no_update(state, batch, key):
        raise TypeError("hrm learns through learn_record (the hierarchical driver)")

    def diagnostics(state, actor_state):
        if inner.diagnostics is None:
            return {}
        return {f"option_{k}": v for k, v in inner.diagnostics(state.options, None).items()}

    info = {"hrm": {"kind": "deep", "gamma": cfg.gamma, "r_min": cfg.r_min, "r_max": cfg.r_max,
                    "use_self_loops": cfg.use_self_loops, "buffer_size": cfg.buffer_size,
                    "controller": dict(cfg.controller), "shaping": bool(shaping),
                    "options": [[int(a_), int(b_)] for a_, b_ in zip(opts.u1, opts.u2)],
                    "options_learner": "ddpg" if continuous else "dqn",
                    "options_learner_settings": inner.info}}
    return Learner(init=init, act=act, update=no_update, gamma=cfg.gamma,
                   init_actor_state=init_actor_state,
                   is_finite=lambda st: inner.is_finite(st.options)
                   & all_finite(st.controller.params),
                   learn_record=learn_record, diagnostics=diagnostics, info=info)


class _Targets(NamedTuple):
    gamma: jax.Array
    r_min: jax.Array
    r_max: jax.Array
