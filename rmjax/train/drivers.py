"""Drivers: how a learner learns from what the loop collected. One interface for the loop,
whatever the learner (:class:`LearnerAdapter`), built by :func:`make_learner` from the run's
config through the learner registry; :func:`driver_setup` checks the run's algorithm and
builds the learner and its experience path once for all four drivers.

``online`` (tabular Q-learning: every row in time order), ``off-policy`` (replay and sampled
updates: DDPG, DQN, ...), ``hierarchical`` (HRM: options and a controller) and ``on-policy``
(PPO, A2C: the iteration's whole rollout). What each does step by step, shaping included:
docs/learners.md, "Module notes: drivers" (the learner interface is :mod:`rmjax.agents.base`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rmjax import experience
from rmjax.agents import registry
from rmjax.agents.base import TD_ABS_KEY, Learner, LearnerSpec, Sizes
from rmjax.envs import registry as env_registry
from rmjax.errors import UserError
from rmjax.experience import abstract, algorithms, prioritized, replay
from rmjax.train.config import TrainConfig, check_abstract_mdp, check_learner_table
from rmjax.train.defaults import learner_name, task_learner


@dataclasses.dataclass(frozen=True)
class LearnerAdapter:
    name: str
    init: Callable[[jax.Array], Any]
    act: Callable[..., tuple[jax.Array, Any]]
    learn: Callable[[Any, dict, jax.Array], tuple[Any, dict]]
    is_finite: Callable[[Any], jax.Array]
    steps_per_iteration: int
    updates_per_iteration: int
    init_actor_state: Callable[[Any, jax.Array, int], Any]
    end_episodes: Callable[[Any, Any, jax.Array], Any]
    info: dict = dataclasses.field(default_factory=dict)  # static facts for the run record
    # hierarchical driver: learn(state, actor_state, steps, key) -> (state, actor_state, m)
    learn_acting: Callable[..., tuple[Any, Any, dict]] | None = None
    # greedy acting's state for E evaluation episodes (HRM: no option yet); None: stateless
    greedy_state: Callable[[Any, int], Any] | None = None
    # scalars of (state, actor_state) tracked once per chunk; None: none
    state_diagnostics: Callable[[Any, Any], dict] | None = None
    # off-policy: environment steps stored before the first update; a caller that counts
    # the steps itself passes learn(..., updates=bool) (see make_off_policy); 0: no gate
    learning_starts: int = 0

    def diagnostics(self, state, actor_state) -> dict:
        """Scalars of the state for the learner's tracking (see the module doc)."""
        if self.state_diagnostics is None:
            return {}
        return self.state_diagnostics(state, actor_state)

    def init_greedy_state(self, state, num_envs):
        """What greedy evaluation starts its episodes with: ``None`` (greedy acting keeps no
        state) unless the learner keeps one (HRM commits to its options while evaluating)."""
        return None if self.greedy_state is None else self.greedy_state(state, num_envs)

    def learn_step(self, state, actor_state, steps, key):
        """What the loop calls once per iteration: ``(state, actor_state, metrics)``. The
        online and off-policy drivers learn from ``steps`` alone (the actor state passes
        through untouched); the hierarchical driver also updates the actor state."""
        if self.learn_acting is not None:
            return self.learn_acting(state, actor_state, steps, key)
        state, metrics = self.learn(state, steps, key)
        return state, actor_state, metrics


def chunk_diagnostics(metrics: dict, state_values: dict) -> dict:
    """One chunk's learner diagnostics: the mean over its iterations of each of ``learn``'s
    metrics (``metrics``: leading axis = iterations), skipping NaN (an iteration with no
    update, before ``learning_starts``: NaN when no iteration of the chunk updated), and the
    ``state_values`` (:meth:`LearnerAdapter.diagnostics` at the chunk's end), which win a
    name clash. All float32 scalars."""
    out = {k: jnp.nanmean(jnp.asarray(v, jnp.float32)) for k, v in metrics.items()}
    out.update({k: jnp.asarray(v, jnp.float32).reshape(()) for k, v in state_values.items()})
    return out


def _learner_diagnostics(learner: Learner, learner_of: Callable):
    if learner.diagnostics is None:
        return None
    return lambda state, actor_state: learner.diagnostics(learner_of(state), actor_state)


