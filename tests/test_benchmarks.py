"""Smoke test of the benchmark runner (slow: starts JAX processes; `make test-slow`)."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_run_all_quick_learner(tmp_path):
    results = tmp_path / "results"
    readme_before = (ROOT / "README.md").read_text()
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "run_all.py"), "--quick", "--only", "learner",
         "--results", str(results)],
        cwd=ROOT, env=dict(os.environ), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]

    doc = json.loads((results / "learner.json").read_text())
    assert doc["mode"] == "quick" and "--only learner" in doc["command"]
    updates = [r for r in doc["records"] if r["params"]["kind"] == "ddpg update"]
    assert {r["params"]["batch_rows"] for r in updates} == {64, 256}
    for r in updates:
        m = r["metrics"]
        rate = m["updates_per_s"]
        assert rate["min"] <= rate["median"] <= rate["max"]
        assert 0 < m["fraction_of_peak"] < 5
        for key in ("cpu_model", "cpu_count", "versions", "git_commit", "device"):
            assert key in r["machine"]
        assert r["date"]

    run = json.loads((results / "run_all.json").read_text())
    assert run["failed"] == [] and [b["benchmark"] for b in run["benchmarks"]] == ["learner"]
    summary = (results / "summary.md").read_text()
    assert "DDPG updates" in summary and "| 64 |" in summary
    # A results directory other than the default leaves the docs alone.
    assert (ROOT / "README.md").read_text() == readme_before


def test_ddpg_flop_count():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import bench_learner
    finally:
        sys.path.pop(0)
    # 2 x 256 actor (14 -> 2) and critic (16 -> 1) at 64 rows: 4 A - A1 + 6 C - C1.
    a = 2 * 64 * (14 * 256 + 256 * 256 + 256 * 2)
    c = 2 * 64 * (16 * 256 + 256 * 256 + 256 * 1)
    a1, c1 = 2 * 64 * 14 * 256, 2 * 64 * 16 * 256
    assert bench_learner.ddpg_update_flops(64, 14, 2) == 4 * a - a1 + 6 * c - c1
