"""Run every run of an experiment into the result store, resumably.

Layout: ``<results>/<experiment>/<run>/`` (see :mod:`rmjax.store`), plus
``<results>/<experiment>/experiment.toml`` (a copy of the file that made it),
``report.md`` and ``plots/``.

Each run trains all its seeds in one vmapped, device-sharded call
(:func:`rmjax.train.runner.run_to_dir`); runs execute one after the other (or as Ray tasks with
the Ray launcher). A finished run (``summary.json`` with ``"complete": true``) is skipped; an
unfinished one resumes from its checkpoint, so killing a sweep at any moment loses at most the
work since the last checkpoint of the run in progress and nothing that had finished. The
report is rewritten only when its inputs changed (:func:`rmjax.report.markdown.update_report`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import pathlib
import time
from typing import Any, Callable, ContextManager

from rmjax import storage
from rmjax.errors import UserError
from rmjax import store
from rmjax.sweep.experiment import Experiment, Run
from rmjax.sweep.launch import RunOutcome
from rmjax.train import inputs
from rmjax.train import processes as seed_processes
from rmjax.train.config import config_differences
from rmjax.store.checkpoint import atomic_write_text

EXPERIMENT_COPY = "experiment.toml"
ERROR_FILE = "error.txt"


@dataclasses.dataclass
class SweepResult:
    experiment: Experiment
    directory: pathlib.Path
    outcomes: list[RunOutcome]
    # True: report.md written now; False: already up to date with these results (not
    # rewritten); None: no report asked for.
    report_written: bool | None = None

    @property
    def failed(self) -> list[RunOutcome]:
        return [o for o in self.outcomes if o.status == "failed"]


def experiment_dir(experiment: Experiment, results: str | pathlib.Path) -> pathlib.Path:
    """``<results>/<name>``: a ``pathlib.Path``, or a :class:`rmjax.storage.RemotePath` for an
    fsspec URL (``s3://bucket/prefix``)."""
    return storage.path(results) / experiment.name


def _describe(diffs: list[tuple[str, Any, Any]]) -> str:
    text = [f"{k}: {old!r} -> {new!r}" for k, old, new in diffs]
    return "; ".join(text[:3]) + ("; ..." if len(text) > 3 else "")


def check_existing(run: Run, run_dir: pathlib.Path) -> str:
    """``"new"``, ``"complete"`` or ``"partial"``; UserError if the stored run has another config.

    A directory with neither checkpoint nor finished summary holds nothing worth keeping and
    counts as new.
    """
    has_ckpt = seed_processes.has_checkpoint(run_dir)
    complete = store.is_complete(run_dir)
    if not (has_ckpt or complete):
        return "new"
    cfg_path = run_dir / "config.json"
    if cfg_path.is_file():
        try:
            stored = json.loads(cfg_path.read_text()).get("config", {})
        except json.JSONDecodeError:
            stored = None
        diffs = config_differences(stored, run.config) if stored is not None else []
        if diffs:
            raise UserError(
                f"{run_dir}: stored run '{run.name}' was made with a different config "
                f"({_describe(diffs)}); delete the directory or use another --results")
    if not complete:
        inputs.verify(run_dir)  # an RM / map / task file changed since it started: refuse
    return "complete" if complete else "partial"


def prepare(experiment: Experiment, results: str | pathlib.Path,
            only: list[str] | tuple[str, ...] | None = None) -> tuple[pathlib.Path, list[Run], dict]:
    """Create the experiment directory, copy the file, and classify the selected runs."""
    runs = experiment.select(only)
    exp_dir = experiment_dir(experiment, results)
    states = {r.name: check_existing(r, exp_dir / r.name) for r in runs}
    exp_dir.mkdir(parents=True, exist_ok=True)
    if experiment.text:
        atomic_write_text(exp_dir / EXPERIMENT_COPY, experiment.text)
    return exp_dir, runs, states


ProgressFactory = Callable[[Run], ContextManager[Callable[[dict], None] | None]]


def _no_progress(run: Run):
    return contextlib.nullcontext(None)


def run_sweep(experiment: Experiment, results: str | pathlib.Path = "results", *,
              only: list[str] | tuple[str, ...] | None = None,
              progress: ProgressFactory | None = None,
              on_outcome: Callable[[RunOutcome], None] | None = None,
              launcher: str | None = None, address: str | None = None,
              ray_options: dict | None = None,
              slurm_options: dict | None = None,
              write_report: bool = True, keep_going: bool = True,
              processes: int | None = None,
              watchdog_s: float = seed_processes.DEFAULT_WATCHDOG_S,
              tensorboard: bool = True) -> SweepResult:
    """Run the selected runs of ``experiment`` (skipping finished ones) and write the report.

    ``progress(run)`` returns a context manager yielding a ``progress_fn`` for that run (or
    None). ``launcher="ray"`` runs each run as a Ray task (``address``: ``"local"`` or a
    cluster address); otherwise runs execute here, one after the other, each with its seeds
    spread over ``processes`` worker processes (None: in this process; see
    :func:`rmjax.train.runner.run_to_dir`); ``tensorboard=False`` writes no event files
    (local runs; Ray tasks always write them). ``launcher="slurm"`` submits one Slurm job per
    run through submitit (:mod:`rmjax.sweep.slurm_launcher`), with the experiment's ``[slurm]``
    table overridden by ``slurm_options`` (its keys; None: not given).
    """
    if launcher == "slurm":  # bad [slurm] values / flags fail before anything is written
        from rmjax.sweep.slurm_launcher import SlurmSpec, with_overrides

        slurm_spec = with_overrides(experiment.slurm or SlurmSpec(), dict(slurm_options or {}))
    exp_dir, runs, states = prepare(experiment, results, only)
    progress = progress or _no_progress
    outcomes: list[RunOutcome] = []

    def record(o: RunOutcome) -> None:
        outcomes.append(o)
        if on_outcome is not None:
            on_outcome(o)

    todo = []
    for run in runs:
        if states[run.name] == "complete":
            record(RunOutcome(run.name, "skipped", store.read_summary(exp_dir / run.name)))
        else:
            todo.append(run)

    if launcher == "ray":
        from rmjax.sweep.ray_launcher import run_with_ray

        run_with_ray(todo, exp_dir, address or "local", states=states,
                     records={r.name: run_record(experiment, r) for r in todo},
                     progress=progress, on_outcome=record, **(ray_options or {}))
    elif launcher == "slurm":
        from rmjax.sweep.slurm_launcher import run_with_slurm

        run_with_slurm(todo, exp_dir, slurm_spec, states=states,
                       records={r.name: run_record(experiment, r) for r in todo},
                       progress=progress, on_outcome=record)
    elif launcher is not None:
        raise UserError(f"unknown launcher {launcher!r} (valid: ray, slurm)")
    else:
        from rmjax.train.runner import run_to_dir

        for run in todo:
            status = "resumed" if states[run.name] == "partial" else "done"
            t0 = time.perf_counter()
            try:
                with progress(run) as progress_fn:
                    result = run_to_dir(run.config, exp_dir / run.name, progress_fn,
                                        extra_record=run_record(experiment, run),
                                        processes=processes, watchdog_s=watchdog_s,
                                        tensorboard=tensorboard)
            except Exception as exc:  # noqa: BLE001 - one failed run must not stop the others
                if not keep_going or _output_failure(exc, exp_dir):
                    raise  # the next runs could not write their results either
                msg = str(exc) if isinstance(exc, UserError) else \
                    f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                _write_error(exp_dir / run.name, exc)
                record(RunOutcome(run.name, "failed", store.read_summary(exp_dir / run.name),
                                  time.perf_counter() - t0, msg))
                continue
            (exp_dir / run.name / ERROR_FILE).unlink(missing_ok=True)
            record(RunOutcome(run.name, status, result.summary, time.perf_counter() - t0))

    order = {r.name: i for i, r in enumerate(runs)}
    outcomes.sort(key=lambda o: order[o.name])
    written = None
    if write_report:
        from rmjax.report.markdown import update_report

        _, written = update_report(exp_dir, experiment.report)
    return SweepResult(experiment, exp_dir, outcomes, written)


def _output_failure(exc: BaseException, exp_dir: pathlib.Path) -> bool:
    """A write under the experiment directory failed (a full disk, a read-only directory)."""
    from rmjax.errors import output_error
    from rmjax.store.checkpoint import CheckpointWriteError

    return isinstance(exc, CheckpointWriteError) or (
        isinstance(exc, OSError) and not storage.is_remote(exp_dir)
        and output_error(exc, exp_dir, "") is not None)


def _write_error(run_dir: pathlib.Path, exc: BaseException) -> None:
    """Keep the traceback of a failed run in ``<run>/error.txt`` (removed when it succeeds)."""
    import traceback

    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / ERROR_FILE,
                      "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)))


def run_record(experiment: Experiment, run: Run) -> dict[str, Any]:
    """Extra fields stored in the run's config.json."""
    return {"experiment": experiment.name, "run": run.name, "grid_index": run.grid_index,
            "grouping": "per-run: all seeds of the run in one vmapped call"}
