"""Learner names -> learner modules. Adding a learner is one file with a ``LEARNER`` spec
(:class:`~rmjax.agents.base.LearnerSpec`) plus one line here (and its config table in
``rmjax.train.config.LEARNER_TABLES``); see docs/learners.md.

Entries are ``name: (module, option_defaults)``; modules are imported on first use. Several
names may share a module and config table with different defaults (``ddqn`` is ``dqn`` with
double Q-learning on).
"""

from __future__ import annotations

import dataclasses
import importlib

from rmjax.agents.base import LearnerSpec

_LEARNERS: dict[str, tuple[str, dict]] = {
    "qlearning": ("rmjax.agents.qlearning", {}),
    "ddpg": ("rmjax.agents.ddpg", {}),
    "dqn": ("rmjax.agents.dqn", {}),
    "ddqn": ("rmjax.agents.dqn", {"double": True}),
    "td3": ("rmjax.agents.td3", {}),
    "sac": ("rmjax.agents.sac", {}),
    "hrm": ("rmjax.agents.hrm", {}),
    "ppo": ("rmjax.agents.ppo", {}),
    "a2c": ("rmjax.agents.a2c", {}),
}


def names() -> tuple[str, ...]:
    return tuple(_LEARNERS)


def get(name: str) -> LearnerSpec:
    """The spec of learner ``name``; ``KeyError`` with the valid names when unknown."""
    if name not in _LEARNERS:
        raise KeyError(f"unknown learner '{name}' (valid: {', '.join(names())})")
    module, defaults = _LEARNERS[name]
    spec = importlib.import_module(module).LEARNER
    if name != spec.name or defaults:
        spec = dataclasses.replace(spec, name=name,
                                   option_defaults={**spec.option_defaults, **defaults})
    return spec


def tables() -> tuple[str, ...]:
    """Every learner config table name (``ddpg``, ``qlearning``, ``dqn``, ...), once each."""
    return tuple(dict.fromkeys(get(n).table for n in names()))