@dataclasses.dataclass(frozen=True)
class OffPolicyState:
    """An off-policy learner's state and its replay buffer (a pytree). ``steps`` (int32: the
    environment steps stored so far) is kept only when something needs it (the learner's
    ``learning_starts``, prioritized replay's beta schedule); ``priorities`` only with
    prioritized replay; ``shaping`` (an :class:`~rmjax.experience.abstract.AbstractState`)
    only with abstract-MDP shaping. ``None`` fields hold no arrays, so a DDPG checkpoint is
    unchanged."""

    learner: Any
    replay: replay.ReplayBuffer
    steps: Any = None
    priorities: Any = None
    shaping: Any = None


jax.tree_util.register_dataclass(OffPolicyState,
                                 data_fields=["learner", "replay", "steps", "priorities",
                                              "shaping"],
                                 meta_fields=[])


def action_space(env) -> str:
    return "discrete" if hasattr(env.unwrapped, "num_actions") else "continuous"


def check_algorithm(config: TrainConfig) -> None:
    """The run's algorithm against its learner's driver, before any task is built or file
    written (the one-line error :func:`driver_setup` would give later)."""
    try:
        spec = registry.get(learner_name(config))
    except Exception:  # noqa: BLE001 - an unknown learner or task is reported where it is built
        return
    algorithms.get(config.algo).check(spec.driver, spec.name)


def learner_spec(config: TrainConfig, env) -> LearnerSpec:
    """The run's learner (``config.learner`` or the task's default), checked against the
    task's action space and the config's learner tables."""
    space = action_space(env)
    known = config.env in env_registry.names() or env_registry.is_import_path(config.env)
    if config.learner is None and not known:
        # An environment passed in directly (not registered): the usual learner for its actions.
        name = registry.default_for(space)
    else:
        name = learner_name(config)
    try:
        spec = registry.get(name)
    except KeyError as exc:
        raise UserError(f"learner: {exc.args[0]}") from None
    if spec.variant is not None:  # a family (HRM: tabular or deep): the one for this task
        try:
            spec = spec.variant(task_learner(config.env if known else None), space,
                                dict(config.learner_table(spec.table)))
        except ValueError as exc:
            raise UserError(f"{spec.table}: {exc}") from None
    if space not in spec.action_spaces:
        fits = [n for n in registry.names() if space in registry.get(n).action_spaces]
        raise UserError(f"learner '{name}' does not support the {space} actions of "
                        f"{config.env} (learners for it: {', '.join(fits)})")
    for table in registry.tables():
        if table != spec.table and config.learner_table(table):
            raise UserError(f"{table}.* settings do not apply to {config.env} with learner "
                            f"'{name}' (its settings table is '{spec.table}')")
    return spec


def _build(spec: LearnerSpec, config: TrainConfig, env, **build_kwargs) -> Learner:
    options = {**spec.option_defaults, **dict(config.learner_table(spec.table))}
    check_learner_table(spec.table, options, "config")  # also for configs built without resolve
    if spec.obs_kind == "index":
        sizes = Sizes(obs_size=int(env.env_observation_size) * env.num_rm_states,
                      action_size=int(env.action_size),
                      num_actions=int(env.unwrapped.num_actions), total_steps=config.steps)
    else:
        sizes = Sizes(obs_size=int(env.observation_size), action_size=int(env.action_size),
                      num_actions=getattr(env.unwrapped, "num_actions", None),
                      total_steps=config.steps, num_envs=config.num_envs,
                      obs_dtype=str(np.dtype(getattr(env, "obs_dtype", np.float32))))
    try:
        return spec.build(options, sizes, **build_kwargs)
    except (ValueError, TypeError) as exc:
        raise UserError(f"{spec.table}: {exc}") from None


def _acting(exp: experience.Experience, learner: Learner, learner_of: Callable):
    def act(state, obs_env, rm_state, actor_state, key, explore):
        return learner.act(learner_of(state), exp.learner_obs(obs_env, rm_state), actor_state,
                           key, explore)

    def init_actor_state(state, key, num_envs):
        return learner.init_actor_state(learner_of(state), key, num_envs)

    def end_episodes(state, actor_state, ended):
        return learner.end_episodes(learner_of(state), actor_state, ended)

    return act, init_actor_state, end_episodes


_OWN = object()  # DriverSetup.adapter: the learner's own diagnostics


