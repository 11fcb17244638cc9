"""Test configuration shared by the whole suite.

- JAX's persistent compilation cache lives in ``.jax_cache`` at the repository root, so a
  second run of the suite skips most XLA compilation (MJX functions take 10-40 s each). It
  keeps every program, however quick to compile: tests and the CLI processes they start
  build many identical small programs, and a cold suite ran about 30 s faster that way.
- One CPU device per process, as the library uses (several devices in one process hang
  under jaxlib 0.10.2; the seeds use every core through worker processes instead).
- XLA's LLVM backend compiles without optimisation (``--xla_backend_optimization_level=0``,
  ``--xla_llvm_disable_expensive_passes=true``): the tests run tiny shapes, so compilation is
  most of the suite's time, and an unoptimised build compiles about twice as fast (the second
  flag takes another 15-20% off the swimmer golden run's cold compile on the AMD EPYC).
  ``--xla_cpu_use_fusion_emitters=false`` keeps XLA's older loop emitters for fusions, which
  compile in about 40% of the CPU time of the new MLIR ones (swimmer golden chunk 27 s ->
  12 s, toy chunk 9 s -> 3 s; AMD EPYC). The build
  computes the same functions up to float rounding (FMA contraction, reassociation;
  ``golden_runs.py`` compares within a tolerance that covers both settings and both CPUs
  seen). Worker processes the tests start inherit it through
  ``XLA_FLAGS``.
  ``RMJAX_TEST_XLA_OPT=1`` keeps XLA's default optimisation instead.
- ``RMJAX_COMPILE_REPORT=PREFIX`` records each test's XLA compiles, in the test processes and
  the processes they start (``tests/compile_report.py``, which also prints the table).
"""

from __future__ import annotations

import os
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
os.environ.setdefault("RMJAX_CPU_DEVICES", "1")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(ROOT / ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
os.environ.setdefault("MPLBACKEND", "Agg")
OLD_FUSION_EMITTERS = "--xla_cpu_use_fusion_emitters=false"  # the suite's, not the library's
if os.environ.get("RMJAX_TEST_XLA_OPT", "0") != "1":
    _flags = os.environ.get("XLA_FLAGS", "")
    for _flag in ("--xla_backend_optimization_level=0",
                  "--xla_llvm_disable_expensive_passes=true",
                  OLD_FUSION_EMITTERS):
        if _flag.split("=")[0] not in _flags:
            _flags = f"{_flags} {_flag}".strip()
    os.environ["XLA_FLAGS"] = _flags

import jax  # noqa: E402

import rmjax  # noqa: E402,F401  (sets jax_num_cpu_devices before any backend starts)

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])

if os.environ.get("RMJAX_COMPILE_REPORT"):  # per-test compile counts (tests/compile_report.py)
    import compile_report  # noqa: E402

    # absolute, because the CLI processes some tests start run in other directories
    os.environ["RMJAX_COMPILE_REPORT"] = os.path.abspath(os.environ["RMJAX_COMPILE_REPORT"])
    compile_report.install()
    _site = str(ROOT / "tests" / "compile_report_site")
    os.environ["PYTHONPATH"] = os.pathsep.join(
        p for p in (_site, os.environ.get("PYTHONPATH")) if p)

    def pytest_runtest_logfinish(nodeid, location):
        compile_report.write()  # after every test too, so a run still going can be read

import pytest  # noqa: E402

SHARED = ROOT.parent / "shared"
SHARED_ICARTE_RMS = SHARED / "data" / "rms" / "icarte"  # the project's source copies
PACKAGED_RMS = ROOT / "rmjax" / "rm" / "data"  # shipped with the package (same files)


def run_main(capsys, *args: str) -> tuple[int, str, str]:
    """``rmjax ARGS`` through :func:`rmjax.cli.main` in this process (a CLI process spends
    ~3 s importing JAX and MJX): ``(exit status, stdout, stderr)`` of this call only."""
    from rmjax.cli import main

    capsys.readouterr()
    with pytest.raises(SystemExit) as info:
        main(list(args))
    out = capsys.readouterr()
    return info.value.code, out.out, out.err


@pytest.fixture(scope="session")
def icarte_dir() -> pathlib.Path:
    """The original-format RM files; the shared copies when present, else the packaged ones."""
    return SHARED_ICARTE_RMS if SHARED_ICARTE_RMS.is_dir() else PACKAGED_RMS
