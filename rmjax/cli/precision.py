"""A warning for bfloat16 matmuls on a CPU with no bfloat16 matrix units.

``matmul_dtype = "bfloat16"`` pays on CPUs whose instruction set multiplies bfloat16 natively
(Intel AMX, AVX-512 BF16): on the 2-core Xeon of docs/performance.md it made the DDPG update
1.6x faster. On a CPU without them XLA emulates the products, and on the 2-core AMD EPYC
(AVX2) of ``benchmarks/results/amd-epyc`` the same update ran about 2x *slower* than in
float32. Training still works either way; the CLI says so once before it starts.
"""

from __future__ import annotations

# /proc/cpuinfo flags of the x86 instruction sets with native bfloat16 products.
BFLOAT16_MATMUL_FLAGS = ("amx_bf16", "avx512_bf16")


def bfloat16_tables(config) -> list[str]:
    """The learner tables of a resolved ``TrainConfig`` that ask for bfloat16 matmuls."""
    from rmjax.train.config import learner_tables

    return [t for t in learner_tables()
            if config.learner_table(t).get("matmul_dtype") == "bfloat16"]


def slow_bfloat16_warning(configs, flags: set[str] | None = None,
                          platform: str | None = None) -> str | None:
    """One line for the user when some config asks for bfloat16 matmuls on a CPU without
    bfloat16 matrix units, else ``None`` (also on a GPU, or where the flags are unknown)."""
    tables = sorted({t for c in configs for t in bfloat16_tables(c)})
    if not tables:
        return None
    if platform is None:
        import jax

        platform = jax.default_backend()
    if platform != "cpu":
        return None
    if flags is None:
        from rmjax.store import cpu_flags

        flags = cpu_flags()
    if flags is None or flags & set(BFLOAT16_MATMUL_FLAGS):
        return None
    keys = ", ".join(f"{t}.matmul_dtype" for t in tables)
    return (f"warning: {keys} = bfloat16, but this CPU has no bfloat16 matrix units (none of "
            f"{', '.join(BFLOAT16_MATMUL_FLAGS)} in /proc/cpuinfo): expect the learner about 2x "
            "slower than with float32 (docs/performance.md)")
