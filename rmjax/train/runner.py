"""Run one training configuration into a result-store directory, resumably."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import pathlib
from typing import Callable

from rmjax import storage
from rmjax import store
from rmjax.store import checkpoint
from rmjax.train import inputs, processes as seed_processes
from rmjax.train.config import TrainConfig, config_differences
from rmjax.train.drivers import check_algorithm
from rmjax.train.loop import make_train
from rmjax.train.run import TrainResult, summarize_rows, train


def run_to_dir(config: TrainConfig, run_dir: str | pathlib.Path,
               progress_fn: Callable[[dict], None] | None = None, *,
               extra_record: dict | None = None,
               stop_after_chunks: int | None = None,
               processes: int | None = None,
               watchdog_s: float = seed_processes.DEFAULT_WATCHDOG_S,
               tensorboard: bool = True, lock_wait_s: float = 0.0,
               lock_options: dict | None = None) -> TrainResult:
    """Train ``config`` writing config/metrics/summary/checkpoint under ``run_dir``.

    Metrics, the learner's diagnostics (``learner.csv``) and a partial summary (``"complete":
    false``) are rewritten after every chunk, so an interrupted run shows what it had done;
    rerunning resumes from the checkpoint. With ``tensorboard`` both also go to TensorBoard
    event files under ``run_dir/tb/`` (:mod:`rmjax.store.tracking`).

    ``processes``: None trains every seed in this process; a number spreads the seeds over
    that many worker processes (:mod:`rmjax.train.processes`, with its no-progress watchdog).
    A run directory resumes with the layout it was started with, whatever ``processes`` says.
    Host tasks (:mod:`rmjax.hostenv`) train with :func:`rmjax.train.host_loop.train_host` (one
    process with its environment worker pool; ``processes`` does not apply).

    The run's lock (:class:`rmjax.store.RunLock`, built with ``lock_options``: its
    ``info``, ``owner_dead``, ``stale_s``, ``heartbeat_s``) is held throughout: a run already
    being trained elsewhere raises :class:`rmjax.store.RunLocked` (after waiting up to
    ``lock_wait_s`` for that holder to finish or die). A run found complete once the lock
    is held (another process finished it meanwhile) is returned as stored, nothing
    rewritten (:func:`stored_result`). A lock taken over from a dead holder is recorded in
    config.json as ``took_over_from`` (in ``extra_record``'s ``launcher`` object when it has
    one); a holder whose lock is taken over stops after its chunk with
    :class:`rmjax.store.LockLost`. A remote ``run_dir`` (an fsspec URL,
    :mod:`rmjax.storage`) trains in a local staging copy, downloaded first and uploaded after
    every chunk (:class:`rmjax.store.StagedRun`).
    """
    check_algorithm(config)  # a refused combination writes nothing, not even the lock
    kwargs = dict(stop_after_chunks=stop_after_chunks, processes=processes,
                  watchdog_s=watchdog_s, tensorboard=tensorboard)
    lock = store.RunLock(run_dir, wait_s=lock_wait_s, **(lock_options or {}))
    with contextlib.ExitStack() as held:
        held.callback(lock.release)
        lock.acquire()
        if store.is_complete(run_dir):
            return stored_result(config, run_dir)
        extra_record = _with_took_over(extra_record, lock.took_over)

        def checked(report: Callable[[dict], None] | None) -> Callable[[dict], None]:
            def on_chunk(info: dict) -> None:
                lock.check()  # taken over while we stalled: stop before writing more
                if report is not None:
                    report(info)
            return on_chunk

        if not storage.is_remote(run_dir):
            return _run_here(config, pathlib.Path(run_dir), checked(progress_fn),
                             extra_record=extra_record, **kwargs)
        import tempfile

        remote = storage.path(run_dir)
        tmp = held.enter_context(tempfile.TemporaryDirectory(prefix="rmjax-stage-"))
        staged = store.StagedRun(remote, pathlib.Path(tmp) / remote.name)
        staged.download()

        def push_then_report(info: dict) -> None:
            staged.push()
            if progress_fn is not None:
                progress_fn(info)

        try:
            result = _run_here(config, staged.local, checked(push_then_report),
                               extra_record=extra_record, **kwargs)
        except store.LockLost:
            raise  # the bucket is the new holder's now
        except BaseException:
            with contextlib.suppress(Exception):  # keep what it did; the error matters more
                staged.push()
            raise
        lock.check()
        staged.push()  # the final results
        return result


def stored_result(config: TrainConfig, run_dir) -> TrainResult:
    """A finished run as its directory holds it (``carry`` None, ``resumed_from_chunk`` its
    number of chunks: nothing trained)."""
    summary = store.read_summary(run_dir) or {}
    df = store.read_metrics(run_dir)
    rows = [{k: v for k, v in r.items() if v == v} for r in df.to_dict("records")]
    return TrainResult(config=config, rows=rows, summary=summary, carry=None,
                       resumed_from_chunk=int(summary.get("num_chunks") or 0))


def _with_took_over(extra_record: dict | None, took_over: dict | None) -> dict | None:
    """``extra_record`` naming the dead holder whose lock this run took over."""
    if took_over is None:
        return extra_record
    extra = dict(extra_record or {})
    prev = {k: v for k, v in took_over.items() if k not in ("token", "heartbeat", "pid_start")}
    if isinstance(extra.get("launcher"), dict):
        extra["launcher"] = {**extra["launcher"], "took_over_from": prev}
    else:
        extra["took_over_from"] = prev
    return extra


def _run_here(config: TrainConfig, run_dir: pathlib.Path,
              progress_fn: Callable[[dict], None] | None, *, extra_record: dict | None,
              stop_after_chunks: int | None, processes: int | None, watchdog_s: float,
              tensorboard: bool) -> TrainResult:
    run_dir.mkdir(parents=True, exist_ok=True)
    _refuse_other_config(run_dir, config)
    # The run trains on its own copies of the RM / map / task files (config.json keeps the
    # paths as given); a resume refuses if an original has changed since.
    files = inputs.snapshot(run_dir, config)
    stored_config, config = config, inputs.localize(config, run_dir, files)
    extra_record = {**(extra_record or {}), "inputs": files}
    from rmjax.hostenv import is_host_task

    # The one protocol of both loops: a trainer (its learner and schedule for config.json)
    # and a call that trains it, resuming from the run directory's checkpoint.
    if is_host_task(config.env):  # ViZDoom: environments in a worker pool (docs/host_envs.md)
        from rmjax.train import host_loop

        trainer = host_loop.make_host_train(config)
        host = {"host": {"num_envs": config.num_envs, "pool": dict(trainer.task.pool),
                         "rm": list(trainer.task.rm_sources)}}

        def run(on_chunk):
            return host_loop.train_host(config, out_dir=str(run_dir), progress_fn=on_chunk,
                                        trainer=trainer, stop_after_chunks=stop_after_chunks)
    else:
        trainer, host = make_train(config), {}
        in_workers = seed_processes.uses_processes(run_dir) or (
            processes is not None and not checkpoint.exists(run_dir))

        def run(on_chunk):
            if in_workers:
                return seed_processes.train_in_processes(
                    config, run_dir, processes=processes, progress_fn=on_chunk,
                    watchdog_s=watchdog_s, stop_after_chunks=stop_after_chunks)
            return train(config, out_dir=str(run_dir), progress_fn=on_chunk, trainer=trainer,
                         stop_after_chunks=stop_after_chunks)
    # What the run really used: effective replay sizes (CRM's x U scaling), learner settings
    # and the chunk schedule, next to the config that produced them.
    record = {"learner": {"name": trainer.learner.name, **trainer.learner.info},
              "schedule": dataclasses.asdict(trainer.schedule), **host, **extra_record}
    store.write_config(run_dir, stored_config, record)
    on_chunk, close = chunk_writer(run_dir, config, progress_fn, tensorboard)
    try:
        result = run(on_chunk)
    finally:
        close()
    store.write_results(run_dir, result.rows, result.summary)
    store.write_learner(run_dir, result.learner_rows)
    return result


def chunk_writer(run_dir: pathlib.Path, config: TrainConfig,
                 progress_fn: Callable[[dict], None] | None, tensorboard: bool):
    """``(on_chunk, close)``: the ``progress_fn`` that writes a run's results after every
    chunk (metrics, partial summary, ``learner.csv``, TensorBoard events), then calls
    ``progress_fn``; ``close()`` ends the event files."""
    from rmjax.store.tracking import TensorBoardLog

    events = TensorBoardLog(run_dir) if tensorboard else None

    def on_chunk(info: dict) -> None:
        partial = summarize_rows(info["rows_so_far"], config)
        partial.update(chunks_done=info["chunk"], num_chunks=info["num_chunks"],
                       complete=info["chunk"] == info["num_chunks"])
        store.write_results(run_dir, info["rows_so_far"], partial)
        store.write_learner(run_dir, info.get("learner_rows_so_far", []))
        if events is not None:
            events.on_chunk(info)
        if progress_fn is not None:
            progress_fn(info)

    def close() -> None:
        if events is not None:
            events.close()

    return on_chunk, close


def _refuse_other_config(run_dir: pathlib.Path, config: TrainConfig) -> None:
    """Never resume (or overwrite) a run directory that holds a different configuration."""
    from rmjax.errors import UserError

    path = run_dir / "config.json"
    if not path.is_file() or not seed_processes.has_checkpoint(run_dir):
        return
    try:
        stored = json.loads(path.read_text())["config"]
    except (OSError, ValueError, KeyError):
        return
    differing = config_differences(stored, config)
    if differing:
        k, there, now = differing[0]
        raise UserError(f"{run_dir} holds a run with another configuration ({k}: "
                        f"{there!r} there, {now!r} now); choose another "
                        f"output directory or delete that one to start over")