@dataclasses.dataclass(frozen=True)
class DriverSetup:
    """What every driver starts from (:func:`driver_setup`): the learner, its spec and its
    experience path (the run's algorithm, RM with the run's RS potential, replay settings),
    the schedule (``K`` environment steps, ``M`` updates per iteration) and abstract-MDP
    shaping (``None``: none)."""

    spec: LearnerSpec
    learner: Learner
    exp: experience.Experience
    K: int
    M: int
    shaper: Any
    num_envs: int

    def shaped_state(self):
        """``(init, learner_of, info)`` of a driver whose state is the learner's, or with
        abstract-MDP shaping a :class:`ShapedState` (the learner's and the abstract MDP's)."""
        learner, shaper = self.learner, self.shaper
        if shaper is None:
            return learner.init, (lambda s: s), dict(learner.info)

        def init(key):
            return ShapedState(learner.init(key), shaper.init(self.num_envs))

        return init, (lambda s: s.learner), dict(learner.info, abstract_mdp=shaper.info())

    def adapter(self, learn, *, learner_of: Callable, init=None, info=None,
                state_diagnostics=_OWN, **extra) -> LearnerAdapter:
        """The loop's :class:`LearnerAdapter` of a driver whose state holds the learner's
        (``learner_of(state)``): acting through the experience path's view of an observation."""
        learner = self.learner
        act, init_actor_state, end_episodes = _acting(self.exp, learner, learner_of)
        if state_diagnostics is _OWN:
            state_diagnostics = _learner_diagnostics(learner, learner_of)
        return LearnerAdapter(self.spec.name, learner.init if init is None else init, act,
                              learn, lambda s: learner.is_finite(learner_of(s)), self.K, self.M,
                              init_actor_state, end_episodes,
                              info=dict(learner.info) if info is None else info,
                              state_diagnostics=state_diagnostics, **extra)


def make_online(setup: DriverSetup, config: TrainConfig, env) -> LearnerAdapter:
    learner, exp, shaper = setup.learner, setup.exp, setup.shaper
    row_weights = _row_weights(exp, env, reachable_only=config.crm_reachable_only)
    init, learner_of, info = setup.shaped_state()

    def learn(state, steps, key):
        lstate = learner_of(state)
        if learner.count_steps is not None:
            lstate = learner.count_steps(lstate, math.prod(jnp.shape(steps["reward"])))
        # [K, N] steps -> rows in time order (env-major within a step), applied sequentially.
        rows = jax.vmap(jax.vmap(exp.step_rows))(steps["transition"], steps["crm"],
                                                steps["action"], steps["reward"])
        weight = row_weights(steps["transition"])
        if shaper is None:
            return learner.update(lstate, exp.transition(rows)._replace(weight=weight), key)
        # Abstract-MDP shaping: count the steps, re-solve the abstract MDP when due, add F.
        astate, rows = shaper.shape(state.shaping, steps, rows, crm=exp.base == "crm")
        lstate, metrics = learner.update(lstate, exp.transition(rows)._replace(weight=weight),
                                         key)
        return ShapedState(lstate, astate), metrics

    return setup.adapter(learn, learner_of=learner_of, init=init, info=info)


def _row_weights(exp: experience.Experience, env,
                 reachable_only: bool = False) -> Callable[[dict], jax.Array | None]:
    """``transition -> weights`` of the rows an online or on-policy learner is given
    (:func:`rmjax.experience.rows.row_weights`: the reachable filter under CRM with
    ``reachable_only``, 0 on a host env's dropped steps, else ``None``)."""
    return functools.partial(exp.row_weights, reachable_only=reachable_only,
                             drops_steps=bool(getattr(env.unwrapped, "drops_steps", False)))


class ShapedState(NamedTuple):
    """An online learner's state with abstract-MDP shaping's (:mod:`rmjax.experience.abstract`)."""

    learner: Any
    shaping: abstract.AbstractState


def _abstract_shaping(config: TrainConfig, env, learner: Learner, spec: LearnerSpec):
    """The run's :class:`~rmjax.experience.abstract.AbstractShaping`, or ``None``."""
    acfg = check_abstract_mdp(config)
    if acfg is None:
        return None
    try:
        return abstract.make(acfg, env, learner.gamma)
    except ValueError as exc:
        raise UserError(str(exc)) from None


SHAPING_DRIVERS = ("online", "off-policy", "on-policy")  # the drivers with abstract-MDP shaping


def _no_abstract_shaping(config: TrainConfig, spec: LearnerSpec) -> None:
    if config.shaping != "none":
        raise UserError(f"shaping = \"{config.shaping}\" is built for the "
                        f"{', '.join(SHAPING_DRIVERS)} drivers; learner '{spec.name}' uses the "
                        f"{spec.driver} driver")


