"""Task registry: names -> :class:`~rmjax.envs.base.Task` factories -> product environments.

``make_task(name, **overrides)`` builds the task (environment, labels, features, compiled RM,
episode length); ``make(name, **overrides)`` wraps it in :class:`RMProductEnv`; ``names()``
lists the registered names. Factories are imported lazily, so listing names (or building an
office task) never imports MJX. ``overrides`` go to the task's factory (e.g.
``episode_length=200``; for the swimmer also ``iterations=None`` to keep MuJoCo's solver
defaults; for the cheetah any brax ``halfcheetah`` keyword; for the craft and water worlds
``map`` and ``rm``, see :mod:`rmjax.envs.craft` and :mod:`rmjax.envs.water`).

Other tasks (e.g. a brax environment with a user-written label function) can be added with
:func:`register`.
"""

from __future__ import annotations

import difflib
import importlib
from typing import Callable

from rmjax.envs.base import Task
from rmjax.errors import UserError

TaskFactory = Callable[..., Task]

# name -> ("module:function", fixed args); resolved on first use.
_LAZY: dict[str, tuple[str, tuple]] = {
    "swimmer-circle": ("rmjax.envs.swimmer:make_task", ()),
    "cheetah-rm1": ("rmjax.envs.cheetah:make_task", (1,)),
    "cheetah-rm2": ("rmjax.envs.cheetah:make_task", (2,)),
    **{f"office-t{i}": ("rmjax.envs.office:make_office_task", (f"office-t{i}",))
       for i in range(1, 5)},
    "office": ("rmjax.envs.office:make_office_task", ("office",)),
    # SPEC 2.4; options map (0..10 or a map file) and rm (an RM file or a list of files).
    **{name: ("rmjax.envs.craft:make_craft_task", (name,))
       for name in ("craft-m1", "craft-single-m1")},
    **{name: ("rmjax.envs.water:make_water_task", (name,))
       for name in ("water-m1", "water-single-m1")},
}
_FACTORIES: dict[str, TaskFactory] = {}

# The learner a task runs unless the config names one (``learner``); tasks not listed: DDPG.
_DEFAULT_LEARNER: dict[str, str] = {
    **{f"office-t{i}": "qlearning" for i in range(1, 5)},
    "office": "qlearning",
    **{name: "qlearning" for name in ("craft-m1", "craft-single-m1")},
    **{name: "dqn" for name in ("water-m1", "water-single-m1")},  # SPEC 2.4: the RM code's deepq
}


def register(name: str, factory: TaskFactory, *, overwrite: bool = False,
             default_learner: str = "ddpg") -> None:
    """Register ``factory(**overrides) -> Task`` under ``name``, run by ``default_learner``
    unless a config names another."""
    if not overwrite and (name in _FACTORIES or name in _LAZY):
        raise ValueError(f"task '{name}' is already registered")
    _LAZY.pop(name, None)
    _FACTORIES[name] = factory
    _DEFAULT_LEARNER[name] = default_learner


def default_learner(name: str) -> str:
    """The learner task ``name`` declares as its default."""
    if name not in _LAZY and name not in _FACTORIES:
        raise _unknown(name)
    return _DEFAULT_LEARNER.get(name, "ddpg")


def names() -> tuple[str, ...]:
    """Every registered task name, in registration order."""
    return tuple(dict.fromkeys([*_LAZY, *_FACTORIES]))


def _unknown(name: str) -> UserError:
    close = difflib.get_close_matches(str(name), names(), n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    return UserError(f"unknown environment '{name}'{hint}: expected one of {', '.join(names())}")


def _factory(name: str) -> TaskFactory:
    if name in _FACTORIES:
        return _FACTORIES[name]
    if name not in _LAZY:
        raise _unknown(name)
    target, args = _LAZY[name]
    module, func = target.split(":")
    fn = getattr(importlib.import_module(module), func)
    return lambda **kw: fn(*args, **kw)


def make_task(name: str, **overrides) -> Task:
    """The task registered as ``name``; unknown names raise :class:`UserError`."""
    try:
        return _factory(name)(**overrides)
    except TypeError as exc:
        if overrides and "unexpected keyword" in str(exc):
            raise UserError(f"environment '{name}': {exc}") from None
        raise


def make(name: str, **overrides):
    """The product environment (env x RM) of task ``name``."""
    from rmjax.envs.product import RMProductEnv

    return RMProductEnv(make_task(name, **overrides))
