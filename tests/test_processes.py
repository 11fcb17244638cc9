"""Seeds over worker processes: layout, equality with one process, resume, watchdog."""

from __future__ import annotations

import os
import signal
import threading
import time

import psutil
import pytest

from rmjax.train.config import merge, resolve_config
from rmjax.train.defaults import task_defaults
from rmjax.train.processes import (SeedGroup, TrainingStalled, locate_seed, plan_groups,
                                   train_in_processes, worker_dirs)
from rmjax.train.run import train

from conftest import run_main


def _office_config(seeds: int, steps: int = 6_000, eval_points: int = 3):
    return resolve_config(merge(task_defaults("office-t3"), {
        "env": "office-t3", "algo": "crm", "seeds": seeds, "steps": steps,
        "eval_points": eval_points}))


def _without_time(rows):
    return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows]


def test_plan_groups_pads_to_equal_groups():
    assert plan_groups(8, 2) == [SeedGroup(0, 0, 4, 4), SeedGroup(1, 4, 4, 4)]
    # 5 seeds on 2 cores: 3 + 3, the last seed of the second group is padding.
    assert plan_groups(5, 2) == [SeedGroup(0, 0, 3, 3), SeedGroup(1, 3, 3, 2)]
    assert plan_groups(1, 2) == [SeedGroup(0, 0, 1, 1)]
    # Never a process with padding only: 5 seeds on 4 cores use 3 processes of 2.
    assert [g.real for g in plan_groups(5, 4)] == [2, 2, 1]
    assert sum(g.real for g in plan_groups(7, 3)) == 7


@pytest.mark.slow
def test_processes_give_the_rows_of_one_process(tmp_path):
    config = _office_config(seeds=3)
    seen = []
    spread = train_in_processes(config, tmp_path / "run", processes=2,
                                progress_fn=lambda info: seen.append(info["chunk"]))
    alone = train(config)
    assert spread.summary["complete"] and spread.summary["processes"] == 2
    assert spread.summary["padding_seeds"] == 1
    assert _without_time(spread.rows) == _without_time(alone.rows)  # padding seed dropped
    # the same diagnostics; a reduction over 2 seeds' Q-tables may round unlike one over 3
    assert [list(r.items())[:2] for r in spread.learner_rows] == [
        list(r.items())[:2] for r in alone.learner_rows]
    assert spread.learner_rows == [pytest.approx(r, rel=1e-6) for r in alone.learner_rows]
    assert seen == [1, 2, 3]
    assert [p.name for p in worker_dirs(tmp_path / "run")] == ["0", "1"]
    # Where each seed's carry lives (what the report's swimmer-path rollout loads).
    directory, sub, index = locate_seed(tmp_path / "run", config, 2)
    assert directory == tmp_path / "run" / "workers" / "1" and index == 0
    assert (sub.seed, sub.seeds) == (config.seed + 2, 2)  # 1 real + 1 padding seed
    directory, sub, index = locate_seed(tmp_path / "run", config, 1)
    assert directory.name == "0" and index == 1 and sub.seed == config.seed
    with pytest.raises(IndexError):
        locate_seed(tmp_path / "run", config, 3)  # the padding seed is not the run's


@pytest.mark.slow
def test_processes_resume_where_they_stopped(tmp_path):
    config = _office_config(seeds=2, eval_points=4)
    first = train_in_processes(config, tmp_path, processes=2, stop_after_chunks=2)
    assert not first.summary["complete"] and first.summary["chunks_done"] == 2
    rest = train_in_processes(config, tmp_path, processes=2)
    assert rest.resumed_from_chunk == 2 and rest.summary["complete"]
    alone = train(config)
    assert _without_time(rest.rows) == _without_time(alone.rows)
    assert rest.learner_rows == alone.learner_rows


def _worker_pids() -> list[int]:
    return [p.pid for p in psutil.Process().children(recursive=True)
            if "rmjax.train.worker" in " ".join(p.cmdline())]


def _freeze_first_worker_after_a_chunk(run_dir, frozen: list):
    """SIGSTOP worker 0 once it wrote its first rows: a process that makes no progress."""
    deadline = time.monotonic() + 240
    rows = run_dir / "workers" / "0" / "rows.json"
    while time.monotonic() < deadline:
        if rows.is_file():
            for p in psutil.Process().children(recursive=True):
                if "rmjax.train.worker" in " ".join(p.cmdline()) and \
                        str(run_dir / "workers" / "0") in " ".join(p.cmdline()):
                    os.kill(p.pid, signal.SIGSTOP)
                    frozen.append(p.pid)
                    return
        time.sleep(0.05)


def _run_with_a_frozen_worker(run_dir, max_restarts):
    # 20 chunks: worker 0 is frozen after its first; the other 19 took 1.8 s (load 4.6 on
    # the 2-core EPYC), against this 50 ms poll, so the freeze always comes mid-run.
    # One worker with both seeds: the watchdog watches each worker on its own, and this
    # process's `train(config)` then runs the worker's programs (persistent cache hits).
    # Two workers side by side: test_train's processes test.
    config = _office_config(seeds=2, steps=20_000, eval_points=20)
    frozen: list[int] = []
    watcher = threading.Thread(target=_freeze_first_worker_after_a_chunk,
                               args=(run_dir, frozen), daemon=True)
    watcher.start()
    try:
        return config, frozen, train_in_processes(
            config, run_dir, processes=1, watchdog_s=3.0, startup_s=240.0,
            max_restarts=max_restarts)
    finally:
        watcher.join(timeout=1)


def test_watchdog_restarts_a_stalled_worker(tmp_path):
    config, frozen, result = _run_with_a_frozen_worker(tmp_path, max_restarts=2)
    assert frozen, "the worker was never frozen"
    assert not psutil.pid_exists(frozen[0]) or \
        psutil.Process(frozen[0]).status() == psutil.STATUS_ZOMBIE
    assert result.summary["restarts"] >= 1 and result.summary["complete"]
    assert _without_time(result.rows) == _without_time(train(config).rows)


def test_watchdog_gives_up_with_a_clear_error(tmp_path):
    with pytest.raises(TrainingStalled, match=r"no progress for \d+ s .*seeds 0\.\.1 .*resume"):
        _run_with_a_frozen_worker(tmp_path, max_restarts=0)
    assert not _worker_pids()  # every worker was stopped


def test_cli_rejects_a_bad_process_count(tmp_path, capsys):
    # in this process: it fails before any training
    code, _, stderr = run_main(capsys, "train", "office-t3", "--processes", "0", "--out",
                               str(tmp_path))
    assert code == 2
    err = [ln for ln in stderr.splitlines() if ln.startswith("rmjax:")]
    assert err and "--processes" in err[0] and "positive integer" in err[0]
    assert "Traceback" not in stderr


# The CLI training over worker processes:
# test_train.py::test_train_cli_writes_config_metrics_summary.