def scan_or_call(f, carry, xs):
    """``lax.scan(f, carry, xs)``, or for a single step ``f`` called directly (its outputs
    given the scan's leading axis): a loop of one trip is still a loop to XLA, and XLA CPU
    runs convolutions inside loop bodies far slower than at the top level."""
    if jax.tree.leaves(xs)[0].shape[0] != 1:
        return jax.lax.scan(f, carry, xs)
    carry, out = f(carry, jax.tree.map(lambda x: x[0], xs))
    return carry, jax.tree.map(lambda y: jnp.asarray(y)[None], out)


def make_off_policy(setup: DriverSetup, config: TrainConfig, env) -> LearnerAdapter:
    spec, learner, exp, shaper, M = setup.spec, setup.learner, setup.exp, setup.shaper, setup.M
    rcfg = exp.replay
    sizes = exp.sizes()
    batch_size = sizes["batch_size"]
    interval = learner.adapt_interval

    example = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).info["transition"]
    if action_space(env) == "discrete":
        example_action = jax.ShapeDtypeStruct((), jnp.int32)
    else:
        example_action = jax.ShapeDtypeStruct((env.action_size,), jnp.float32)

    spec_pri = learner.priorities
    pcfg = (None if spec_pri is None else prioritized.PriorityConfig(
        alpha=float(spec_pri.alpha), beta0=float(spec_pri.beta0), eps=float(spec_pri.eps),
        beta_steps=int(config.steps)))
    starts = int(learner.learning_starts)
    counts_steps = starts > 0 or pcfg is not None
    N = setup.num_envs

    def init(key):
        buf = exp.init_replay(example, example_action,
                              None if shaper is None else shaper.tags_example())
        return OffPolicyState(learner.init(key), buf,
                              steps=jnp.int32(0) if counts_steps else None,
                              priorities=None if pcfg is None else exp.init_priorities(buf),
                              shaping=None if shaper is None else shaper.init(N))

    def adapt(state, buf, index, key):
        # Baselines: once the memory holds a batch (``nb_entries >= batch_size``).
        k_probe, k_adapt = jax.random.split(key)
        probe = exp.sample_rows(buf, k_probe, batch_size, index, shaped=False)
        adapted = learner.adapt(state, exp.learner_obs(probe.obs_env, probe.rm_state), k_adapt)
        ready = exp.num_rows(buf, index) >= batch_size
        return jax.tree.map(lambda new, old: jnp.where(ready, new, old), adapted, state)

    def learn(lstate, steps, key, *, updates: bool | None = None):
        # ``updates``: None decides inside jit whether the replay holds ``learning_starts``
        # steps yet (a lax.cond); True / False: the caller knows (the host loop counts the
        # steps), so the program is straight-line code. XLA CPU (jaxlib 0.10.2) runs
        # convolutions inside a cond or loop body about 15x slower than at the top level.
        state, buf, pri = lstate.learner, lstate.replay, lstate.priorities
        num_steps = math.prod(jnp.shape(steps["reward"]))
        if learner.count_steps is not None:
            state = learner.count_steps(state, num_steps)
        if learner.observe is not None:
            state = learner.observe(state, *exp.stored_inputs(steps["transition"]))
        astate, tags, shape = lstate.shaping, None, None
        if shaper is not None:
            # Abstract-MDP shaping: count the real steps, re-solve when due; the rows are
            # stored with their tags and shaped when sampled, with the potential of now.
            astate, tags = shaper.update(astate, steps, crm=exp.base == "crm")
            shape = functools.partial(shaper.shape_rows, astate.value)
        if pri is not None:
            pri = exp.add_priorities(pri, buf, steps, pcfg.alpha)  # before the add moves it
        buf = exp.add(buf, steps, tags)
        stored = None if lstate.steps is None else lstate.steps + num_steps
        index = exp.row_index(buf) if (pri is None or learner.adapt is not None) else None
        beta = None if pri is None else pcfg.beta(lstate.steps)

        def one_update(carry, k):
            state, pri = carry
            k_sample, k_update = jax.random.split(k)
            if pri is None:
                state, m = learner.update(
                    state, exp.sample(buf, k_sample, batch_size, index, shape=shape), k_update)
                m = dict(m)
                m.pop(TD_ABS_KEY, None)
                return (state, pri), m
            batch, leaves = exp.sample_prioritized(pri, buf, k_sample, batch_size, beta,
                                                   shape=shape)
            state, m = learner.update(state, batch, k_update)
            m = dict(m)
            if TD_ABS_KEY not in m:
                raise ValueError(f"{spec.name}: prioritized replay needs the rows' |TD| in the "
                                 f"update's metrics['{TD_ABS_KEY}']")
            pri = prioritized.update(pri, leaves, m.pop(TD_ABS_KEY), pcfg.alpha, pcfg.eps)
            return (state, pri), m

        def adapt_then_update(carry, key, n):
            # One adaption interval: adapt (before update t % interval == 0), then n updates.
            k_adapt, k_updates = jax.random.split(key)
            state, pri = carry
            if learner.adapt is not None:
                state = adapt(state, buf, index, k_adapt)
            return scan_or_call(one_update, (state, pri), jax.random.split(k_updates, n))

        def run_updates(carry, key):
            full, rest = divmod(M, interval)
            k_full, k_rest = jax.random.split(key)
            metrics = []
            if full:
                carry, m = scan_or_call(lambda c, k: adapt_then_update(c, k, interval), carry,
                                        jax.random.split(k_full, full))
                metrics.append(jax.tree.map(lambda x: x.reshape(-1), m))
            if rest:
                carry, m = adapt_then_update(carry, k_rest, rest)
                metrics.append(m)
            metrics = (jax.tree.map(lambda *xs: jnp.mean(jnp.concatenate(xs)), *metrics)
                       if metrics else {})
            return carry, metrics

        if starts > 0 or updates is False:
            # No updates until the replay has stored ``learning_starts`` environment steps.
            shapes = jax.eval_shape(run_updates, (state, pri), key)[1]

            def skip(carry, key):
                return carry, jax.tree.map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype), shapes)

            if updates is None:
                (state, pri), metrics = jax.lax.cond(stored >= starts, run_updates, skip,
                                                     (state, pri), key)
            else:
                (state, pri), metrics = (run_updates if updates else skip)((state, pri), key)
        else:
            (state, pri), metrics = run_updates((state, pri), key)
        return OffPolicyState(state, buf, stored, pri, astate), metrics

    replay_info = dict(sizes, mode=rcfg.mode, crm_reachable_only=exp.reachable_only)
    if starts:
        replay_info["learning_starts"] = starts
    if pcfg is not None:
        replay_info["prioritized"] = dataclasses.asdict(pcfg)
    info = dict(learner.info, replay=replay_info)
    if shaper is not None:
        info["abstract_mdp"] = shaper.info()
    own = _learner_diagnostics(learner, lambda s: s.learner)

    def diagnostics(state, actor_state):
        out = {} if own is None else dict(own(state, actor_state))
        if pcfg is not None:
            out.update(prioritized.spread(state.priorities, pcfg.alpha))
        return out

    return setup.adapter(learn, learner_of=lambda s: s.learner, init=init, info=info,
                         learning_starts=starts,
                         state_diagnostics=(diagnostics if own is not None or pcfg is not None
                                            else None))


