"""Abstract-MDP shaping (seed 000, SPEC 3): a potential learned online from an abstraction of
the state, added to the learner's reward as ``F = gamma * Phi(s') - Phi(s)``.

An abstraction maps a state (its observation, RM state and entering label) to one of ``Z``
abstract states (:data:`ABSTRACTIONS`); counts of abstract transitions per action category
give an abstract MDP whose value iteration, re-run every few iterations inside jit, is the
potential. The online driver adds ``F`` to the rows as they are learnt; the off-policy driver
when they are sampled. The abstractions, the counts, the schedule and the seed's readings:
docs/learners.md, "Module notes: abstract".
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from rmjax.experience import replay
from rmjax.experience.rows import Batch


# -- configuration ------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class AbstractMDPConfig:
    """The ``abstract_mdp`` table (used with ``shaping = "abstract-mdp"``)."""

    abstraction: str = "rm_state"
    update_every: int = 1  # iterations between value-iteration runs
    gamma: float = 0.9  # value-iteration discount (the abstract MDP's)
    vi_iterations: int = 100  # value-iteration sweeps per run
    self_loops: bool = False  # count steps that stay in their abstract state
    # category of each env action (a list), or "package.module:factory"; None: all 0
    categories: tuple[int, ...] | str | None = None
    shape_categories: tuple[int, ...] | None = None  # keep F only on these; None: all

    @classmethod
    def keys(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "AbstractMDPConfig":
        """Validated config; ``ValueError`` with a one-line message on bad input."""
        values = dict(values or {})
        for key in values:
            if key not in cls.keys():
                from rmjax.errors import did_you_mean

                full = ["abstract_mdp." + k for k in cls.keys()]
                raise ValueError(f"unknown key 'abstract_mdp.{key}'"
                                 f"{did_you_mean('abstract_mdp.' + key, full)} (valid keys: "
                                 f"{', '.join(full)})")
        out = dict(values)

        def int_at_least(name, lo):
            v = out.get(name)
            if v is None:
                return
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"abstract_mdp.{name} must be an integer >= {lo}, got {v!r}")

        int_at_least("update_every", 1)
        int_at_least("vi_iterations", 1)
        if "abstraction" in out and not isinstance(out["abstraction"], str):
            raise ValueError(f"abstract_mdp.abstraction must be a name, got "
                             f"{out['abstraction']!r}")
        if "gamma" in out:
            g = out["gamma"]
            if isinstance(g, bool) or not isinstance(g, (int, float)) or not 0 <= g < 1:
                raise ValueError(f"abstract_mdp.gamma must be in [0, 1), got {g!r}")
            out["gamma"] = float(g)
        if "self_loops" in out and not isinstance(out["self_loops"], bool):
            raise ValueError(f"abstract_mdp.self_loops must be true or false, got "
                             f"{out['self_loops']!r}")
        if isinstance(out.get("categories"), str):
            if ":" not in out["categories"]:
                raise ValueError(f"abstract_mdp.categories must be a list of category indices "
                                 f"or 'package.module:factory', got {out['categories']!r}")
        for name in ("categories", "shape_categories"):
            v = out.get(name)
            if v is None or (name == "categories" and isinstance(v, str)):
                continue
            if (not isinstance(v, (list, tuple)) or not v
                    or not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0
                               for x in v)):
                raise ValueError(f"abstract_mdp.{name} must be a non-empty list of category "
                                 f"indices >= 0, got {v!r}")
            out[name] = tuple(int(x) for x in v)
        return cls(**out)

    def category_table(self, num_actions: int) -> jax.Array:
        """int32[num_actions]: each discrete env action's category (a list or none given)."""
        if self.categories is None:
            return jnp.zeros((num_actions,), jnp.int32)
        if len(self.categories) != num_actions:
            raise ValueError(f"abstract_mdp.categories has {len(self.categories)} entries but "
                             f"the env has {num_actions} actions (one category per action)")
        return jnp.asarray(self.categories, jnp.int32)

    def shaped_mask(self, num_categories: int) -> jax.Array:
        """bool[C]: the categories whose rows keep F."""
        C = num_categories
        if self.shape_categories is None:
            return jnp.ones((C,), bool)
        bad = [c for c in self.shape_categories if c >= C]
        if bad:
            raise ValueError(f"abstract_mdp.shape_categories {bad} name no category (there "
                             f"are {C}: 0..{C - 1})")
        return jnp.zeros((C,), bool).at[jnp.asarray(self.shape_categories)].set(True)


