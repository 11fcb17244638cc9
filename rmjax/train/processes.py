"""Seeds over processes: one JAX process per CPU core, each training its share of the seeds.

:func:`train_in_processes` splits the seeds evenly (:func:`plan_groups`; padding seeds whose
results are dropped), trains each group in its own process pinned to its core, in
``<out_dir>/workers/<g>`` with its own checkpoint, seed ``i`` keyed as in a single-process run,
and merges their metric rows. A watchdog restarts a worker that stops making progress from its
last checkpoint and raises :class:`TrainingStalled` after ``max_restarts``; a worker's error is
raised in the parent. Why processes rather than several devices or threads in one, the layout
and the watchdog's limits: docs/architecture.md, "Module notes: processes", and
docs/performance.md.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import signal
import subprocess
import sys
import tempfile
import time
from typing import Callable

from rmjax import storage
from rmjax.errors import UserError
from rmjax.store import checkpoint
from rmjax.store.checkpoint import atomic_write_text
from rmjax.train.config import TrainConfig

LAYOUT_NAME = "layout.json"
ROWS_NAME = "rows.json"
ERROR_NAME = "error.json"
LOG_NAME = "worker.log"
DEFAULT_WATCHDOG_S = 600.0
DEFAULT_STARTUP_S = 900.0  # import, tracing and compiling before the first chunk
DEFAULT_MAX_RESTARTS = 2


class TrainingStalled(UserError):
    """A worker made no progress for too long, even after restarts."""


@dataclasses.dataclass(frozen=True)
class SeedGroup:
    index: int
    first: int  # offset of the group's first seed from config.seed
    count: int  # seeds the process trains (including padding)
    real: int  # of those, seeds that belong to the run (the rest is padding)


def accelerator_visible() -> bool:
    """Whether JAX will run on an NVIDIA GPU here: a CUDA plugin is installed (``make venv
    GPU=1``), a device node exists and ``JAX_PLATFORMS`` does not ask for the CPU.

    Checked without starting JAX's backends: that would make this process claim most of the
    GPU's memory before any worker could."""
    import importlib.util

    platforms = os.environ.get("JAX_PLATFORMS", "").lower()
    if platforms and "cuda" not in platforms and "gpu" not in platforms:
        return False
    plugin = any(importlib.util.find_spec(name) is not None
                 for name in ("jax_cuda12_plugin", "jax_cuda13_plugin"))
    return plugin and os.path.exists("/dev/nvidiactl")


def default_processes() -> int:
    """One process per core this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def plan_groups(num_seeds: int, processes: int) -> list[SeedGroup]:
    """Equal-sized seed groups over at most ``processes`` processes (see the module doc)."""
    if num_seeds < 1 or processes < 1:
        raise ValueError("need at least one seed and one process")
    per = math.ceil(num_seeds / min(processes, num_seeds))
    groups = []
    for g in range(math.ceil(num_seeds / per)):
        first = g * per
        groups.append(SeedGroup(g, first, per, min(per, num_seeds - first)))
    return groups


def _layout(out_dir: pathlib.Path, num_seeds: int, processes: int) -> list[SeedGroup]:
    """The groups of this run directory: stored ones when resuming, else a new plan."""
    path = out_dir / LAYOUT_NAME
    if path.is_file():
        stored = json.loads(path.read_text())
        return [SeedGroup(**g) for g in stored["groups"]]
    groups = plan_groups(num_seeds, processes)
    atomic_write_text(path, json.dumps({"groups": [dataclasses.asdict(g) for g in groups]}))
    return groups


def uses_processes(out_dir: str | os.PathLike) -> bool:
    """Whether ``out_dir`` holds a run trained by worker processes."""
    return (storage.path(out_dir) / LAYOUT_NAME).is_file()


def worker_dirs(out_dir: str | os.PathLike) -> list[pathlib.Path]:
    """The workers' directories of a process-layout run, in seed order."""
    root = storage.path(out_dir) / "workers"
    return sorted((p for p in root.iterdir() if p.is_dir() and p.name.isdigit()),
                  key=lambda p: int(p.name)) if root.is_dir() else []


def locate_seed(out_dir: str | os.PathLike, config: TrainConfig,
                seed_index: int) -> tuple[pathlib.Path, TrainConfig, int]:
    """Where seed ``seed_index`` of a run lives: ``(directory, config, index)`` such that the
    checkpoint in ``directory``, restored for ``config``, holds it at ``index``."""
    if not uses_processes(out_dir):
        return pathlib.Path(out_dir), config, seed_index
    groups = _layout(pathlib.Path(out_dir), config.seeds, 1)
    for g in groups:
        if g.first <= seed_index < g.first + g.real:
            sub = config.model_copy(update={"seeds": g.count, "seed": config.seed + g.first})
            return pathlib.Path(out_dir) / "workers" / str(g.index), sub, seed_index - g.first
    raise IndexError(f"seed index {seed_index} is not in the run ({config.seeds} seeds)")


