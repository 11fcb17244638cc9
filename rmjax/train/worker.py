"""Entry point of one seed-group process: ``python -m rmjax.train.worker SPEC.json``.

Started by :func:`rmjax.train.processes.train_in_processes` with ``RMJAX_CPU_DEVICES=1``.
Trains its seeds with :func:`rmjax.train.run.train` in ``out_dir`` (checkpoint, resume) and
rewrites ``rows.json`` atomically after every chunk; a user error goes to ``error.json``.
"""

from __future__ import annotations

import ctypes
import json
import os
import pathlib
import signal
import sys

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """SIGKILL this worker when the process that started it dies (even by SIGKILL), so a
    killed run leaves no orphan writing into its directory (Linux; elsewhere a no-op)."""
    parent = int(os.environ.get("RMJAX_WORKER_PARENT", "0"))
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        return
    if parent and os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(3)


def main(spec_path: str) -> int:
    _die_with_parent()
    spec = json.loads(pathlib.Path(spec_path).read_text())
    out = pathlib.Path(spec["out_dir"])
    core = os.environ.get("RMJAX_WORKER_CORE")
    if core is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {int(core)})  # before JAX sizes its thread pools

    import rmjax  # noqa: F401  (one CPU device, XLA flags: before anything starts JAX)
    from rmjax.train.compile_cache import enable_compilation_cache
    from rmjax.errors import UserError
    from rmjax.train import processes
    from rmjax.store.checkpoint import atomic_write_text
    from rmjax.train.config import TrainConfig
    from rmjax.train.run import train

    enable_compilation_cache()
    config = TrainConfig(**spec["config"])

    def write_rows(info: dict) -> None:
        atomic_write_text(out / processes.ROWS_NAME, json.dumps({
            "chunks_done": info["chunk"], "num_chunks": info["num_chunks"],
            "rows": info["rows_so_far"], "learner_rows": info["learner_rows_so_far"]}))

    try:
        train(config, out_dir=str(out), progress_fn=write_rows,
              stop_after_chunks=spec.get("stop_after_chunks"))
    except UserError as exc:
        atomic_write_text(out / processes.ERROR_NAME, json.dumps(
            {"type": type(exc).__name__, "message": str(exc)}))
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
