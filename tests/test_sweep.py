"""Sweeps: resume after a SIGKILL (real subprocess), skipping finished runs, the Ray launcher."""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest

from rmjax import store
from rmjax.sweep.experiment import load_experiment
from rmjax.sweep.sweep import run_sweep
from rmjax.train import processes as seed_processes

ROOT = pathlib.Path(__file__).resolve().parents[1]

# Two office runs with many short chunks, so the second is caught mid-way (20 chunks of 200
# steps take about 1 s after the first checkpoint: the test polls every 10 ms).
RESUME_EXP = """
name = "resume"
[defaults]
seeds = 2
steps = 4_000
eval_points = 20
stats_window = 10
[[grid]]
env = "office-t3"
algo = ["cpb", "crm"]
[report]
threshold = 0.5
bootstrap_reps = 100
"""


ONE_WORKER = ("--no-report", "--processes", "1")


def _sweep_cmd(exp_file, results, *extra):
    return [sys.executable, "-m", "rmjax", "sweep", str(exp_file), "--results", str(results),
            "--no-progress", *extra]


def _env():
    env = dict(os.environ)
    env.setdefault("RMJAX_CPU_DEVICES", "1")
    return env


def _metrics(run_dir):
    return pd.read_csv(run_dir / "metrics.csv").drop(columns=["wall_time_s"])


def _workers_in(results) -> list:
    import psutil

    found = []
    for p in psutil.process_iter(["cmdline"]):
        cmd = " ".join(p.info["cmdline"] or [])
        if "rmjax.train.worker" in cmd and str(results) in cmd:
            found.append(p.pid)
    return found


def test_resume_after_kill(tmp_path):
    exp_file = tmp_path / "resume.toml"
    exp_file.write_text(RESUME_EXP)
    results = tmp_path / "killed"
    first, second = results / "resume" / "office-t3__cpb", results / "resume" / "office-t3__crm"

    # One worker process per run (2 seeds vmapped): the kill and the orphan check need a
    # worker, not two; its programs are those of the in-process clean run below, which the
    # persistent cache then serves. Multi-worker resume: test_processes.py.
    proc = subprocess.Popen(_sweep_cmd(exp_file, results, *ONE_WORKER), env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT)
    deadline = time.monotonic() + 240
    killed_at = None
    try:
        while time.monotonic() < deadline:
            if store.is_complete(first) and seed_processes.has_checkpoint(second) \
                    and not store.is_complete(second):
                proc.send_signal(signal.SIGKILL)
                killed_at = time.monotonic()
                break
            if proc.poll() is not None:
                break
            time.sleep(0.01)
    finally:
        if proc.poll() is None and killed_at is None:
            proc.kill()
        out = proc.communicate(timeout=60)[0].decode()
    assert killed_at is not None, (f"never caught the second run mid-way "
                                   f"(rc {proc.returncode}):\n{out[-2000:]}")
    assert proc.returncode == -signal.SIGKILL
    assert not store.is_complete(second)
    # Its worker processes died with it (no orphan keeps writing into the run directory).
    deadline = time.monotonic() + 10
    while _workers_in(results) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _workers_in(results)
    first_mtime = (first / "metrics.csv").stat().st_mtime_ns

    rerun = subprocess.run(_sweep_cmd(exp_file, results, *ONE_WORKER), env=_env(), cwd=ROOT,
                           capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert "office-t3__cpb: already complete, skipped" in rerun.stderr
    assert "resumed" in rerun.stderr
    assert (first / "metrics.csv").stat().st_mtime_ns == first_mtime
    assert store.is_complete(second)

    # The resumed run has the same results as an uninterrupted one (bit-identical resume).
    exp = load_experiment(exp_file)
    clean = run_sweep(exp, tmp_path / "clean", only=["office-t3__crm"], write_report=False)
    assert [o.status for o in clean.outcomes] == ["done"]
    pd.testing.assert_frame_equal(_metrics(second), _metrics(clean.directory / second.name))

    # A third call does nothing but report.
    again = run_sweep(exp, results, write_report=False)
    assert [o.status for o in again.outcomes] == ["skipped", "skipped"]


def test_changed_config_is_refused(tmp_path):
    from rmjax.errors import UserError

    exp_file = tmp_path / "resume.toml"
    exp_file.write_text(RESUME_EXP.replace("4_000", "1_000").replace("eval_points = 20",
                                                                       "eval_points = 2"))
    exp = load_experiment(exp_file)
    run_sweep(exp, tmp_path, only=["*__crm"], write_report=False)
    # A run stored before a config key existed counts as having that key's default (upgrading
    # rmjax must not orphan a half-finished sweep); any other difference is refused.
    cfg_file = tmp_path / exp.name / "office-t3__crm" / "config.json"
    record = json.loads(cfg_file.read_text())
    for key in ("hrm", "shaping", "abstract_mdp"):
        del record["config"][key]
    cfg_file.write_text(json.dumps(record))
    again = run_sweep(exp, tmp_path, only=["*__crm"], write_report=False)
    assert [o.status for o in again.outcomes] == ["skipped"]
    exp_file.write_text(exp_file.read_text().replace("1_000", "1_500"))
    with pytest.raises(UserError, match="different config .*steps: 1000 -> 1500"):
        run_sweep(load_experiment(exp_file), tmp_path, only=["office-t3__crm"])
    with pytest.raises(UserError, match="matches no run"):
        run_sweep(exp, tmp_path, only=["nope"])


@pytest.mark.slow  # heavy compile; `make test-slow`
@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")
def test_ray_launcher(tmp_path):
    ray = pytest.importorskip("ray")
    exp_file = tmp_path / "ray.toml"
    exp_file.write_text(RESUME_EXP.replace('name = "resume"', 'name = "ray"')
                        .replace("4_000", "2_000").replace("eval_points = 20", "eval_points = 2")
                        .replace('algo = ["cpb", "crm"]', 'algo = ["crm"]'))
    exp = load_experiment(exp_file)
    seen = []
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        result = run_sweep(exp, tmp_path / "results", launcher="ray", address="local",
                           on_outcome=seen.append, write_report=False)
    finally:
        ray.shutdown()
    assert [(o.name, o.status) for o in result.outcomes] == [("office-t3__crm", "done")], \
        [o.error for o in result.outcomes]
    run_dir = result.directory / "office-t3__crm"
    assert store.is_complete(run_dir)
    record = store.read_summary(run_dir)
    assert record["steps"] == 2000 and record["seeds"] == 2
    import json

    launcher = json.loads((run_dir / "config.json").read_text())["launcher"]
    assert launcher["name"] == "ray" and len(launcher["ray_node_id"]) == 56, launcher
    assert not (run_dir / "run.lock").exists()
    assert len(pd.read_csv(run_dir / "metrics.csv")) == 2 * 2


def test_no_ray_import_without_launcher():
    code = ("import sys, rmjax.cli.sweep_cmd, rmjax.sweep.sweep, rmjax.report.markdown; "
            "assert 'ray' not in sys.modules, 'ray imported'")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, env=_env())
