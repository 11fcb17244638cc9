"""rmjax: reward machines, counterfactual experiences and DDPG on MuJoCo MJX, in JAX.

Importing the package exposes every CPU core as a JAX device (``jax_num_cpu_devices``) so
that batched seeds can be sharded over them. Set ``RMJAX_CPU_DEVICES`` to override the
count (``1`` disables the split). This must happen before JAX initialises its backends, so
import ``rmjax`` before running any JAX computation.
"""

from __future__ import annotations

import os

__version__ = "0.1.0"


def _expose_cpu_devices() -> None:
    import jax

    wanted = int(os.environ.get("RMJAX_CPU_DEVICES", str(os.cpu_count() or 1)))
    try:
        jax.config.update("jax_num_cpu_devices", max(1, wanted))
    except RuntimeError:
        # Backends already initialised by the caller: keep whatever they chose.
        pass


_expose_cpu_devices()
