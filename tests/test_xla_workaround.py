"""Importing rmjax avoids an XLA CPU scheduler deadlock that hangs DDPG's init for 4+ seeds."""

from __future__ import annotations

import subprocess
import sys

# jit(vmap(init)) of two orthogonal-initialised layers over 8 keys: what DDPG's init does for
# 8 seeds. With jaxlib 0.10.2's concurrency-optimised CPU scheduler it never returns.
SNIPPET = """
import rmjax, jax
from jax.nn.initializers import orthogonal
def init(k):
    k1, k2 = jax.random.split(k)
    return orthogonal()(k1, (14, 256)), orthogonal()(k2, (256, 256))
jax.block_until_ready(jax.jit(jax.vmap(init))(jax.random.split(jax.random.PRNGKey(0), 8)))
print("finished")
"""


def test_vmapped_orthogonal_init_over_many_seeds_finishes():
    env = {k: v for k, v in __import__("os").environ.items() if k != "XLA_FLAGS"}
    proc = subprocess.run([sys.executable, "-c", SNIPPET], capture_output=True, text=True,
                          timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "finished" in proc.stdout
