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
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

ACTION_SPACES = ("discrete", "continuous")
DRIVERS = ("online", "off-policy")


class Transition(NamedTuple):
    """A batch of experiences as a learner sees them (any leading shape)."""

    obs: jax.Array  # f32[..., D] network input, or int32[...] state index
    action: jax.Array  # f32[..., A], or int32[...] for discrete actions
    reward: jax.Array  # f32[...]
    next_obs: jax.Array
    terminal: jax.Array  # bool[...]: the target must not bootstrap


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Static sizes a learner is built for."""

    obs_size: int  # length of the network input, or number of discrete states (index obs)
    action_size: int  # continuous: action dimensions; discrete: 1
    num_actions: int | None = None  # discrete action spaces only


def _no_actor_state(state, key, num_envs):
    return ()


def _keep_actor_state(state, actor_state, ended):
    return actor_state


@dataclasses.dataclass(frozen=True)
class Learner:
    """The functions of one built learner (all pure; jit/vmap/scan them freely).

    - ``init(key) -> state``
    - ``act(state, obs [N, ...], actor_state, key, explore) -> (actions [N, ...], actor_state)``;
      greedy acting (``explore=False``) needs no actor state (pass ``None``).
    - ``update(state, batch: Transition, key) -> (state, metrics)``: one learning step.
    - ``init_actor_state(state, key, N)`` / ``end_episodes(state, actor_state, ended[N])``: what
      acting keeps per environment (DDPG's per-episode perturbed actors); ``()`` by default.
    - ``observe(state, obs [..., D], mask | None) -> state``: the inputs stored in the replay
      (DDPG's observation normaliser); ``None`` when the learner keeps no statistics.
    - ``adapt(state, obs [B, D], key) -> state``: a periodic adjustment from a sampled batch of
      inputs every ``adapt_interval`` updates, once the replay holds a batch (DDPG's parameter
      noise); ``None`` when there is none.
    - ``is_finite(state) -> bool``: no NaN/inf in the parameters.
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
    info: dict = dataclasses.field(default_factory=dict)  # static facts for the run record


@dataclasses.dataclass(frozen=True)
class LearnerSpec:
    """A learner as the registry knows it.

    ``config_cls`` validates the learner's config table (its field names are the valid keys,
    plus ``extra_keys``); ``build(options: dict, sizes: Sizes) -> Learner`` turns the table
    into the learner (raising ``ValueError``/``TypeError`` on bad values, which the caller
    reports as one-line errors). ``driver`` is how it learns: ``online`` (every collected
    step's rows in order, no replay) or ``off-policy`` (replay buffer, ``updates`` per
    iteration). ``schedule`` gives the default ``steps_per_iteration`` and
    ``updates_per_iteration``; ``task_defaults`` the run settings a task using this learner
    starts from.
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

    def __post_init__(self):
        assert self.driver in DRIVERS, self.driver
        assert all(s in ACTION_SPACES for s in self.action_spaces), self.action_spaces

    def valid_keys(self) -> list[str]:
        return sorted({f.name for f in dataclasses.fields(self.config_cls)}
                      | set(self.extra_keys))


def all_finite(tree) -> jax.Array:
    """True when every floating leaf of ``tree`` is finite."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)
              if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.bool_(True)
