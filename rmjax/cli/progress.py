"""A live progress bar for training runs (rich), fed by the library's progress_fn."""

from __future__ import annotations

import contextlib
import math

from rich.console import Console
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                           TimeElapsedColumn, TimeRemainingColumn)


def _fmt(x) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4g}"


@contextlib.contextmanager
def training_progress(description: str, total_steps: int | None = None):
    """Yields a ``progress_fn`` that advances a bar with steps/s and the latest return."""
    console = Console(stderr=True)
    progress = Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("{task.fields[rate]} steps/s"), TextColumn("return {task.fields[ret]}"),
        TextColumn("eval {task.fields[eval]}"), TimeElapsedColumn(), TimeRemainingColumn(),
        console=console, transient=False,
    )
    task = progress.add_task(description, total=total_steps, rate="-", ret="-", eval="-")
    state = {"first_step": None, "first_time": None}

    def progress_fn(info: dict) -> None:
        rows = info["rows"]
        rets = [r["episode_return"] for r in rows if r.get("episode_return") == r.get("episode_return")]
        evals = [r["eval_return"] for r in rows]
        if state["first_step"] is None:
            # The first chunk includes compilation: measure speed from the second one on.
            state["first_step"], state["first_time"] = info["step"], info["elapsed_s"]
            rate = None
        else:
            dt = info["elapsed_s"] - state["first_time"]
            rate = (info["step"] - state["first_step"]) * len(rows) / dt if dt > 0 else None
        progress.update(task, total=info["total_steps"], completed=info["step"],
                        rate=_fmt(rate), ret=_fmt(sum(rets) / len(rets) if rets else None),
                        eval=_fmt(sum(evals) / len(evals) if evals else None))

    with progress:
        yield progress_fn