def has_checkpoint(out_dir: str | os.PathLike) -> bool:
    """A checkpoint to resume from: the run's own, or one of its workers'."""
    return checkpoint.exists(out_dir) or any(checkpoint.exists(d) for d in worker_dirs(out_dir))


@dataclasses.dataclass
class _Worker:
    group: SeedGroup
    directory: pathlib.Path
    spec_path: pathlib.Path
    core: int | None
    proc: subprocess.Popen | None = None
    chunks_done: int = 0
    num_chunks: int | None = None
    rows: list = dataclasses.field(default_factory=list)
    learner_rows: list = dataclasses.field(default_factory=list)
    rows_mtime: float = 0.0
    last_progress: float = 0.0
    slowest_chunk: float = 0.0  # seconds; chunks that include a start-up are not counted
    chunks_at_start: int = 0
    restarts: int = 0

    def limit(self, watchdog_s: float, startup_s: float) -> float:
        base = watchdog_s if self.chunks_done > self.chunks_at_start else max(watchdog_s,
                                                                                startup_s)
        return max(base, 4.0 * self.slowest_chunk)


def _start(worker: _Worker) -> None:
    env = dict(os.environ, RMJAX_CPU_DEVICES="1", RMJAX_WORKER_PARENT=str(os.getpid()))
    if worker.core is not None:
        env["RMJAX_WORKER_CORE"] = str(worker.core)  # the worker pins itself (no preexec_fn)
    (worker.directory / ERROR_NAME).unlink(missing_ok=True)
    log = open(worker.directory / LOG_NAME, "ab")
    try:
        worker.proc = subprocess.Popen(
            [sys.executable, "-m", "rmjax.train.worker", str(worker.spec_path)], env=env,
            stdin=subprocess.DEVNULL, stdout=log, stderr=log, start_new_session=True)
    finally:
        log.close()
    worker.last_progress = time.monotonic()
    worker.chunks_at_start = worker.chunks_done


def _stop(worker: _Worker) -> None:
    proc = worker.proc
    if proc is not None and proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()


def _poll_rows(worker: _Worker) -> bool:
    """Read the worker's rows when they changed; True if it finished a new chunk."""
    path = worker.directory / ROWS_NAME
    try:
        mtime = path.stat().st_mtime
    except FileNotFoundError:
        return False
    if mtime == worker.rows_mtime:
        return False
    data = json.loads(path.read_text())
    worker.rows_mtime = mtime
    if data["chunks_done"] <= worker.chunks_done:
        return False
    now = time.monotonic()
    if worker.chunks_done > worker.chunks_at_start:
        worker.slowest_chunk = max(worker.slowest_chunk, (now - worker.last_progress)
                                   / (data["chunks_done"] - worker.chunks_done))
    worker.chunks_done, worker.num_chunks = data["chunks_done"], data["num_chunks"]
    worker.rows, worker.last_progress = data["rows"], now
    worker.learner_rows = data.get("learner_rows", [])
    return True


def _worker_error(worker: _Worker) -> UserError:
    from rmjax.train.run import TrainingDiverged

    path = worker.directory / ERROR_NAME
    seeds = f"seeds {worker.group.first}..{worker.group.first + worker.group.count - 1}"
    if path.is_file():
        err = json.loads(path.read_text())
        cls = TrainingDiverged if err.get("type") == "TrainingDiverged" else UserError
        return cls(err["message"])
    log = worker.directory / LOG_NAME
    tail = ""
    if log.is_file():
        lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
        tail = lines[-1] if lines else ""
    return UserError(f"the worker process for {seeds} exited with status "
                     f"{worker.proc.returncode}: {tail} (log: {log})")


def _real_rows(worker: _Worker, config: TrainConfig, upto_chunk: int,
               steps_per_chunk: int, kind: str = "rows") -> list[dict]:
    last_seed = config.seed + config.seeds - 1
    return [r for r in getattr(worker, kind) if r["seed"] <= last_seed
            and r["step"] <= upto_chunk * steps_per_chunk]


