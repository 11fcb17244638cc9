"""Tasks: a base environment plus what it takes to run a reward machine on top of it."""

from __future__ import annotations

import dataclasses
from typing import Callable, Mapping

import jax
from brax.envs.base import Env, State

from rmjax.rm.compiled import CompiledRM

LabelFn = Callable[[State, jax.Array, State], jax.Array]
"""``label_fn(state, action, next_state) -> bool[len(prop_names)]``: propositions true after a step."""

FeatureFn = Callable[[State, jax.Array, State], Mapping[str, jax.Array]]
"""``feature_fn(state, action, next_state) -> {name: f32}``: reward terms an RM may weight."""

EventFn = Callable[[jax.Array, jax.Array, jax.Array], Mapping[str, jax.Array]]
"""``event_fn(rm_state, next_rm_state, label) -> {name: f32}``: task-specific counts (laps)."""


def _no_events(rm_state, next_rm_state, label):
    return {}


@dataclasses.dataclass(frozen=True)
class Task:
    """Everything the product wrapper needs to run ``rm`` over ``env``.

    ``env`` knows nothing of reward machines; its own reward is ignored (the RM pays), its
    own ``done`` counts as environment termination (e.g. NaN physics).
    """

    name: str
    env: Env
    prop_names: tuple[str, ...]
    label_fn: LabelFn
    feature_fn: FeatureFn
    rm: CompiledRM
    episode_length: int
    event_fn: EventFn = _no_events
    description: str = ""
    # An exact oracle exists (the office and craft grids, rmjax.envs.grid_oracle): metrics
    # are normalised by its optimal and epsilon-greedy reward rates.
    has_oracle: bool = False
    # Diagnostic (off by default; SPEC 1.2 bootstraps through time limits): the step that hits
    # ``episode_length`` counts as an environment termination, as the original stores
    # gym's TimeLimit end (no bootstrap, CRM rows terminal too).
    time_limit_terminal: bool = False
