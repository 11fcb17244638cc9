"""Run whole runs as Ray tasks writing into a shared result store.

Each task calls :func:`rmjax.train.runner.run_to_dir` for one run (all its seeds in one
vmapped call), so a run resumes from its checkpoint wherever it is rescheduled, as long as
the result directory is on a file system every node sees. The driver follows each run's
progress by reading the run's ``summary.json`` (rewritten atomically after every chunk).

A task whose worker or node dies is rerun by Ray on a live node and resumes from the
checkpoint. ``run_to_dir`` holds the run's lock (:class:`rmjax.store.RunLock`, the
same lock as every other way of training a run, on local paths and object storage alike)
while the task trains, so a rerun, or the task of a driver started again after the first one
died, waits for a live holder and takes over a dead one's run; the lock names the task's Ray
node, and a holder on another host whose node Ray reports dead is taken over at once. Each
run's ``config.json`` records where it ran (``"launcher": {"name": "ray", "address",
"ray_node_id", "host"}``, plus ``took_over_from`` after a take-over).

This module is the only one that imports Ray, and only when ``--launcher ray`` is used.
"""

from __future__ import annotations

import contextlib
import pathlib
import time
from typing import Callable

from rmjax.errors import UserError
from rmjax import store
from rmjax.sweep.launch import RunOutcome, poll_progress


def _train_run(config_json: dict, run_dir: str, extra: dict, base_dir: str | None = None,
               lock_stale_s: float = store.STALE_S,
               lock_heartbeat_s: float = store.HEARTBEAT_S) -> dict:
    """The Ray task body: one run, resumable, into ``run_dir``; returns its summary and
    whether this task trained it (``{"summary": ..., "trained": bool}``).

    A run already complete is not trained again. Otherwise ``run_to_dir`` takes the run's
    lock, waiting for a live holder longer than a dead one takes to go stale (a retry or a
    second driver's task never trains the run at the same time as a live one), and returns a
    run that holder finished unchanged.

    ``base_dir`` is the driver's directory: a user task's relative import path
    (``tasks/my_task.py:make_task``, ``my_tasks:make_task``) resolves against it too, as
    where the driver resolved it, wherever the worker starts."""
    import socket

    import ray

    import rmjax  # noqa: F401  (exposes the CPU devices before JAX starts)
    from rmjax.train.compile_cache import enable_compilation_cache
    from rmjax.envs import registry
    from rmjax.train.runner import run_to_dir
    from rmjax.train.config import resolve_config

    if store.is_complete(run_dir):
        return {"summary": store.read_summary(run_dir), "trained": False}
    if base_dir is not None and pathlib.Path(base_dir).is_dir():
        registry.add_search_dir(base_dir)
    node_id = ray.get_runtime_context().get_node_id()
    enable_compilation_cache()
    config = resolve_config(config_json, source=f"{run_dir}/config.json")
    launcher = {**extra.get("launcher", {}), "ray_node_id": node_id,
                "host": socket.gethostname()}
    result = run_to_dir(config, run_dir, extra_record={**extra, "launcher": launcher},
                        lock_wait_s=lock_stale_s + 2 * lock_heartbeat_s,
                        lock_options={"info": {"ray_node_id": node_id},
                                      "owner_dead": _node_dead, "stale_s": lock_stale_s,
                                      "heartbeat_s": lock_heartbeat_s})
    # A run another task finished while this one waited for the lock comes back as stored.
    trained = result.resumed_from_chunk < int(result.summary.get("num_chunks") or 0)
    return {"summary": result.summary, "trained": trained}


def _node_dead(holder: dict) -> bool:
    """Ray says the lock holder's node is dead (its task cannot be running any more)."""
    import ray

    node = holder.get("ray_node_id")
    if not node:
        return False
    try:
        nodes = ray.nodes()
    except Exception:  # noqa: BLE001 - no answer from the GCS: fall back to the heartbeat
        return False
    return any(n.get("NodeID") == node and not n.get("Alive") for n in nodes)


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
                 cpus_per_run: float = 1, poll_s: float = 0.5, max_retries: int = 2,
                 lock_stale_s: float = store.STALE_S,
                 lock_heartbeat_s: float = store.HEARTBEAT_S) -> None:
    """Submit one Ray task per run; report each as it finishes (see ``run_sweep``).

    A task whose worker or node dies is resubmitted by Ray (``max_retries`` times) and
    resumes from the run's checkpoint; a run another task finished meanwhile is reported
    as skipped."""
    ray, started = _init_ray(address, num_cpus)
    # max_retries: Ray reruns a task whose worker process or node died (not one that raised).
    remote = ray.remote(num_cpus=cpus_per_run, max_retries=max_retries)(_train_run)
    try:
        pending = {}
        with contextlib.ExitStack() as stack:
            bars = {}
            for run in runs:
                run_dir = exp_dir / run.name
                run_dir.mkdir(parents=True, exist_ok=True)
                extra = {**records[run.name], "launcher": {"name": "ray", "address": address}}
                ref = remote.remote(run.config.model_dump(mode="json"), str(run_dir), extra,
                                    str(pathlib.Path.cwd()), lock_stale_s, lock_heartbeat_s)
                pending[ref] = (run, time.perf_counter())
                bars[run.name] = stack.enter_context(progress(run))
            seen = {}
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1, timeout=poll_s)
                for run, _t0 in pending.values():
                    poll_progress(run, exp_dir / run.name, bars.get(run.name), seen)
                for ref in done:
                    run, t0 = pending.pop(ref)
                    status = "resumed" if states.get(run.name) == "partial" else "done"
                    try:
                        answer = ray.get(ref)
                    except Exception as exc:  # a failed task: report it, keep the others
                        cause = getattr(exc, "cause", None) or exc
                        msg = str(cause).strip().splitlines()[-1] if str(cause).strip() else \
                            type(cause).__name__
                        on_outcome(RunOutcome(run.name, "failed",
                                              store.read_summary(exp_dir / run.name),
                                              time.perf_counter() - t0, msg))
                        continue
                    poll_progress(run, exp_dir / run.name, bars.get(run.name), seen)
                    if not answer["trained"]:
                        status = "skipped"  # finished by another task while this one waited
                    on_outcome(RunOutcome(run.name, status, answer["summary"],
                                          time.perf_counter() - t0))
    finally:
        if started:
            ray.shutdown()

