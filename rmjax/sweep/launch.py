"""What the sweep's launchers share: a run's outcome and its progress read from the store.

``rmjax.sweep.sweep`` runs the runs here or hands them to a launcher
(:mod:`rmjax.sweep.ray_launcher`, :mod:`rmjax.sweep.slurm_launcher`); each launcher reports
every run as a :class:`RunOutcome` and feeds the run's progress bar from the run's partial
``summary.json`` (:func:`poll_progress`), written after every chunk wherever the run trains.
This module imports neither the sweep nor a launcher, so that they need not import each
other (``rmjax.sweep.sweep`` re-exports :class:`RunOutcome`).
"""

from __future__ import annotations

import dataclasses

from rmjax import store


@dataclasses.dataclass
class RunOutcome:
    name: str
    status: str  # "skipped" (already complete), "done", "resumed", "failed"
    summary: dict | None
    seconds: float = 0.0
    error: str | None = None


def poll_progress(run, run_dir, progress_fn, seen: dict) -> None:
    """Feed the run's progress bar from its partial summary (chunks done / num chunks);
    ``seen`` (run name -> last state shown) keeps an unchanged state from being shown twice."""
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
