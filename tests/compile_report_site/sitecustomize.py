"""Installs tests/compile_report.py's listeners in processes the tests start, once JAX loads.

Only on PYTHONPATH when RMJAX_COMPILE_REPORT is set (tests/conftest.py puts it there).
"""

import importlib.abc
import importlib.util
import os
import sys

_TESTS = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class _AfterJax(importlib.abc.MetaPathFinder):
    """Wraps the loading of the ``jax`` package so the listeners register right after it."""

    def find_spec(self, name, path=None, target=None):
        if name != "jax":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec("jax")
        if spec is None or spec.loader is None:
            return spec
        load = spec.loader.exec_module

        def exec_module(module):
            load(module)
            sys.path.insert(0, _TESTS)
            try:
                import compile_report
            finally:
                sys.path.remove(_TESTS)
            compile_report.install()

        spec.loader.exec_module = exec_module
        return spec


if os.environ.get("RMJAX_COMPILE_REPORT"):
    sys.meta_path.insert(0, _AfterJax())
