"""Silence the two lines MuJoCo MJX prints on every import when NVIDIA Warp is absent.

``mujoco/mjx/warp/__init__.py`` (mujoco-mjx 3.17) tries ``import warp`` and the bundled
``mujoco_warp`` and *prints* (to stdout, not through ``logging`` or ``warnings``)::

    Failed to import warp: No module named 'warp'
    Failed to import mujoco_warp: No module named 'warp'

rmjax never uses the Warp backend, so these lines are noise on every command, and on stdout
they would also corrupt the JSON that ``rmjax train`` prints. :func:`install` adds a
``sys.meta_path`` finder that, when ``mujoco.mjx.warp`` is first imported, runs that module
with stdout captured and writes back every captured line except those two. Nothing is
imported early (the hook costs nothing until MJX is imported), and other output of the
module passes through unchanged. ``RMJAX_SHOW_WARP_IMPORT=1`` turns the filter off.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import io
import os
import sys

TARGET = "mujoco.mjx.warp"
DROPPED_PREFIXES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def _filtered_write(text: str) -> None:
    kept = [line for line in text.splitlines(keepends=True)
            if not line.startswith(DROPPED_PREFIXES)]
    if kept:
        sys.stdout.write("".join(kept))


class _QuietLoader(importlib.abc.Loader):
    """Wraps the real loader; runs the module with stdout captured and filtered."""

    def __init__(self, inner):
        self._inner = inner

    def create_module(self, spec):
        return self._inner.create_module(spec)

    def exec_module(self, module):
        buf = io.StringIO()
        try:
            with contextlib.redirect_stdout(buf):
                self._inner.exec_module(module)
        finally:
            _filtered_write(buf.getvalue())

    def __getattr__(self, name):  # get_source, get_resource_reader, is_package, ...
        return getattr(self._inner, name)


class _QuietWarpFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path, target=None):
        if fullname != TARGET:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(fullname, path, target)
            if spec is not None:
                break
        else:
            return None
        if spec.loader is not None:
            spec.loader = _QuietLoader(spec.loader)
        return spec


def install() -> None:
    """Add the finder (idempotent; a no-op once MJX's warp module is imported)."""
    if os.environ.get("RMJAX_SHOW_WARP_IMPORT") == "1" or TARGET in sys.modules:
        return
    if not any(isinstance(f, _QuietWarpFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _QuietWarpFinder())
