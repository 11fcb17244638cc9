"""What every learner is: a few pure functions over its own state, knowing nothing of reward
machines.

A learner module (one file: ``ddpg.py``, ``qlearning.py``, ...) defines a config class and a
module-level :class:`LearnerSpec` named ``LEARNER``; :mod:`rmjax.agents.registry` maps names
to those specs. ``LearnerSpec.build(config, sizes)`` returns the :class:`Learner`: the
functions a driver (:mod:`rmjax.train.drivers`) calls.

The observations a learner sees are built by the experience layer (:mod:`rmjax.experience`):
a float vector ``obs_env ++ one_hot(rm_state)`` for network learners (``obs_kind="vector"``),
or an integer product-state index ``cell * U + rm_state`` for tabular ones
(``obs_kind="index"``). A learner trains on :class:`Transition` batches of such observations.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp

# The batch a learner trains on is the experience layer's type; learners import it from here.
from rmjax.experience.rows import Transition  # noqa: F401

ACTION_SPACES = ("discrete", "continuous")
DRIVERS = ("online", "off-policy", "hierarchical", "on-policy")


# Reserved metrics key: a learner that trains on prioritized replay returns the per-row |TD
# error| of its batch under this key (``f32[B]``, rows in batch order); the off-policy driver
# pops it (it is not a metric) and turns it into the rows' new priorities.
TD_ABS_KEY = "_td_abs"


@dataclasses.dataclass(frozen=True)
class PrioritySpec:
    """What a learner asks of prioritized replay (Schaul et al. 2016, proportional variant):
    a row is drawn with probability ``p_i^alpha / sum_k p_k^alpha``, its priority ``p_i`` is
    ``|TD| + eps`` after it was last trained on (new rows: the largest priority so far), and
    its loss is weighted by ``(N P(i))^-beta / max_k (N P(k))^-beta`` with ``beta`` annealed
    linearly from ``beta0`` to 1 over the run's environment steps. The driver owns all of it
    (:mod:`rmjax.experience.prioritized`); the learner only weights its loss by
    ``Transition.weight`` and returns ``|TD|`` under :data:`TD_ABS_KEY`."""

    alpha: float = 0.6
    beta0: float = 0.4
    eps: float = 1e-6


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Static sizes a learner is built for."""

    obs_size: int  # length of the network input, or number of discrete states (index obs)
    action_size: int  # continuous: action dimensions; discrete: 1
    num_actions: int | None = None  # discrete action spaces only
    total_steps: int | None = None  # environment steps the run trains for (schedules)
    num_envs: int | None = None  # parallel environments per seed (on-policy rollouts' width)
    obs_dtype: str = "float32"  # the environment observation's dtype (uint8: Doom frames)


def _no_actor_state(state, key, num_envs):
    return ()


def _keep_actor_state(state, actor_state, ended):
    return actor_state


@dataclasses.dataclass(frozen=True)
class Learner:
    """The functions of one built learner (all pure; jit/vmap/scan them freely).

    ``init``, ``act``, ``update`` and ``is_finite`` are required; the optional hooks
    (``observe``, ``adapt``, ``count_steps``, ``learn_record``, ``diagnostics``, per-environment
    actor state) and settings (``batch_size``, ``gamma``, ``learning_starts``, ``priorities``)
    are what the drivers (:mod:`rmjax.train.drivers`) call or read. Every field, its signature
    and when a driver uses it: docs/learners.md, "3. `build` and the `Learner` it returns" and
    "Module notes: base.Learner".
    """

    init: Callable[[jax.Array], Any]
    act: Callable[..., tuple[jax.Array, Any]]
    update: Callable[[Any, Transition, jax.Array], tuple[Any, dict]]
    is_finite: Callable[[Any], jax.Array]
    batch_size: int = 1  # rows per update (per real transition; the driver scales for CRM)
    gamma: Any = 0.99  # the discount it bootstraps with (RS shaping uses it too)
    init_actor_state: Callable[[Any, jax.Array, int], Any] = _no_actor_state
    end_episodes: Callable[[Any, Any, jax.Array], Any] = _keep_actor_state
    observe: Callable[..., Any] | None = None
    adapt: Callable[[Any, jax.Array, jax.Array], Any] | None = None
    adapt_interval: int = 50
    count_steps: Callable[[Any, int], Any] | None = None
    learning_starts: int = 0
    priorities: PrioritySpec | None = None
    learn_record: Callable[..., tuple[Any, Any, dict]] | None = None
    diagnostics: Callable[[Any, Any], dict] | None = None
    info: dict = dataclasses.field(default_factory=dict)  # static facts for the run record