def train_in_processes(config: TrainConfig, out_dir: str | os.PathLike | None = None, *,
                       processes: int | None = None,
                       progress_fn: Callable[[dict], None] | None = None,
                       watchdog_s: float = DEFAULT_WATCHDOG_S,
                       startup_s: float = DEFAULT_STARTUP_S,
                       max_restarts: int = DEFAULT_MAX_RESTARTS,
                       stop_after_chunks: int | None = None,
                       poll_s: float = 0.2):
    """:func:`rmjax.train.run.train` with the seeds spread over worker processes.

    Same rows, progress calls and summary as ``train`` (``carry`` is None: the carries live
    in the workers' checkpoints). Without ``out_dir`` the workers use a temporary directory.
    """
    from rmjax.train.run import TrainResult, summarize_rows

    if out_dir is None:
        with tempfile.TemporaryDirectory(prefix="rmjax-train-") as tmp:
            return train_in_processes(config, tmp, processes=processes,
                                      progress_fn=progress_fn, watchdog_s=watchdog_s,
                                      startup_s=startup_s, max_restarts=max_restarts,
                                      stop_after_chunks=stop_after_chunks, poll_s=poll_s)
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    processes = processes or default_processes()
    groups = _layout(out, config.seeds, processes)
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    pin = len(groups) > 1 and len(cores) >= len(groups)

    workers = []
    for g in groups:
        directory = out / "workers" / str(g.index)
        directory.mkdir(parents=True, exist_ok=True)
        sub = config.model_copy(update={"seeds": g.count, "seed": config.seed + g.first})
        spec_path = directory / "spec.json"
        atomic_write_text(spec_path, json.dumps({
            "config": sub.model_dump(mode="json"), "out_dir": str(directory),
            "stop_after_chunks": stop_after_chunks}))
        workers.append(_Worker(g, directory, spec_path, cores[g.index] if pin else None))
    for w in workers:
        _poll_rows(w)  # a resumed run: what the workers had done
    start_chunk = min(w.chunks_done for w in workers)
    state = {"reported": start_chunk, "steps_per_chunk": None}

    def report_finished_chunks() -> None:
        """``progress_fn`` once for every chunk that all workers have finished since."""
        done = min(w.chunks_done for w in workers)
        num_chunks = next((w.num_chunks for w in workers if w.num_chunks), None)
        while state["reported"] < done:
            state["reported"] += 1
            if state["steps_per_chunk"] is None:
                state["steps_per_chunk"] = _steps_per_chunk(workers)
            if progress_fn is None:
                continue
            chunk, per_chunk = state["reported"], state["steps_per_chunk"]
            rows = _merged(workers, config, chunk, per_chunk)
            learner_rows = _merged(workers, config, chunk, per_chunk, "learner_rows")
            progress_fn({"rows_so_far": rows, "config": config, "chunk": chunk,
                         "num_chunks": num_chunks, "step": chunk * per_chunk,
                         "total_steps": per_chunk * num_chunks,
                         "elapsed_s": max(r["wall_time_s"] for r in rows),
                         "rows": [r for r in rows if r["step"] == chunk * per_chunk],
                         "learner_rows_so_far": learner_rows,
                         "learner_rows": [r for r in learner_rows
                                          if r["step"] == chunk * per_chunk]})

    try:
        for w in workers:
            _start(w)
        while True:
            time.sleep(poll_s)
            exited = all(w.proc.poll() is not None for w in workers)  # before the last read
            for w in workers:
                _poll_rows(w)
                if w.proc.poll() is not None and w.proc.returncode != 0:
                    raise _worker_error(w)
            report_finished_chunks()
            if exited:
                break
            now = time.monotonic()
            for w in workers:
                if w.proc.poll() is not None:
                    continue
                limit = w.limit(watchdog_s, startup_s)
                if now - w.last_progress > limit:
                    _stop(w)
                    w.restarts += 1
                    if w.restarts > max_restarts:
                        g = w.group
                        raise TrainingStalled(
                            f"no progress for {limit:.0f} s from the worker training seeds "
                            f"{config.seed + g.first}..{config.seed + g.first + g.count - 1} "
                            f"(chunk {w.chunks_done + 1}/{w.num_chunks or '?'}), even after "
                            f"{max_restarts} restart(s); its checkpoint in {w.directory} is "
                            f"kept, rerun the same command to resume (log: "
                            f"{w.directory / LOG_NAME})")
                    _start(w)
    finally:
        for w in workers:
            _stop(w)
    steps_per_chunk = state["steps_per_chunk"]
    if steps_per_chunk is None:
        steps_per_chunk = _steps_per_chunk(workers)
    done = min(w.chunks_done for w in workers)
    rows = _merged(workers, config, done, steps_per_chunk)
    learner_rows = _merged(workers, config, done, steps_per_chunk, "learner_rows")
    num_chunks = next((w.num_chunks for w in workers if w.num_chunks), None)
    summary = summarize_rows(rows, config)
    summary.update(chunks_done=done, num_chunks=num_chunks, complete=done == num_chunks,
                   processes=len(workers), padding_seeds=sum(g.count - g.real for g in groups),
                   restarts=sum(w.restarts for w in workers))
    return TrainResult(config, rows, summary, None, start_chunk, learner_rows)


def _steps_per_chunk(workers) -> int:
    for w in workers:
        if w.rows:
            return min(r["step"] for r in w.rows)
    raise RuntimeError("no rows from any worker")


def _merged(workers, config, upto_chunk, steps_per_chunk, kind="rows") -> list[dict]:
    rows = [r for w in workers
            for r in _real_rows(w, config, upto_chunk, steps_per_chunk, kind)]
    return sorted(rows, key=lambda r: (r["step"], r["seed"]))
