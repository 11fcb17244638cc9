"""Deep hierarchical RL over reward machines (deep HRM; the original reward_machines code's
``dhrm``), on the hierarchical driver (:func:`rmjax.train.drivers.make_hierarchical`). The
tabular learner is :mod:`rmjax.agents.hrm`, the option definitions
:mod:`rmjax.agents.hrm_options`; ``--learner hrm`` picks this one by the task
(:func:`rmjax.agents.hrm.variant`, ``hrm.kind``).

Options are :func:`~rmjax.agents.hrm_options.rm_options` (one per RM edge) and learn from
every step's option experience (:func:`~rmjax.agents.hrm_options.option_targets`, shared
with tabular HRM). One options learner serves all ``O`` options over
``obs_env ++ one_hot(option, O)``: the :mod:`rmjax.agents.dqn` learner for discrete
actions, :mod:`rmjax.agents.ddpg` for continuous ones, on a ring replay of option rows
with its own training schedule. The controller is a DQN over ``obs_env ++ one_hot(u)``
with one output per option, trained semi-MDP on its own replay once per option
termination, its schedule counted in those terminations. The running option per
environment and its SMDP bookkeeping are the actor state (:class:`DeepActingState`), with
the options learner's own (DDPG's perturbed actors). The defaults, the schedule and every
difference from the original: docs/learners.md, "Deep HRM".
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from rmjax.agents import dqn
from rmjax.agents.base import Learner, Sizes, Transition, all_finite
from rmjax.agents.common import adam_step
from rmjax.agents.hrm_options import (choose_option, controller_reward, option_targets,
                                     rm_options)
from rmjax.rm.compiled import CompiledRM

# The options' training schedule (keys of ``hrm.options`` that are not the learner's own):
# ``updates_per_train`` updates at every ``train_every``-th environment step.
SCHEDULE_KEYS = ("train_every", "updates_per_train")
# The original dhrm/defaults.py and Baselines' deepq defaults it leaves in place (dueling
# double DQN, one 256-unit ReLU layer in each head).
DISCRETE_OPTIONS = {**dqn.WATER, "exploration_final_eps": 0.02, "dueling": True,
                    "double": True, "head_hidden": [256], "train_every": 1,
                    "updates_per_train": 1}
CONTINUOUS_OPTIONS = {"hidden": [256, 256], "batch_size": 100, "normalize_obs": False,
                      "noise": "adaptive-param_0.2", "train_every": 100,
                      "updates_per_train": 50}
NOISE_KEYS = ("noise", "noise_type")  # either one replaces the default noise
RANDOM_OVER = ("valid", "all")
CONTROLLER = {"hidden": [256, 256], "head_hidden": [256], "dueling": True, "double": True,
              "lr": 1e-3, "epsilon": 0.05, "random_over": "valid", "buffer_size": 50_000,
              "batch_size": 32, "learning_starts": 100, "target_update_every": 100}
CONTINUOUS_CONTROLLER = {**CONTROLLER, "hidden": [64, 64], "epsilon": 0.1}
CONTROLLER_ACTING = ("epsilon", "random_over", "buffer_size")
KEYS = ("kind", "gamma", "r_min", "r_max", "use_self_loops", "buffer_size",
        "scale_with_options", "options", "controller")
# The controller table: its acting and replay keys and a DQN's network and update keys (a
# conv ``torso`` over frames, ``reward_scale``, ...; not the DQN's own exploration and replay).
CONTROLLER_KEYS = tuple(CONTROLLER) + tuple(
    f.name for f in dataclasses.fields(dqn.DQNConfig)
    if f.name not in CONTROLLER and f.name not in (
        "gamma", "prioritized", "alpha", "beta0", "eps", "exploration",
        "exploration_fraction", "exploration_initial_eps", "exploration_final_eps"))


def _positive_int(name, v):
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {v!r}")


@dataclasses.dataclass(frozen=True)
class DeepHRMConfig:
    """The ``hrm`` table of deep HRM (defaults by the action space: docs/learners.md)."""

    gamma: float
    r_min: float
    r_max: float
    use_self_loops: bool
    buffer_size: int  # options replay, rows per option (times O with scale_with_options)
    scale_with_options: bool  # options replay and batch times the number of options
    options: dict  # the options learner's table (dqn or ddpg keys) and SCHEDULE_KEYS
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
        for k in ("use_self_loops", "scale_with_options"):
            if not isinstance(values.get(k, k == "scale_with_options"), bool):
                raise ValueError(f"{k} must be true or false, got {values[k]!r}")
        size = values.get("buffer_size", 1_000_000 if continuous else 50_000)
        _positive_int("buffer_size", size)
        tables = {}
        for name in ("options", "controller"):
            t = values.get(name, {})
            if not isinstance(t, dict):
                raise ValueError(f"{name} must be a table, got {t!r}")
            tables[name] = dict(t)
        if "gamma" in tables["options"] or "gamma" in tables["controller"]:
            raise ValueError("the discount is hrm.gamma (both levels), not options.gamma or "
                             "controller.gamma")
        base = dict(CONTINUOUS_OPTIONS if continuous else DISCRETE_OPTIONS)
        if any(k in tables["options"] for k in NOISE_KEYS):
            base.pop("noise", None)
        opts = {**base, **tables["options"], "gamma": float(gamma)}
        for k in SCHEDULE_KEYS:
            _positive_int(f"options.{k}", opts[k])
        ctrl = {**(CONTINUOUS_CONTROLLER if continuous else CONTROLLER), **tables["controller"]}
        bad = sorted(set(ctrl) - set(CONTROLLER_KEYS))
        if bad:
            raise ValueError(f"unknown controller key(s) {', '.join(bad)} (valid: "
                             f"{', '.join(CONTROLLER_KEYS)})")
        eps = ctrl["epsilon"]
        if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not 0 <= eps <= 1:
            raise ValueError(f"controller.epsilon must be in [0, 1], got {eps!r}")
        if ctrl["random_over"] not in RANDOM_OVER:
            raise ValueError(f"controller.random_over must be one of {', '.join(RANDOM_OVER)}, "
                             f"got {ctrl['random_over']!r}")
        _positive_int("controller.buffer_size", ctrl["buffer_size"])
        return cls(float(gamma), float(values.get("r_min", 0.0)),
                   float(values.get("r_max", 1.0)), values.get("use_self_loops", False), size,
                   values.get("scale_with_options", True), opts, ctrl, continuous)

    def options_learner(self) -> dict:
        """The options learner's own table (without the schedule keys)."""
        return {k: v for k, v in self.options.items() if k not in SCHEDULE_KEYS}

    def controller_dqn(self) -> dqn.DQNConfig:
        """The controller's network and update settings (a :class:`~rmjax.agents.dqn.DQNConfig`)."""
        c = {k: v for k, v in self.controller.items() if k not in CONTROLLER_ACTING}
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
    option_updates: jax.Array  # int32: options updates made
    controller_steps: jax.Array  # int32: controller transitions (the original's controller.t)


