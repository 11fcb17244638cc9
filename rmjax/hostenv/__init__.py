"""Host environments: Gymnasium-style environments that cannot run inside ``jit`` (ViZDoom),
stepped in parallel worker processes, with the reward machine still stepped in JAX.

- :mod:`rmjax.hostenv.pool`: :class:`~rmjax.hostenv.pool.HostEnvPool`, a vectorised pool of
  host environments in worker processes that share one memory block with the parent; dead or
  hung workers are restarted and their episodes dropped and counted. numpy only.
- :mod:`rmjax.hostenv.worker`: the worker process (``python -m rmjax.hostenv.worker``).
- :mod:`rmjax.hostenv.toy`: a small pure-Python host environment (tests, docs).
- :mod:`rmjax.hostenv.doom`: ViZDoom scenarios as host environments (seed 001's
  preprocessing) and their labelling from game variables; needs the ``doom`` extra.
- :mod:`rmjax.hostenv.task`: :class:`~rmjax.hostenv.task.HostTask` (env factory + labeller +
  compiled RM) and the jitted RM step over the labels the pool returns (JAX).

Everything but ``task`` imports numpy only, so the worker processes never load JAX (they run
with ``RMJAX_HOST_WORKER=1``, which keeps ``import rmjax`` from importing it).
See docs/host_envs.md.
"""

from __future__ import annotations


def is_host_task(name: str) -> bool:
    """Whether registered task ``name`` is a host-environment task, served by the host loop
    (rmjax.train.host_loop) instead of the jitted one."""
    from rmjax.envs import registry  # here, not at the top: host workers import no JAX

    return registry.is_host(name)
