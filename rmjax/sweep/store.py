"""The result store: one directory per run, every file written atomically.

``<run>/config.json``   the full resolved config, library versions, git commit, machine
``<run>/metrics.csv``   long format, one row per seed and evaluation point
``<run>/learner.csv``   the learner's diagnostics, one row per seed and chunk (docs/tracking.md)
``<run>/tb/seed_<s>/``  TensorBoard event files of both (rmjax.sweep.tracking)
``<run>/summary.json``  final-point statistics over seeds; ``"complete": true`` once done
``<run>/checkpoint.msgpack``  the training carry (see rmjax.train.checkpoint)
"""

from __future__ import annotations

import csv
import io
import json
import os
import pathlib
import platform
import subprocess
from typing import Any

from rmjax.train.checkpoint import atomic_write_text
from rmjax.train.config import TrainConfig

LEARNER_CSV = "learner.csv"
FIRST_COLUMNS = ["seed", "step", "episodes", "episode_return", "reward_per_step", "eval_return",
                 "eval_reward_per_step", "normalized_reward_per_step",
                 "normalized_eval_reward_per_step"]


def git_commit() -> str | None:
    try:
        root = pathlib.Path(__file__).resolve().parents[2]
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def cpuinfo_value(key: str, cpuinfo: pathlib.Path = pathlib.Path("/proc/cpuinfo")) -> str | None:
    """The first ``key : value`` line's value in ``/proc/cpuinfo`` (``None`` without one)."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return None
    for line in text.splitlines():
        name, sep, value = line.partition(":")
        if sep and name.strip() == key:
            return value.strip()
    return None


def cpu_model() -> str:
    return cpuinfo_value("model name") or platform.processor() or platform.machine()


def cpu_flags(cpuinfo: pathlib.Path = pathlib.Path("/proc/cpuinfo")) -> set[str] | None:
    """The CPU's feature flags (``None`` where ``/proc/cpuinfo`` has none: not Linux, not x86)."""
    flags = cpuinfo_value("flags", cpuinfo)
    return None if flags is None else set(flags.split())


def environment_record() -> dict[str, Any]:
    """Versions and machine facts stored with every result."""
    from importlib import metadata

    import jax

    versions = {}
    for pkg in ("rmjax", "jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax", "optax"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    devices = jax.devices()
    return {
        "versions": versions,
        "git_commit": git_commit(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "device": f"{len(devices)} x {devices[0].device_kind} ({devices[0].platform})",
    }


def metrics_csv(rows: list[dict]) -> str:
    cols: list[str] = []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    ordered = [c for c in FIRST_COLUMNS if c in cols] + [c for c in cols if c not in FIRST_COLUMNS]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=ordered, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: r.get(k, "") for k in ordered})
    return buf.getvalue()


def learner_csv(rows: list[dict]) -> str:
    """``seed, step``, then the diagnostics in name order; NaN (no update in that chunk) and
    missing values are empty cells."""
    names = sorted({k for r in rows for k in r} - {"seed", "step"})
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["seed", "step", *names])
    for r in rows:
        cells = [r.get(k) for k in names]
        writer.writerow([r["seed"], r["step"],
                         *("" if v is None or v != v else v for v in cells)])
    return buf.getvalue()


def write_learner(run_dir: str | os.PathLike, rows: list[dict]) -> None:
    """``learner.csv`` from every learner row so far (nothing without rows: a run resumed
    from a checkpoint older than the tracking has none before its resume point)."""
    if rows:
        atomic_write_text(pathlib.Path(run_dir) / LEARNER_CSV, learner_csv(rows))


def write_config(run_dir: str | os.PathLike, config: TrainConfig, extra: dict | None = None):
    record = {"config": config.model_dump(mode="json"), **environment_record(), **(extra or {})}
    atomic_write_text(pathlib.Path(run_dir) / "config.json",
                      json.dumps(record, indent=2, default=str) + "\n")


def write_results(run_dir: str | os.PathLike, rows: list[dict], summary: dict) -> None:
    run_dir = pathlib.Path(run_dir)
    atomic_write_text(run_dir / "metrics.csv", metrics_csv(rows))
    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")


def read_summary(run_dir: str | os.PathLike) -> dict | None:
    path = pathlib.Path(run_dir) / "summary.json"
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return None


def is_complete(run_dir: str | os.PathLike) -> bool:
    summary = read_summary(run_dir)
    return bool(summary and summary.get("complete"))


def read_metrics(run_dir: str | os.PathLike):
    import pandas as pd

    return pd.read_csv(pathlib.Path(run_dir) / "metrics.csv")
