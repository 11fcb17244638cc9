"""The multi-seed hang of jaxlib 0.10.2 on CPU, and what keeps it away.

Cause: flax's orthogonal initialiser runs a LAPACK QR custom call; batched by ``vmap`` it
splits the batch over XLA's intra-op thread pool and blocks a pool thread until the pieces
finish. Two such calls at once (two layers, or two devices) take every thread of a 2-core
machine's pool and never return. rmjax initialises orthogonal kernels without LAPACK and keeps
XLA's concurrency-optimised CPU scheduler (which runs more calls at once) off.
"""

from __future__ import annotations

import os
import subprocess
import sys

import jax

from rmjax.agents import ddpg


def test_ddpg_init_over_seeds_calls_no_lapack():
    def init(key):
        return ddpg.init(key, ddpg.DDPGConfig(), 14, 2)

    hlo = jax.jit(jax.vmap(init)).lower(jax.random.split(jax.random.PRNGKey(0), 8)).as_text()
    assert "lapack" not in hlo.lower() and "qr" not in hlo.lower().replace("sqrt", "")


def test_import_keeps_the_concurrency_optimised_scheduler_off():
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", "import os, rmjax; print(os.environ['XLA_FLAGS'])"],
                         capture_output=True, text=True, timeout=120, env=env)
    assert "--xla_cpu_enable_concurrency_optimized_scheduler=false" in out.stdout


# DDPG's init for 8 seeds, sharded over two CPU devices of one process: what hung (3 of 3
# 8-seed swimmer runs) before the LAPACK-free initialiser.
SNIPPET = """
import rmjax, jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from rmjax.agents import ddpg
mesh = Mesh(jax.devices(), ("seeds",))
init = lambda k: ddpg.init(k, ddpg.DDPGConfig(), 14, 2)
f = jax.jit(jax.shard_map(jax.vmap(init), mesh=mesh, in_specs=P("seeds"), out_specs=P("seeds"),
                          check_vma=False))
keys = jax.device_put(jax.random.split(jax.random.PRNGKey(0), 8), NamedSharding(mesh, P("seeds")))
for _ in range(3):
    jax.block_until_ready(f(keys))
print("finished", len(jax.devices()))
"""


def test_ddpg_init_over_seeds_on_two_devices_finishes():
    env = dict(os.environ, RMJAX_CPU_DEVICES="2")
    proc = subprocess.run([sys.executable, "-c", SNIPPET], capture_output=True, text=True,
                          timeout=240, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "finished 2" in proc.stdout