@dataclasses.dataclass(frozen=True)
class Range:
    """An allowed interval of a learner setting (``integer``: whole numbers only)."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    integer: bool = False

    def contains(self, x: float) -> bool:
        if x != x:  # NaN
            return False
        if self.low is not None and (x <= self.low if self.low_open else x < self.low):
            return False
        return self.high is None or (x < self.high if self.high_open else x <= self.high)

    def text(self) -> str:
        if self.low is not None and self.high is not None:
            return (f"in {'(' if self.low_open else '['}{self.low:g}, "
                    f"{self.high:g}{')' if self.high_open else ']'}")
        if self.low is not None:
            return f"{'>' if self.low_open else '>='} {self.low:g}"
        if self.high is not None:
            return f"{'<' if self.high_open else '<='} {self.high:g}"
        return ""


_POSITIVE, _UNIT = Range(0, low_open=True), Range(0, 1)
_NON_NEGATIVE, _SIZE = Range(0), Range(1, integer=True)
# The ranges of learner settings by key name (shell patterns, first match wins): every
# learner's spec starts from these (``LearnerSpec.ranges``), so a new learner's keys get them
# by following the usual names. Keys named in ``LAYER_KEYS`` are lists of layer widths.
RANGES: tuple[tuple[str, Range], ...] = (
    ("lr", _POSITIVE), ("*_lr", _POSITIVE),
    ("gamma", Range(0, 1, low_open=True)),
    ("epsilon", _UNIT), ("*_epsilon", _UNIT), ("exploration_*_eps", _UNIT),
    ("exploration_fraction", _UNIT), ("beta0", _UNIT), ("gae_lambda", _UNIT),
    ("tau", Range(0, 1, low_open=True)),
    ("batch_size", _SIZE), ("*buffer_size", _SIZE), ("epochs", _SIZE), ("minibatches", _SIZE),
    ("*_every", _SIZE), ("policy_delay", _SIZE), ("learning_starts", Range(0, integer=True)),
    ("*_coef", _NON_NEGATIVE), ("*_stddev", _NON_NEGATIVE), ("*_noise", _NON_NEGATIVE),
    ("noise_clip", _NON_NEGATIVE), ("critic_l2", _NON_NEGATIVE), ("alpha", _NON_NEGATIVE),
    ("clip_eps", _POSITIVE), ("eps", _POSITIVE), ("huber_delta", _POSITIVE),
    # a gradient-norm clip of 0 is "no clip" where a learner allows it (a2c); PPO's own check
    # refuses it when its table is built
    ("*grad_norm*", _NON_NEGATIVE), ("obs_clip", _POSITIVE), ("reward_clip", _POSITIVE),
    ("init_alpha", _POSITIVE),
)
LAYER_KEYS = ("hidden", "*_hidden")


@dataclasses.dataclass(frozen=True)
class LearnerSpec:
    """A learner as the registry knows it.

    ``config_cls`` validates the learner's config table (its field names are the valid keys,
    plus ``extra_keys``); ``build(options: dict, sizes: Sizes) -> Learner`` turns the table
    into the learner (raising ``ValueError``/``TypeError`` on bad values, which the caller
    reports as one-line errors). ``driver`` is how it learns: ``online`` (every collected
    step's rows in order, no replay) or ``off-policy`` (replay buffer, ``updates`` per
    iteration) or ``hierarchical`` (the learner gets the loop's raw record and its actor state:
``Learner.learn_record``; a hierarchical learner is reward-machine aware, built as
``build(options, sizes, rm=CompiledRM, shaping=bool)``). ``schedule`` gives the default ``steps_per_iteration`` and
    ``updates_per_iteration``; ``task_defaults`` the run settings a task using this learner
    starts from. Its config table is ``table``: keys from ``config_cls`` (types from its
    defaults) and ``extra_keys``, value ranges from ``ranges`` (by key name). ``export(state,
    info, num_actions, action_size) -> (spec, arrays)`` writes its greedy actor for ``rmjax
    export`` (:mod:`rmjax.agents.export_ops`); ``None``: not exportable, ``export_note`` says
    why.
    """

    name: str
    table: str
    config_cls: type
    build: Callable[[dict, Sizes], Learner]
    action_spaces: tuple[str, ...]
    driver: str
    obs_kind: str = "vector"  # "vector" (network input) or "index" (product-state index)
    extra_keys: tuple[str, ...] = ()
    schedule: tuple[int, int] = (1, 1)  # default (steps_per_iteration, updates_per_iteration)
    task_defaults: dict = dataclasses.field(default_factory=dict)
    option_defaults: dict = dataclasses.field(default_factory=dict)  # e.g. ddqn: double=True
    # a family of specs (HRM: tabular or deep): variant(the task's own learner's spec | None,
    # action space | None, the learner's table) -> the spec a run uses (its build, obs_kind,
    # task_defaults); the driver looks the task's learner up
    variant: Callable[[Any, Any, dict], "LearnerSpec"] | None = None
    ranges: tuple[tuple[str, Range], ...] = RANGES
    export: Callable[..., tuple[dict, dict]] | None = None
    export_note: str = ""

    def __post_init__(self):
        assert self.driver in DRIVERS, self.driver
        assert all(s in ACTION_SPACES for s in self.action_spaces), self.action_spaces

    def valid_keys(self) -> list[str]:
        return sorted({f.name for f in dataclasses.fields(self.config_cls)}
                      | set(self.extra_keys))


def config_from_table(config_cls, options: dict):
    """``config_cls(**options)`` with a list-valued ``hidden`` (TOML and JSON have no tuples)
    as the tuple the frozen config holds; a learner's ``config_from_options`` for a table that
    is just its config's fields."""
    opts = dict(options)
    if isinstance(opts.get("hidden"), (list, tuple)):
        opts["hidden"] = tuple(opts["hidden"])
    return config_cls(**opts)


def config_table(cfg) -> dict:
    """A config dataclass as its table (the run record's ``info``)."""
    return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}


def all_finite(tree) -> jax.Array:
    """True when every floating leaf of ``tree`` is finite."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)
              if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.bool_(True)
