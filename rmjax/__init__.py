"""rmjax: reinforcement learning with reward machines in JAX: CPB, CRM, RS and HRM over MJX, grid,
water and ViZDoom tasks, with tabular, DQN-family, DDPG-family and on-policy learners.

Importing the package fixes the number of JAX CPU devices (``jax_num_cpu_devices``) to
``RMJAX_CPU_DEVICES``, default 1: the engine uses every core with one single-device
*process* per core (:mod:`rmjax.train.processes`); ``RMJAX_CPU_DEVICES=2`` with
``--processes inline`` shards the seeds over two devices of one process instead (see
docs/performance.md for both). This must happen before JAX initialises its backends, so
import ``rmjax`` before running any JAX computation.
"""

from __future__ import annotations

import os

__version__ = "0.1.0"


# The hangs of multi-seed runs (jaxlib 0.10.2) were LAPACK QR custom calls (flax's orthogonal
# init under vmap) that split their batch over XLA's intra-op pool and block pool threads
# waiting for it: two at once deadlock a 2-thread pool. rmjax.agents.networks.orthogonal
# avoids LAPACK; XLA's concurrency-optimised CPU scheduler, which runs more such calls at
# once, stays off as well (no measured speed cost; tests/test_xla_workaround.py).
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
# Host-environment workers (rmjax.hostenv.worker) run numpy and the engine only: no JAX.
if os.environ.get("RMJAX_HOST_WORKER") != "1":
    _expose_cpu_devices()

# MJX prints "Failed to import warp ..." on import when NVIDIA Warp is absent: drop those lines.
from rmjax import _quiet  # noqa: E402

_quiet.install()


def __getattr__(name: str):
    # ``rmjax.run`` (rmjax.api.run) without importing the engine with the package.
    if name == "run":
        from rmjax.api import run

        return run
    raise AttributeError(f"module 'rmjax' has no attribute {name!r}")
