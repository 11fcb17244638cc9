"""Learner names -> learner modules. Adding a learner is one file with a ``LEARNER`` spec
(:class:`~rmjax.agents.base.LearnerSpec`: its config class, ranges and export) plus one line
here, or one :func:`register` call (a plugin or a test); see docs/learners.md. Its config
table (``[myq]`` in TOML, ``--set myq.lr=...``) then exists with nothing else to edit.

Entries are ``name: (module, option_defaults)``; modules are imported on first use. Several
names may share a module and config table with different defaults (``ddqn`` is ``dqn`` with
double Q-learning on). An installed package adds its learners as entry points of the group
``rmjax.learners`` (``myq = "mypackage.myq"``: name = module), read on first use.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.metadata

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
# The learner a task runs when neither it nor the config names one, by its action space.
_BY_ACTION_SPACE = {"discrete": "qlearning", "continuous": "ddpg"}
ENTRY_POINTS = "rmjax.learners"
_plugins_read = False


def _read_plugins() -> None:
    global _plugins_read
    if not _plugins_read:
        _plugins_read = True
        for ep in importlib.metadata.entry_points(group=ENTRY_POINTS):
            _LEARNERS.setdefault(ep.name, (ep.value, {}))


def register(name: str, module: str, **option_defaults) -> None:
    """Register learner ``name``: the ``LEARNER`` spec of ``module`` (imported on first use),
    with ``option_defaults`` over its table's defaults."""
    _LEARNERS[name] = (module, dict(option_defaults))


def names() -> tuple[str, ...]:
    _read_plugins()
    return tuple(_LEARNERS)


def get(name: str) -> LearnerSpec:
    """The spec of learner ``name``; ``KeyError`` with the valid names when unknown."""
    _read_plugins()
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


def table_spec(table: str) -> LearnerSpec:
    """The spec of the first learner whose config table is ``table`` (learners sharing a
    table share its config class: ``dqn`` and ``ddqn``); ``KeyError`` when none is."""
    for name in names():
        spec = get(name)
        if spec.table == table:
            return spec
    raise KeyError(f"unknown learner table {table!r}")


def default_for(action_space: str) -> str:
    """The learner for a task that names none: tabular ``qlearning`` for discrete actions,
    else ``ddpg``."""
    return _BY_ACTION_SPACE[action_space]