class DeepActingState(NamedTuple):
    """Per environment: the running option (-1: none), the controller input where it started,
    the discounted reward and steps so far; and the options learner's acting state (``()``
    in a greedy state)."""

    option: jax.Array  # int32[N]
    start: jax.Array  # f32[N, D + U]
    ret: jax.Array  # f32[N]
    steps: jax.Array  # int32[N]
    inner: Any


def controller_update(state: dqn.DQNState, batch: dict, valid_next: jax.Array,
                      cfg: dqn.DQNConfig, net) -> tuple[dqn.DQNState, dict]:
    """One semi-MDP DQN gradient step (no target copy: the caller paces it): target
    ``reward_scale R + gamma^k (1 - terminal) Q'(s', o*)``, ``o*`` the best option valid at
    ``s'`` by the online network (``double``) or the target network."""
    q_next_target = net.apply(state.target_params, batch["next_obs"])
    if cfg.double:
        online = jnp.where(valid_next, net.apply(state.params, batch["next_obs"]), -jnp.inf)
        best = jnp.argmax(online, axis=-1)
        q_next = jnp.take_along_axis(q_next_target, best[:, None], axis=-1)[:, 0]
    else:
        q_next = jnp.max(jnp.where(valid_next, q_next_target, -jnp.inf), axis=-1)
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
    params, opt_state = adam_step(state.params, grads, state.opt_state, cfg.lr)
    new = state._replace(params=params, opt_state=opt_state, updates=state.updates + 1)
    return new, {"controller_loss": loss, "controller_td_abs_mean": jnp.mean(jnp.abs(td)),
                 "controller_q_mean": jnp.mean(q_sa)}