# -- abstractions -------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Abstraction:
    """``num_states`` abstract states; ``fn(obs_env, rm_state, label) -> int32`` for one state
    (``label``: the label of the step that entered it, 0 on an episode's first state)."""

    num_states: int
    fn: Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


@dataclasses.dataclass(frozen=True)
class ActionCategories:
    """``num_categories`` action categories; ``fn(action) -> int32`` for one env action (a
    discrete action's int32, or a continuous action's float vector)."""

    num_categories: int
    fn: Callable[[jax.Array], jax.Array]


def _rm_state(env) -> Abstraction:
    U = env.rm.num_states
    return Abstraction(U, lambda obs, u, label: jnp.minimum(jnp.asarray(u, jnp.int32), U - 1))


def _labels(env) -> Abstraction:
    L = 2 ** len(env.rm.props)
    return Abstraction(L, lambda obs, u, label: jnp.asarray(label, jnp.int32) % L)


def _rm_state_labels(env) -> Abstraction:
    U, L = env.rm.num_states, 2 ** len(env.rm.props)
    return Abstraction(U * L, lambda obs, u, label: (
        jnp.minimum(jnp.asarray(u, jnp.int32), U - 1) * L + jnp.asarray(label, jnp.int32) % L))


ABSTRACTIONS: dict[str, Callable[[Any], Abstraction]] = {
    "rm_state": _rm_state,
    "labels": _labels,
    "rm_state_labels": _rm_state_labels,
}


def register_abstraction(name: str, factory: Callable[[Any], Abstraction]) -> None:
    """Make ``factory(env) -> Abstraction`` available as ``abstract_mdp.abstraction = name``."""
    ABSTRACTIONS[name] = factory


def _import(key: str, name: str):
    module, func = name.split(":", 1)
    try:
        return getattr(importlib.import_module(module), func)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"abstract_mdp.{key} '{name}' does not load: {exc}") from None


def get_abstraction(name: str, env) -> Abstraction:
    """A registered abstraction, or ``"package.module:factory"``; ``ValueError`` if unknown."""
    if name in ABSTRACTIONS:
        return ABSTRACTIONS[name](env)
    if ":" in name:
        return _import("abstraction", name)(env)
    raise ValueError(f"unknown abstract_mdp.abstraction '{name}' (valid: "
                     f"{', '.join(ABSTRACTIONS)}, or 'package.module:factory')")


# -- the abstract MDP ---------------------------------------------------------------------------
class AbstractState(NamedTuple):
    """What the driver carries (a pytree)."""

    counts: jax.Array  # f32[Z, C, Z + 1]: N[z, c, z'] (z' = Z: the end state)
    reward_sum: jax.Array  # f32[Z, C]
    value: jax.Array  # f32[Z + 1]: V of the last value-iteration run (V[Z] = 0)
    prev_label: jax.Array  # int32[N]: the label that entered each env's current state
    iteration: jax.Array  # int32: iterations seen


class StepTags(NamedTuple):
    """The real steps of one iteration as the abstract MDP saw them (``[K, N]`` each)."""

    z: jax.Array  # int32: f(s)
    next_z: jax.Array  # int32: f(s'), Z (the end state) on terminal steps
    category: jax.Array  # int32: the action's category
    terminal: jax.Array  # bool
    entry_label: jax.Array  # int32: the label that entered s (0 on an episode's first state)


class RowTags(NamedTuple):
    """What shaping needs of one experience row: its abstract states and action category
    (``next_z = Z`` where the row is terminal). Stored with each row in the replay."""

    z: jax.Array  # int32
    next_z: jax.Array  # int32
    category: jax.Array  # int32


