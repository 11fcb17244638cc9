"""Persistent XLA compilation cache for every rmjax process (CLI, seed workers, Ray tasks,
benchmarks): MJX functions take 10-40 s to compile, so each is compiled once per machine."""

from __future__ import annotations

import os
import pathlib


def enable_compilation_cache() -> None:
    import jax

    default = pathlib.Path(os.environ.get("XDG_CACHE_HOME", pathlib.Path.home() / ".cache"))
    cache_dir = os.environ.get("JAX_COMPILATION_CACHE_DIR", str(default / "rmjax" / "jax"))
    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