def make_hierarchical(setup: DriverSetup, config: TrainConfig, env) -> LearnerAdapter:
    """A hierarchical learner (HRM): it knows the RM, so it is built with it by
    :func:`driver_setup` (``rm`` carries the run's RS potential; ``shaping`` under ``--algo
    rs``), learns from the loop's raw record of every step (``Learner.learn_record``) and
    keeps its per-environment state (the current option) in the actor state, which the loop
    hands it after each iteration, and which the loop's ``end_episodes`` passes through the learner's own (deep HRM's DDPG
    options: a new perturbed actor for an environment whose episode ended). One step per
    iteration, so the actor state it is handed is the one the step was taken with."""
    spec, learner = setup.spec, setup.learner

    def learn(state, steps, key):
        raise TypeError(f"{spec.name} is a hierarchical learner: the loop drives it through "
                        "LearnerAdapter.learn_step (with the actor state)")

    def learn_acting(state, actor_state, steps, key):
        return learner.learn_record(state, actor_state, steps, key)

    return setup.adapter(learn, learner_of=lambda s: s, learn_acting=learn_acting,
                         greedy_state=lambda st, n: learner.init_actor_state(st, None, n))


def make_on_policy(setup: DriverSetup, config: TrainConfig, env) -> LearnerAdapter:
    """An on-policy learner (PPO): each iteration's rollout (``steps_per_iteration`` steps of
    ``num_envs`` environments, collected with the current policy) goes to ``update`` once, as
    one :class:`~rmjax.agents.base.Transition` with leading axes ``[K, N]`` in time order and
    ``ended`` set where an episode ended (terminated or truncated). The rewards are the
    algorithm's: the RM's (``cpb``) or RM-potential shaped (``rs``), plus abstract-MDP shaping
    (``shaping = "abstract-mdp"``, counted and re-solved from the rollout as the online driver
    does; the state is a :class:`ShapedState`). CRM does not apply: its counterfactual rows
    are not experience of the policy being improved (:mod:`rmjax.experience.algorithms`)."""
    learner, exp, shaper = setup.learner, setup.exp, setup.shaper
    init, learner_of, info = setup.shaped_state()
    row_weights = _row_weights(exp, env)

    def learn(state, steps, key):
        lstate = learner_of(state)
        if learner.count_steps is not None:
            lstate = learner.count_steps(lstate, math.prod(jnp.shape(steps["reward"])))
        rows = jax.vmap(jax.vmap(exp.step_rows))(steps["transition"], steps["crm"],
                                                steps["action"], steps["reward"])
        if shaper is not None:
            astate, rows = shaper.shape(state.shaping, steps, rows)
        tr = steps["transition"]
        rollout = exp.transition(rows)._replace(ended=tr["terminated"] | tr["truncated"],
                                                weight=row_weights(tr))
        lstate, metrics = learner.update(lstate, rollout, key)
        return (lstate if shaper is None else ShapedState(lstate, astate)), metrics

    return setup.adapter(learn, learner_of=learner_of, init=init, info=info)


