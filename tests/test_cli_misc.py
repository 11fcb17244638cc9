"""`rmjax --version`, quiet imports (no "Failed to import warp" lines), `rmjax train --help`."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import pytest

import rmjax
from rmjax.cli import main

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _rmjax(*args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "RMJAX_SHOW_WARP_IMPORT"}
    return subprocess.run([sys.executable, "-m", "rmjax", *args], capture_output=True,
                          text=True, cwd=ROOT, env=env, timeout=300)


def test_version_and_quiet_imports():
    out = _rmjax("--version")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"rmjax {rmjax.__version__}"
    # `env list` imports brax and MJX, whose warp module prints when Warp is absent.
    listed = _rmjax("env", "list")
    assert listed.returncode == 0, listed.stderr
    assert "office-t3" in listed.stdout.split()
    for res in (out, listed):
        both = res.stdout + res.stderr
        assert "Failed to import warp" not in both
        assert "Failed to import mujoco_warp" not in both


def test_quiet_filter_keeps_other_output(capsys):
    from rmjax import _quiet

    _quiet._filtered_write("Failed to import warp: No module named 'warp'\nkeep me\n"
                           "Failed to import mujoco_warp: No module named 'warp'\n")
    assert capsys.readouterr().out == "keep me\n"
    import mujoco.mjx.warp as mjxw  # imported through the hook (or earlier, by brax)

    assert hasattr(mjxw, "WARP_INSTALLED")


def test_train_help_lists_tasks_and_keys(capsys):
    with pytest.raises(SystemExit) as info:
        main(["train", "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    import rmjax.envs
    from rmjax.train.config import TrainConfig

    for section in ("Tasks", "Config keys", "Learner settings"):
        assert f"\n{section} " in text
    tasks = text.split("\nTasks ")[1].split("\nConfig keys")[0]
    for name in rmjax.envs.names():
        assert f"\n  {name} " in tasks
    keys = text.split("\nConfig keys")[1].split("\nLearner settings")[0]
    for key in TrainConfig.model_fields:
        assert f"\n  {key} " in keys, key
    assert "actor_lr" in text.split("\nLearner settings")[1]


def test_processes_auto_is_inline_when_a_gpu_is_visible(monkeypatch):
    from rmjax.cli import layout
    from rmjax.train import processes

    monkeypatch.setattr(layout, "accelerator_visible", lambda: True)
    assert layout.resolve_processes("auto") is None
    monkeypatch.setattr(layout, "accelerator_visible", lambda: False)
    assert layout.resolve_processes("auto") == processes.default_processes()
    assert layout.resolve_processes("inline") is None and layout.resolve_processes("3") == 3
    # JAX_PLATFORMS=cpu wins over an installed plugin.
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    assert processes.accelerator_visible() is False
    monkeypatch.delenv("JAX_PLATFORMS")
    import importlib.util

    if importlib.util.find_spec("jax_cuda12_plugin") is None:  # the CPU install
        assert processes.accelerator_visible() is False


def _run_column(text: str) -> list[str]:
    """The run column's cells of a rendered table, lines of a folded cell joined."""
    cells, current = [], ""
    for line in text.splitlines():
        if not line.startswith("│"):
            continue
        parts = line.split("│")
        first, status = parts[1].strip(), parts[2].strip()
        if status and current:  # a new row starts where the status column has text
            cells.append(current)
            current = ""
        current += first
    return cells + ([current] if current else [])


@pytest.mark.parametrize("width", [200, 100, 60])
def test_sweep_summary_table_keeps_whole_run_names(width):
    import io

    from rich.console import Console

    from rmjax.cli.sweep_cmd import _final_table
    from rmjax.sweep.experiment import parse_experiment
    from rmjax.sweep.sweep import RunOutcome, SweepResult

    exp = parse_experiment({"name": "long", "defaults": {"steps": 10}, "grid": [
        {"env": "office-t3", "algo": ["cpb", "crm"], "qlearning": {"lr": [0.1, 0.25]},
         "tag": "a-rather-long-tag-for-this-run"}]}, "long.toml")
    outcomes = [RunOutcome(r.name, "done", {"steps": 10, "normalized_reward_per_step":
                                            {"median": 0.5}}, 1.0) for r in exp.runs]
    buf = io.StringIO()
    console = Console(file=buf, width=width)
    _final_table(SweepResult(exp, pathlib.Path("results/long"), outcomes), console)
    text = buf.getvalue()
    names = [r.name for r in exp.runs]
    assert max(map(len, names)) > 50 and "…" not in text
    assert _run_column(text) == names
    if width >= 150:  # room enough: every name on one line
        assert all(any(name in line for line in text.splitlines()) for name in names)
