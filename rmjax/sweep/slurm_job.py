"""The body of one run's Slurm job (``--launcher slurm``, :mod:`rmjax.sweep.slurm_launcher`).

:class:`SlurmRun` is what submitit pickles into the job's folder and calls on the compute node:
it trains one run into its directory with :func:`rmjax.train.runner.run_to_dir`, which resumes
from the run's checkpoint when there is one, and returns the run's summary. It is a submitit
``Checkpointable``: when Slurm warns the job that its time limit is near (``--signal``) or that
it is preempted, submitit's signal handler calls :meth:`SlurmRun.checkpoint`, stores the
submission it returns in place of the original and requeues the job. The requeued job calls
the same run again, which continues from the run's last chunk (the one in progress is redone),
so its results equal an uninterrupted run's.

This module imports submitit; only the launcher (and the job itself) import it.
"""

from __future__ import annotations

import pathlib
import socket

import submitit

from rmjax import store


class SlurmRun(submitit.helpers.Checkpointable):
    """One run's job: ``config_json`` trained into ``run_dir``; ``extra`` goes into its
    config.json; ``base_dir`` is the driver's directory (a user task's relative import path
    resolves against it, as where the driver resolved it)."""

    def __init__(self, config_json: dict, run_dir: str, extra: dict, base_dir: str):
        self.config_json, self.run_dir, self.extra, self.base_dir = \
            config_json, run_dir, extra, base_dir
        self.requeues = 0

    def __call__(self) -> dict:
        import rmjax  # noqa: F401  (exposes the CPU devices before JAX starts)
        from rmjax.train.compile_cache import enable_compilation_cache
        from rmjax.envs import registry
        from rmjax.train.runner import run_to_dir
        from rmjax.train.config import resolve_config

        if pathlib.Path(self.base_dir).is_dir():
            registry.add_search_dir(self.base_dir)
        enable_compilation_cache()
        extra = {**self.extra, "slurm_job_id": submitit.JobEnvironment().job_id,
                 "host": socket.gethostname(), "slurm_requeues": self.requeues}
        config = resolve_config(self.config_json, source=f"{self.run_dir}/config.json")
        result = run_to_dir(config, self.run_dir, extra_record=extra)
        print(f"rmjax: {self.run_dir} trained from chunk {result.resumed_from_chunk} to "
              f"{result.summary.get('num_chunks', '?')}", flush=True)
        return result.summary

    def checkpoint(self, *args, **kwargs) -> submitit.helpers.DelayedSubmission:
        # The run's own checkpoint (written after every chunk) holds the training state, so
        # the requeued job is this same call, counted.
        summary = store.read_summary(pathlib.Path(self.run_dir)) or {}
        print(f"rmjax: requeueing {self.run_dir} after chunk {summary.get('chunks_done', 0)} "
              f"of {summary.get('num_chunks', '?')}", flush=True)
        self.requeues += 1
        return submitit.helpers.DelayedSubmission(self)
