"""The report's figure style: matplotlib on the Agg backend, one colour per algorithm, and how
a figure is saved. Every plotting module of :mod:`rmjax.report` draws through these."""

from __future__ import annotations

import os
import pathlib

os.environ.setdefault("MPLBACKEND", "Agg")

ALGO_COLORS = {"cpb": "tab:blue", "crm": "tab:orange", "rs": "tab:green", "crm-rs": "tab:red"}


def pyplot():
    """``matplotlib.pyplot``, on the Agg backend unless a notebook's inline backend is on."""
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "module://matplotlib_inline.backend_inline"):
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def color(algo: str, i: int) -> str:
    """The algorithm's colour (the i-th free colour for other labels)."""
    return ALGO_COLORS.get(algo, f"C{(i + 4) % 10}")


def save(fig, path) -> pathlib.Path:
    """Lay out ``fig``, write it to ``path`` (making its directory) and close it."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    pyplot().close(fig)
    return path