def _keep_if(ready, new, old):
    return jax.tree.map(lambda n, o: jnp.where(ready, n, o), new, old)


def _scalars(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if jnp.ndim(v) == 0}


def _repeat(n, body, carry, metrics_like: dict, lower=0):
    """``carry = body(i, carry) -> (carry, metrics)`` for ``i`` in ``[lower, n)`` (traced
    bounds: a while loop, so zero trips cost nothing, also under the seeds' vmap when no seed
    runs one); returns the carry and each metric's mean over the trips (NaN for none)."""
    zeros = {k: jnp.zeros((), jnp.float32) for k in metrics_like}

    def step(i, c):
        carry, sums = c
        carry, m = body(i, carry)
        return carry, {k: sums[k] + jnp.asarray(m[k], jnp.float32) for k in sums}

    carry, sums = jax.lax.fori_loop(lower, n, step, (carry, zeros))
    trips = jnp.maximum(n - lower, 0)
    mean = {k: jnp.where(trips > 0, v / jnp.maximum(trips, 1).astype(jnp.float32), jnp.nan)
            for k, v in sums.items()}
    return carry, mean


def build(options: dict, sizes: Sizes, *, rm: CompiledRM | None = None,
          shaping: bool = False) -> Learner:
    """Deep HRM for the RM ``rm`` over network inputs ``obs_env ++ one_hot(u)`` of
    ``sizes.obs_size`` and the task's actions (``sizes.num_actions``: DQN options; else
    ``sizes.action_size`` continuous: DDPG options)."""
    from rmjax.agents import ddpg
    from rmjax.experience import replay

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
    inner = (ddpg.build if continuous else dqn.build)(cfg.options_learner(), opt_sizes)
    scale = O if cfg.scale_with_options else 1  # the original's options.py: both times O
    opt_batch = int(inner.batch_size) * scale
    opt_capacity = int(cfg.buffer_size) * scale
    opt_starts = int(inner.learning_starts)
    every, per = int(cfg.options["train_every"]), int(cfg.options["updates_per_train"])
    ccfg = cfg.controller_dqn()
    cnet = dqn.make_network(ccfg, O)
    c_eps = jnp.float32(cfg.controller["epsilon"])
    over_all = cfg.controller["random_over"] == "all"
    c_batch, c_starts = int(ccfg.batch_size), int(ccfg.learning_starts)
    c_copy = int(ccfg.target_update_every)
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
                            ring_init(orow, opt_capacity),
                            ring_init(crow, int(cfg.controller["buffer_size"])), jnp.int32(0),
                            jnp.int32(0), jnp.int32(0))

    def init_actor_state(state, key, num_envs):
        # No key: a greedy state (evaluation), which needs no exploration state of the options.
        own = () if key is None else inner.init_actor_state(state.options, key, num_envs)
        return DeepActingState(jnp.full(num_envs, -1, jnp.int32),
                               jnp.zeros((num_envs, D + U), jnp.float32),
                               jnp.zeros(num_envs, jnp.float32), jnp.zeros(num_envs, jnp.int32),
                               own)

    def end_episodes(state, actor_state, ended):
        # The original's options.reset() at an episode's end (DDPG: a new perturbed actor).
        return actor_state._replace(inner=inner.end_episodes(state.options, actor_state.inner,
                                                             ended))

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
        chosen = jax.vmap(lambda q_, v, k: choose_option(q_, v, k, eps, not greedy, over_all))(
            q, valid_j[u], jax.random.split(k_opt, n))
        if actor_state is None:
            option, new_actor, inner_actor = chosen, None, None
        else:
            cur = actor_state.option
            was_valid = u1_j[jnp.maximum(cur, 0)] == jnp.argmax(actor_state.start[:, D:], -1)
            # A new option where none runs, or where the RM left the start state of one chosen
            # valid (greedy evaluation: nothing else clears it); an option drawn invalid
            # (random_over = "all") runs until learn_record ends it.
            need = (cur < 0) | (was_valid & (u1_j[jnp.maximum(cur, 0)] != u))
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

    # -- the options' training --------------------------------------------------------------
    def option_batch(ring, key):
        b = ring_sample(ring, key, opt_batch)
        return Transition(obs=option_input(b["obs"], b["option"]), action=b["action"],
                          reward=b["reward"], next_obs=option_input(b["next_obs"], b["option"]),
                          terminal=b["done"])

    def one_option_update(ostate, i, ring, key):
        # ``i``: the update's index in this step's train phase
        k_probe, k_adapt, k_sample, k_update = jax.random.split(key, 4)
        if inner.adapt is not None:
            # Baselines' DDPG: adapt the parameter noise before the phase's updates ``i`` with
            # ``i % adapt_interval == 0`` once the memory holds a batch (a loop of zero or one
            # trips: no cost otherwise).
            go = (i % int(inner.adapt_interval) == 0) & (ring.size >= opt_batch)

            def adapt(_, s):
                probe = ring_sample(ring, k_probe, opt_batch)
                return inner.adapt(s, option_input(probe["obs"], probe["option"]), k_adapt)

            ostate = jax.lax.fori_loop(0, go.astype(jnp.int32), adapt, ostate)
        new, m = inner.update(ostate, option_batch(ring, k_sample), k_update)
        return new, _scalars(m)

    def train_options(ostate, count, ring, before, after, key):
        """The options' updates of one step: ``per`` of them when a ``train_every``-th step
        was taken (the original: at step ``t``, 0-based, with ``t % train_every == 0`` and
        ``t >= train_every``; with ``train_every = 1`` from the learner's ``learning_starts``
        on), once the replay is not empty."""
        ready = (ring.size >= 1) & (after >= opt_starts)
        if every == 1 and per == 1:
            # straight-line: one update, kept where ready (XLA CPU runs a loop body's
            # convolutions far slower, and DQN options update at every step anyway)
            new, m = one_option_update(ostate, jnp.int32(0), ring, key)
            return (_keep_if(ready, new, ostate), count + ready.astype(jnp.int32),
                    {k: jnp.where(ready, v, jnp.nan) for k, v in m.items()})
        due = ((after - 1) // every > (before - 1) // every) & (after - 1 >= every)
        trips = jnp.where(ready & due, per, 0)
        like = jax.eval_shape(one_option_update, ostate, jnp.int32(0), ring, key)[1]

        def body(i, s):
            return one_option_update(s, i, ring, jax.random.fold_in(key, i))

        ostate, m = _repeat(trips, body, ostate, like)
        return ostate, count + trips, m

    def learn_record(state, actor_state, steps, key):
        k_opt, k_csample = jax.random.split(key)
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
        opt_state, option_updates, om = train_options(opt_state, state.option_updates, oreplay,
                                                      state.env_steps, env_steps, k_opt)

        # -- controller: the step's reward to each env's option; an SMDP row at its end ------
        u, un = tr["rm_state"], tr["next_rm_state"]
        terminated = tr["terminated"]
        r_c = controller_reward(reward, u, un, terminated, rm, cfg.gamma, shaping)
        ret = actor_state.ret + cfg.gamma ** actor_state.steps.astype(f32) * r_c
        k = actor_state.steps + 1
        start = actor_state.start  # the controller input obs_env ++ one_hot(u) at the start
        start_u = jnp.argmax(start[:, D:], axis=-1).astype(jnp.int32)
        leaves = un != u
        if over_all:
            # An option drawn where it was not valid ends as the original's
            # did_option_terminate says: when the step's label leaves its own start state.
            o_u1 = u1_j[jnp.maximum(actor_state.option, 0)]
            own = rm.next_state[o_u1, tr["label"]] != o_u1
            leaves = jnp.where(o_u1 == start_u, leaves, own)
        ends = leaves | terminated | tr["truncated"]
        u_next = jnp.minimum(un, U - 1)
        crow = {"obs_env": start[:, :D].astype(obs_dtype), "u": start_u,
                "option": jnp.maximum(actor_state.option, 0), "ret": ret, "k": k,
                "next_obs_env": next_env, "next_u": u_next, "terminal": terminated}
        stored = ends & (actor_state.option >= 0)
        real = replay.real_steps(tr)  # a host env's dropped step: its SMDP row is not stored
        if real is not None:
            stored = stored & real
        creplay = ring_add(state.controller_replay, crow, stored)
        c0 = state.controller_steps
        n_new = jnp.sum(stored.astype(jnp.int32))

        # The original, at every option termination: learn when its count c of the earlier
        # terminations is past learning_starts, copy the target when c is moreover a multiple
        # of target_update_every, then count it. A loop over this step's terminations.
        def controller_body(j, ctrl):
            cb = ring_sample(creplay, jax.random.fold_in(k_csample, j), c_batch)
            cb = {"obs": controller_input(cb["obs_env"], cb["u"]), "option": cb["option"],
                  "ret": cb["ret"], "k": cb["k"],
                  "next_obs": controller_input(cb["next_obs_env"], cb["next_u"]),
                  "terminal": cb["terminal"], "next_u": cb["next_u"]}
            ctrl, m = controller_update(ctrl, cb, valid_j[cb["next_u"]], ccfg, cnet)
            copy = (c0 + j) % c_copy == 0
            return ctrl._replace(target_params=_keep_if(copy, ctrl.params,
                                                        ctrl.target_params)), m

        first = jnp.clip(c_starts + 1 - c0, 0, n_new)
        like = jax.eval_shape(lambda c: controller_body(jnp.int32(0), c), state.controller)[1]
        ctrl, cm = _repeat(n_new, controller_body, state.controller, like, lower=first)

        new_actor = actor_state._replace(option=jnp.where(ends, -1, actor_state.option),
                                         ret=jnp.where(ends, 0.0, ret),
                                         steps=jnp.where(ends, 0, k))
        metrics = {**{f"option_{k_}": v for k_, v in om.items()}, **cm,
                   "option_rows": jnp.sum(valid).astype(f32),
                   "controller_transitions": n_new.astype(f32)}
        new = DeepHRMState(opt_state, ctrl, oreplay, creplay, env_steps, option_updates,
                           c0 + n_new)
        return new, new_actor, metrics

    def no_update(state, batch, key):
        raise TypeError("hrm learns through learn_record (the hierarchical driver)")

    def diagnostics(state, actor_state):
        if inner.diagnostics is None:
            return {}
        return {f"option_{k}": v for k, v in inner.diagnostics(state.options, None).items()}

    info = {"hrm": {"kind": "deep", "gamma": cfg.gamma, "r_min": cfg.r_min, "r_max": cfg.r_max,
                    "use_self_loops": cfg.use_self_loops, "buffer_size": cfg.buffer_size,
                    "scale_with_options": cfg.scale_with_options,
                    "options_replay_rows": opt_capacity, "options_batch_rows": opt_batch,
                    "train_every": every, "updates_per_train": per,
                    "controller": dict(cfg.controller), "shaping": bool(shaping),
                    "options": [[int(a_), int(b_)] for a_, b_ in zip(opts.u1, opts.u2)],
                    "options_learner": "ddpg" if continuous else "dqn",
                    "options_learner_settings": inner.info}}
    return Learner(init=init, act=act, update=no_update, gamma=cfg.gamma,
                   init_actor_state=init_actor_state, end_episodes=end_episodes,
                   is_finite=lambda st: inner.is_finite(st.options)
                   & all_finite(st.controller.params),
                   learn_record=learn_record, diagnostics=diagnostics, info=info)


class _Targets(NamedTuple):
    gamma: jax.Array
    r_min: jax.Array
    r_max: jax.Array