def _schedule(spec: LearnerSpec, config: TrainConfig) -> tuple[int, int]:
    """``K`` environment steps and ``M`` updates per iteration, checked against the driver."""
    K = config.steps_per_iteration or spec.schedule[0]
    M = spec.schedule[1] if config.updates_per_iteration is None else config.updates_per_iteration
    if spec.driver == "online" and M != 1:
        raise UserError(f"updates_per_iteration: {spec.name} learns online from every step "
                        f"(expected 1, got {M})")
    if spec.driver == "hierarchical" and (K != 1 or M != 1):
        raise UserError(f"steps_per_iteration / updates_per_iteration: {spec.name} learns from "
                        f"every step as it is taken (expected 1 and 1, got {K} and {M})")
    if spec.driver == "on-policy" and M != 1:
        raise UserError(f"updates_per_iteration: {spec.name} learns once per rollout (its own "
                        f"table sets the epochs and minibatches; expected 1, got {M})")
    return K, M


def driver_setup(config: TrainConfig, env) -> DriverSetup:
    """The run's learner and experience path, checked (the algorithm against the learner's
    driver, the schedule, abstract-MDP shaping), with the run's RS potential computed once."""
    spec = learner_spec(config, env)
    algo = algorithms.get(config.algo)
    if spec.driver not in SHAPING_DRIVERS:
        _no_abstract_shaping(config, spec)
    algo.check(spec.driver, spec.name)
    K, M = _schedule(spec, config)
    rm = experience.run_rm(env.rm, config.gamma_rs)
    if spec.driver == "hierarchical":  # HRM knows the RM (and shapes with it under RS)
        learner = _build(spec, config, env, rm=rm, shaping=algo.shaped)
    else:
        learner = _build(spec, config, env)
    rcfg = None
    if spec.driver == "off-policy":
        rcfg = replay.ReplayConfig(mode=config.replay_mode, capacity=config.replay_capacity,
                                   batch_size=learner.batch_size,
                                   scale_with_rm_states=config.scale_with_rm_states,
                                   crm_reachable_only=config.crm_reachable_only)
    exp = experience.make(config.algo, rm, obs_kind=spec.obs_kind, gamma=learner.gamma,
                          replay_config=rcfg)
    shaper = (_abstract_shaping(config, env, learner, spec) if spec.driver in SHAPING_DRIVERS
              else None)
    return DriverSetup(spec, learner, exp, K, M, shaper, config.num_envs)


DRIVERS = {"online": make_online, "off-policy": make_off_policy,
           "hierarchical": make_hierarchical, "on-policy": make_on_policy}


def make_learner(config: TrainConfig, env) -> LearnerAdapter:
    """The run's learner behind its driver."""
    setup = driver_setup(config, env)
    return DRIVERS[setup.spec.driver](setup, config, env)
