"""Run whole runs as Ray tasks writing into a shared result store.

Each task calls :func:`rmjax.sweep.runner.run_to_dir` for one run (all its seeds in one
vmapped call), so a run resumes from its checkpoint wherever it is rescheduled, as long as
the result directory is on a file system every node sees. The driver follows each run's
progress by reading the run's ``summary.json`` (rewritten atomically after every chunk).

This module is the only one that imports Ray, and only when ``--launcher ray`` is used.
"""

from __future__ import annotations

import contextlib
import pathlib
import time
from typing import Callable

from rmjax.errors import UserError
from rmjax.sweep import store


def _train_run(config_json: dict, run_dir: str, extra: dict, base_dir: str | None = None) -> dict:
    """The Ray task body: one run, resumable, into ``run_dir``; returns its summary.

    ``base_dir`` is the driver's directory: a user task's relative import path
    (``tasks/my_task.py:make_task``, ``my_tasks:make_task``) resolves against it too, as
    where the driver resolved it, wherever the worker starts."""
    import rmjax  # noqa: F401  (exposes the CPU devices before JAX starts)
    from rmjax.train.compile_cache import enable_compilation_cache
    from rmjax.envs import registry
    from rmjax.sweep.runner import run_to_dir
    from rmjax.train.config import resolve_config

    if base_dir is not None and pathlib.Path(base_dir).is_dir():
        registry.add_search_dir(base_dir)
    enable_compilation_cache()
    config = resolve_config(config_json, source=f"{run_dir}/config.json")
    result = run_to_dir(config, run_dir, extra_record=extra)
    return result.summary


def _init_ray(address: str, num_cpus: int | None):
    try:
        import ray
    except ImportError:
        raise UserError("--launcher ray needs Ray: pip install 'rmjax[ray]'") from None
    if ray.is_initialized():
        return ray, False
    kwargs = {"include_dashboard": False, "log_to_driver": False}
    try:
        if address == "local":
            ray.init(num_cpus=num_cpus, **kwargs)
        else:
            ray.init(address=address, **kwargs)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        raise UserError(f"--address {address}: cannot connect to Ray: {exc}") from None
    return ray, True


def run_with_ray(runs, exp_dir: pathlib.Path, address: str = "local", *, states: dict,
                 records: dict, progress: Callable, on_outcome: Callable,
                 num_cpus: int | None = None,
                 cpus_per_run: float = 1, poll_s: float = 0.5) -> None:
    """Submit one Ray task per run; report each as it finishes (see ``run_sweep``)."""
    from rmjax.sweep.sweep import RunOutcome

    ray, started = _init_ray(address, num_cpus)
    remote = ray.remote(num_cpus=cpus_per_run, max_retries=2)(_train_run)
    try:
        pending = {}
        with contextlib.ExitStack() as stack:
            bars = {}
            for run in runs:
                run_dir = exp_dir / run.name
                run_dir.mkdir(parents=True, exist_ok=True)
                extra = {**records[run.name], "launcher": "ray", "ray_address": address}
                ref = remote.remote(run.config.model_dump(mode="json"), str(run_dir), extra,
                                    str(pathlib.Path.cwd()))
                pending[ref] = (run, time.perf_counter())
                bars[run.name] = stack.enter_context(progress(run))
            seen = {}
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1, timeout=poll_s)
                for run, _t0 in pending.values():
                    _poll_progress(run, exp_dir / run.name, bars.get(run.name), seen)
                for ref in done:
                    run, t0 = pending.pop(ref)
                    status = "resumed" if states.get(run.name) == "partial" else "done"
                    try:
                        summary = ray.get(ref)
                    except Exception as exc:  # a failed task: report it, keep the others
                        cause = getattr(exc, "cause", None) or exc
                        msg = str(cause).strip().splitlines()[-1] if str(cause).strip() else \
                            type(cause).__name__
                        on_outcome(RunOutcome(run.name, "failed",
                                              store.read_summary(exp_dir / run.name),
                                              time.perf_counter() - t0, msg))
                        continue
                    _poll_progress(run, exp_dir / run.name, bars.get(run.name), seen)
                    on_outcome(RunOutcome(run.name, status, summary, time.perf_counter() - t0))
    finally:
        if started:
            ray.shutdown()


def _poll_progress(run, run_dir: pathlib.Path, progress_fn, seen: dict) -> None:
    """Feed the run's progress bar from its partial summary (chunks done / num chunks)."""
    if progress_fn is None:
        return
    summary = store.read_summary(run_dir)
    if not summary or "chunks_done" not in summary:
        return
    key = (summary["chunks_done"], summary.get("num_chunks"))
    if seen.get(run.name) == key:
        return
    seen[run.name] = key
    num_chunks = max(1, summary.get("num_chunks") or 1)
    total = run.config.steps
    step = int(round(total * summary["chunks_done"] / num_chunks))
    latest = {k: (summary.get(k) or {}).get("median", float("nan"))
              for k in ("episode_return", "eval_return")}
    rows = [dict(latest) for _ in range(run.config.seeds)]
    progress_fn({"rows": rows, "rows_so_far": rows, "config": run.config,
                 "chunk": summary["chunks_done"], "num_chunks": num_chunks, "step": step,
                 "total_steps": total, "elapsed_s": summary.get("wall_time_s", 0.0)})