def estimate(counts: jax.Array, reward_sum: jax.Array):
    """The estimated MDP: ``(P [Z, C, Z+1], R [Z, C], n [Z, C])``."""
    n = counts.sum(-1)
    safe = jnp.maximum(n, 1.0)
    return counts / safe[..., None], reward_sum / safe, n


def value_iteration(counts: jax.Array, reward_sum: jax.Array, gamma, iterations: int):
    """``V [Z+1]`` of the estimated MDP (see the module docstring), ``iterations`` sweeps."""
    P, R, n = estimate(counts, reward_sum)
    seen = n > 0
    any_seen = seen.any(-1)

    def sweep(_, v):
        q = R + gamma * jnp.einsum("zcy,y->zc", P, v)
        vz = jnp.where(any_seen, jnp.max(jnp.where(seen, q, -jnp.inf), axis=-1), 0.0)
        return jnp.concatenate([vz, jnp.zeros((1,), v.dtype)])

    return jax.lax.fori_loop(0, iterations, sweep, jnp.zeros((counts.shape[0] + 1,), jnp.float32))


def potential_shaping(value: jax.Array, z, next_z, terminal, gamma) -> jax.Array:
    """``F = gamma * Phi(s') - Phi(s)`` with ``Phi = value[z]`` and ``Phi(s') = 0`` where
    ``terminal``; any batch shape (``value``: ``[Z + 1]``)."""
    phi = value[z]
    phi_next = jnp.where(terminal, 0.0, value[next_z])
    return gamma * phi_next - phi


def _broadcast_rows(x: jax.Array, lead: tuple[int, ...], num_rows: int) -> jax.Array:
    """``x [*lead, ...]`` -> ``[*lead, num_rows, ...]`` (the same value for every row)."""
    x = jnp.asarray(x)
    k = len(lead)
    return jnp.broadcast_to(jnp.expand_dims(x, k), lead + (num_rows,) + x.shape[k:])


