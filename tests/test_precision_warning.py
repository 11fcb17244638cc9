"""The CLI's warning for bfloat16 matmuls on a CPU with no bfloat16 matrix units."""

from __future__ import annotations

from rmjax.cli.precision import slow_bfloat16_warning
from rmjax.store import cpu_flags, cpu_model
from rmjax.train.config import merge, resolve_config
from rmjax.train.defaults import task_defaults

AVX2 = {"fpu", "sse2", "avx2", "fma"}  # the AMD EPYC of benchmarks/results/amd-epyc
AMX = AVX2 | {"avx512f", "avx512_bf16", "amx_bf16", "amx_tile"}  # the Xeon


def config(**overrides):
    return resolve_config(merge(task_defaults("swimmer-circle"),
                                {"env": "swimmer-circle", **overrides}))


def test_warns_only_for_bfloat16_on_a_cpu_without_bfloat16_units():
    bf16 = config(ddpg={"matmul_dtype": "bfloat16"})
    line = slow_bfloat16_warning([bf16], flags=AVX2, platform="cpu")
    assert line is not None and "ddpg.matmul_dtype = bfloat16" in line and "\n" not in line
    assert slow_bfloat16_warning([bf16], flags=AMX, platform="cpu") is None
    assert slow_bfloat16_warning([bf16], flags=AVX2, platform="gpu") is None
    assert slow_bfloat16_warning([config()], flags=AVX2, platform="cpu") is None
    # a sweep: one bfloat16 run among float32 ones is enough, named once
    td3 = config(learner="td3", td3={"matmul_dtype": "bfloat16"})
    line = slow_bfloat16_warning([config(), bf16, bf16, td3], flags=AVX2, platform="cpu")
    assert "ddpg.matmul_dtype, td3.matmul_dtype" in line


def test_cpu_flags_reads_the_flags_line(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu avx2 fma\n\n"
                    "processor\t: 1\nflags\t\t: fpu avx2 fma\n")
    assert cpu_flags(info) == {"fpu", "avx2", "fma"}  # the first processor's line
    assert cpu_flags(tmp_path / "missing") is None
    (tmp_path / "arm").write_text("processor\t: 0\nFeatures\t: fp asimd\n")
    assert cpu_flags(tmp_path / "arm") is None
    assert isinstance(cpu_model(), str) and cpu_model()
