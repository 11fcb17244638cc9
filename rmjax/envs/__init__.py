"""Environments: brax base envs, tasks (env + labels + features + RM), the RM product wrapper.

- :func:`make` ``(name, **overrides) -> RMProductEnv``, :func:`make_task` ``-> Task``,
  :func:`names` (``swimmer-circle``, ``cheetah-rm1``, ``cheetah-rm2``, ``office-t1`` ..
  ``office-t4``, ``office``, ``craft-m1``, ``craft-single-m1``, ``water-m1``,
  ``water-single-m1``; the host tasks ``doom-basic``, ``doom-defend``, ``doom-health``,
  ``doom-deathmatch``, ``doom-wayhome``, ``host-corridor``: :mod:`rmjax.hostenv`),
  :func:`register` for more.
- :class:`Task`, :class:`RMProductEnv`, :class:`NanGuard` (NaN physics ends the episode);
  modules ``swimmer``, ``cheetah``, ``office``, ``craft``, ``water`` (docs/worlds.md).
"""

from __future__ import annotations

from rmjax.envs.base import Task
from rmjax.envs.cheetah import NanGuard
from rmjax.envs.product import RMProductEnv
from rmjax.envs.registry import make, make_task, names, register


__all__ = ["NanGuard", "RMProductEnv", "Task", "make", "make_task", "names", "register"]