@dataclasses.dataclass(frozen=True)
class AbstractShaping:
    """Abstract-MDP shaping of one run: the abstraction, the categories, the discounts.

    ``category_of`` (int32[num_actions]) maps discrete actions by table; otherwise
    ``category_fn`` (one action -> int32, or ``None``: every action is category 0) maps
    actions with ``action_ndim`` trailing axes (1 for continuous actions)."""

    config: AbstractMDPConfig
    abstraction: Abstraction
    category_of: jax.Array | None  # int32[num_actions], or None: category_fn
    shaped: jax.Array  # bool[C]
    learner_gamma: Any
    num_rm_states: int
    num_categories: int = 1
    category_fn: Callable[[jax.Array], jax.Array] | None = None
    action_ndim: int = 0

    @property
    def num_states(self) -> int:
        return self.abstraction.num_states

    def info(self) -> dict:
        c = self.config
        cats = c.categories if c.categories is None or isinstance(c.categories, str) \
            else list(c.categories)
        return {"abstraction": c.abstraction, "num_abstract_states": self.num_states,
                "update_every": c.update_every, "gamma": c.gamma,
                "vi_iterations": c.vi_iterations, "self_loops": c.self_loops,
                "categories": cats, "num_categories": self.num_categories,
                "shape_categories": (None if c.shape_categories is None
                                     else list(c.shape_categories))}

    def init(self, num_envs: int) -> AbstractState:
        Z, C = self.num_states, self.num_categories
        return AbstractState(counts=jnp.zeros((Z, C, Z + 1), jnp.float32),
                             reward_sum=jnp.zeros((Z, C), jnp.float32),
                             value=jnp.zeros((Z + 1,), jnp.float32),
                             prev_label=jnp.zeros((num_envs,), jnp.int32),
                             iteration=jnp.int32(0))

    def tags_example(self) -> RowTags:
        """One row's :class:`RowTags` as shapes (the replay's ``tags_example``)."""
        i32 = jax.ShapeDtypeStruct((), jnp.int32)
        return RowTags(i32, i32, i32)

    def categorize(self, actions: jax.Array) -> jax.Array:
        """int32 category of each action (any leading batch shape)."""
        if self.category_of is not None:
            return self.category_of[jnp.asarray(actions, jnp.int32)]
        actions = jnp.asarray(actions)
        lead = jnp.shape(actions)[:actions.ndim - self.action_ndim]
        if self.category_fn is None:
            return jnp.zeros(lead, jnp.int32)
        flat = jnp.reshape(actions, (-1,) + actions.shape[len(lead):])
        c = jax.vmap(self.category_fn)(flat).astype(jnp.int32)
        return jnp.reshape(jnp.clip(c, 0, self.num_categories - 1), lead)

    def _abstract(self, obs, u, label):
        f = self.abstraction.fn
        lead = jnp.shape(u)
        flat = lambda x: jnp.reshape(x, (-1,) + jnp.shape(x)[len(lead):])  # noqa: E731
        z = jax.vmap(f)(flat(obs), flat(u), flat(label))
        return jnp.reshape(z, lead).astype(jnp.int32)

    def observe(self, state: AbstractState, steps: dict) -> tuple[AbstractState, StepTags]:
        """Count one iteration's real steps (the loop's record, ``[K, N]``, in time order) into
        the abstract MDP. Returns the new state and the steps' :class:`StepTags`."""
        Z = self.num_states
        tr = steps["transition"]
        terminal = tr["terminated"] | (tr["next_rm_state"] >= self.num_rm_states)
        category = self.categorize(steps["action"])

        def one_step(carry, x):
            counts, reward_sum, prev_label = carry
            tr_k, c, reward, term = x
            z = self._abstract(tr_k["obs_env"], tr_k["rm_state"], prev_label)
            z2 = jnp.where(term, Z, self._abstract(tr_k["next_obs_env"], tr_k["next_rm_state"],
                                                   tr_k["label"]))
            counted = jnp.ones_like(term) if self.config.self_loops else (z != z2)
            if replay.VALID in tr_k:  # a host env's dropped step is no transition: not counted
                counted = counted & jnp.any(tr_k[replay.VALID], axis=-1)
            w = counted.astype(jnp.float32)
            counts = counts.at[z, c, z2].add(w)
            reward_sum = reward_sum.at[z, c].add(w * jnp.asarray(reward, jnp.float32))
            ended = tr_k["terminated"] | tr_k["truncated"]
            entry = prev_label
            prev_label = jnp.where(ended, 0, tr_k["label"]).astype(jnp.int32)
            return (counts, reward_sum, prev_label), StepTags(z, z2, c, term, entry)

        (counts, reward_sum, prev_label), out = jax.lax.scan(
            one_step, (state.counts, state.reward_sum, state.prev_label),
            (tr, category, steps["reward"], terminal))
        return state._replace(counts=counts, reward_sum=reward_sum, prev_label=prev_label), out

    def solve(self, state: AbstractState) -> AbstractState:
        """Count the iteration; re-run value iteration when ``iteration % update_every == 0``."""
        it = state.iteration + 1
        cfg = self.config

        def rerun(s):
            return value_iteration(s.counts, s.reward_sum, cfg.gamma, cfg.vi_iterations)

        due = (it % cfg.update_every) == 0
        value = (rerun(state) if cfg.update_every == 1
                 else jax.lax.cond(due, rerun, lambda s: s.value, state))
        return state._replace(value=value, iteration=it)

    def row_tags(self, steps: dict, tags: StepTags, crm: bool = False) -> RowTags:
        """The :class:`RowTags` of the algorithm's rows of these steps: the real rows'
        (``[K, N]``) under CPB; under CRM every counterfactual row's (``[K, N, U]``: row ``u``
        is the state ``(obs, u, entry label)``, its next state ``(obs', u'_u, label)``, the end
        state where that row is terminal, as :func:`rmjax.experience.rows.counterfactual_rows`)."""
        if not crm:
            return RowTags(tags.z, tags.next_z, tags.category)
        tr, rec = steps["transition"], steps["crm"]
        U, Z = self.num_rm_states, self.num_states
        lead = tuple(jnp.shape(tr["rm_state"]))
        rows = lambda x: _broadcast_rows(x, lead, U)  # noqa: E731
        u = jnp.broadcast_to(jnp.arange(U, dtype=jnp.int32), lead + (U,))
        next_u = jnp.asarray(rec["next_state"], jnp.int32)
        terminal = rec["done"] | rows(tr["env_terminated"]) | (next_u >= U)
        z = self._abstract(rows(tr["obs_env"]), u, rows(tags.entry_label))
        z2 = jnp.where(terminal, Z, self._abstract(rows(tr["next_obs_env"]), next_u,
                                                   rows(tr["label"])))
        return RowTags(z, z2, rows(tags.category))

    def update(self, state: AbstractState, steps: dict,
               crm: bool = False) -> tuple[AbstractState, RowTags]:
        """One iteration: count the real steps, re-solve when due, and return the rows' tags
        (:meth:`row_tags`). Drivers call this once per iteration, then shape with the new
        ``state.value`` (:meth:`shape_rows` or :meth:`shaping_term`)."""
        state, tags = self.observe(state, steps)
        return self.solve(state), self.row_tags(steps, tags, crm)

    def shaping_term(self, value: jax.Array, z, z2, c, terminal) -> jax.Array:
        """``F = gamma_l * Phi(s') - Phi(s)`` (``Phi(s') = 0`` when terminal), masked by
        category: the reusable part (``value``: an :class:`AbstractState`'s)."""
        F = potential_shaping(value, z, z2, terminal, self.learner_gamma)
        return jnp.where(self.shaped[c], F, 0.0)

    def shape_rows(self, value: jax.Array, rows: Batch) -> Batch:
        """``rows`` (with their :class:`RowTags` in ``rows.tags``) with ``F`` under the
        potential ``value`` added to their rewards: the replay's rows at sample time."""
        t = rows.tags
        terminal = rows.terminal | (rows.next_rm_state >= self.num_rm_states)
        F = self.shaping_term(value, t.z, t.next_z, t.category, terminal)
        return rows._replace(reward=rows.reward + F.astype(rows.reward.dtype))

    def shape(self, state: AbstractState, steps: dict, rows: Batch, crm: bool = False):
        """Online learners: observe the iteration, update V when due, and add F to the rows'
        rewards (``rows``: the real rows ``[K, N]``, or ``[K, N, U]`` under CRM)."""
        state, tags = self.update(state, steps, crm)
        return state, self.shape_rows(state.value, rows._replace(tags=tags))


