"""``--processes`` and ``--watchdog``: how a run spreads its seeds and when it gives up."""

from __future__ import annotations

import click

from rmjax.train.processes import DEFAULT_WATCHDOG_S, accelerator_visible, default_processes


def resolve_processes(value: str) -> int | None:
    """``auto`` (one per core on a CPU; with a GPU, this process: every seed vmapped on the
    one device), ``inline`` (this process, no workers) or a count."""
    if value == "auto":
        return None if accelerator_visible() else default_processes()
    if value == "inline":
        return None
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise click.BadParameter(f"expected auto, inline or a positive integer, got {value!r}",
                                 param_hint="'--processes'")
    return n


def layout_options(fn):
    fn = click.option(
        "--watchdog", type=click.FloatRange(min=1), default=DEFAULT_WATCHDOG_S,
        show_default=True, metavar="SECONDS",
        help="restart a worker that finishes no chunk for this long (or 4x its slowest "
             "chunk); give up after 2 restarts")(fn)
    fn = click.option(
        "--processes", default="auto", show_default=True, metavar="N|auto|inline",
        help="worker processes the seeds are spread over (auto: one per core, or this "
             "process when a GPU is visible; inline: train in this process)")(fn)
    return fn
