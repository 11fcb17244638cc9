"""rmjax: reward machines, counterfactual experiences and DDPG on MuJoCo MJX, in JAX.

Importing the package fixes the number of JAX CPU devices (``jax_num_cpu_devices``) to
``RMJAX_CPU_DEVICES``, default 1. Several CPU devices in one process hang at random under
jaxlib 0.10.2 (two executions in flight at once deadlock XLA's CPU runtime), so the engine
uses every core with one single-device *process* per core instead
(:mod:`rmjax.train.processes`). This must happen before JAX initialises its backends, so
import ``rmjax`` before running any JAX computation.
"""

from __future__ import annotations

import os

__version__ = "0.1.0"


# XLA's concurrency-optimised CPU scheduler (jaxlib 0.10.2) can deadlock: a jitted, vmapped
# init of several orthogonal-initialised layers over >= 4 keys never returns (every XLA
# thread waits). That is exactly DDPG's init for 4+ seeds. Turning that scheduler off fixes it
# at no measured speed cost; tests/test_xla_workaround.py guards it.
_XLA_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"


def _avoid_xla_cpu_scheduler_deadlock() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_enable_concurrency_optimized_scheduler" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {_XLA_SCHEDULER_FLAG}".strip()


def _expose_cpu_devices() -> None:
    import jax

    wanted = int(os.environ.get("RMJAX_CPU_DEVICES", "1"))
    try:
        jax.config.update("jax_num_cpu_devices", max(1, wanted))
    except RuntimeError:
        # Backends already initialised by the caller: keep whatever they chose.
        pass


_avoid_xla_cpu_scheduler_deadlock()
_expose_cpu_devices()