def make(config: AbstractMDPConfig, env, learner_gamma) -> AbstractShaping:
    """The run's abstract-MDP shaping (``ValueError`` with a one-line message on bad config)."""
    num_actions = getattr(env.unwrapped, "num_actions", None)
    abstraction = get_abstraction(config.abstraction, env)
    U = int(env.rm.num_states)
    if isinstance(config.categories, str):
        cats = _import("categories", config.categories)(env)
        if (not isinstance(cats, ActionCategories) or isinstance(cats.num_categories, bool)
                or not isinstance(cats.num_categories, int) or cats.num_categories < 1):
            raise ValueError(f"abstract_mdp.categories '{config.categories}' must return "
                             "ActionCategories(num_categories >= 1, fn)")
        C = cats.num_categories
        return AbstractShaping(config, abstraction, None, config.shaped_mask(C), learner_gamma,
                               U, C, cats.fn, 0 if num_actions is not None else 1)
    if num_actions is None:  # continuous actions: one category unless a factory is given
        if config.categories is not None:
            raise ValueError("abstract_mdp.categories as a list needs discrete actions; for "
                             "continuous actions give 'package.module:factory' (default: one "
                             "category)")
        return AbstractShaping(config, abstraction, None, config.shaped_mask(1), learner_gamma,
                               U, 1, None, 1)
    C = 1 if config.categories is None else max(config.categories) + 1
    return AbstractShaping(config, abstraction, config.category_table(int(num_actions)),
                           config.shaped_mask(C), learner_gamma, U, C)
