"""Results on object storage, against a real S3 API (moto's standalone server, tests/moto_s3.py):
a sweep into ``s3://`` killed with SIGKILL and resumed from the bucket alone, the report made
from the bucket, ``rmjax.results.load`` of the bucket equal to a local copy's, run locks by
conditional PUT, and one-line errors for bad URLs."""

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
from moto_s3 import moto_s3  # noqa: F401  (the fixture)

import rmjax.results
from rmjax import storage
from rmjax.errors import UserError
from rmjax import store
from rmjax.sweep.experiment import load_experiment
from rmjax.sweep.sweep import run_sweep
from rmjax.train import processes as seed_processes

ROOT = pathlib.Path(__file__).resolve().parents[1]

# Two office runs with many short chunks, so the second is caught mid-way.
EXP = """
name = "s3sweep"
[defaults]
seeds = 2
steps = 3_000
eval_points = 15
stats_window = 10
[[grid]]
env = "office-t3"
algo = ["cpb", "crm"]
[report]
threshold = 0.5
bootstrap_reps = 100
"""


def _env(**extra):
    return {**os.environ, "RMJAX_CPU_DEVICES": "1", **extra}


def _metrics(run_dir):
    return pd.read_csv(run_dir / "metrics.csv").drop(columns=["wall_time_s"])


def _sweep(exp_file, results, *extra):
    return [sys.executable, "-m", "rmjax", "sweep", str(exp_file), "--results", results,
            "--no-progress", *extra]


@pytest.mark.slow
def test_sweep_killed_resumed_reported_loaded(moto_s3, tmp_path):  # noqa: F811
    bucket = moto_s3.bucket()
    results = f"s3://{bucket}/prefix"
    exp_file = tmp_path / "s3sweep.toml"
    exp_file.write_text(EXP)
    first, second = f"{results}/s3sweep/office-t3__cpb", f"{results}/s3sweep/office-t3__crm"

    first_tmp = tmp_path / "first-tmp"  # where the killed sweep's staging copy stays behind
    first_tmp.mkdir()
    proc = subprocess.Popen(_sweep(exp_file, results, "--no-report"),
                            env=_env(TMPDIR=str(first_tmp)), cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    killed = False
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if store.is_complete(first) and seed_processes.has_checkpoint(second) \
                    and not store.is_complete(second):
                proc.send_signal(signal.SIGKILL)
                killed = True
                break
            time.sleep(0.2)
    finally:
        if proc.poll() is None and not killed:
            proc.kill()
        out = proc.communicate(timeout=60)[0].decode()
    assert killed, f"never caught the second run mid-way (rc {proc.returncode}):\n{out[-2000:]}"
    assert proc.returncode == -signal.SIGKILL
    keys = moto_s3.keys(bucket, "prefix/s3sweep/")
    # The killed run's lock is left behind; its checkpoint and partial results are in the bucket.
    assert "prefix/s3sweep/office-t3__crm/run.lock" in keys
    assert not store.is_complete(second)
    assert not any(k.endswith(".tmp") for k in keys)
    first_summary = storage.path(first + "/summary.json").read_bytes()

    # Resume from the bucket alone: an empty temporary directory, another working directory.
    fresh_tmp = tmp_path / "fresh-tmp"
    fresh_tmp.mkdir()
    rerun = subprocess.run(_sweep(exp_file, results), env=_env(TMPDIR=str(fresh_tmp)),
                           cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert "office-t3__cpb: already complete, skipped" in rerun.stderr
    assert "resumed" in rerun.stderr
    assert storage.path(first + "/summary.json").read_bytes() == first_summary
    assert store.is_complete(second)
    keys = moto_s3.keys(bucket, "prefix/s3sweep/")
    assert not any(k.endswith("run.lock") for k in keys)  # taken over from the dead holder
    assert "prefix/s3sweep/report.md" in keys and "prefix/s3sweep/plots/final_iqm.png" in keys
    assert list(fresh_tmp.iterdir()) == []  # the staging copy went away

    # The resumed run equals an uninterrupted local one, bit for bit.
    local = moto_s3.download(f"{results}/s3sweep", tmp_path / "copy" / "s3sweep")
    clean = run_sweep(load_experiment(exp_file), tmp_path / "clean", only=["office-t3__crm"],
                      write_report=False, processes=2)
    pd.testing.assert_frame_equal(_metrics(local / "office-t3__crm"),
                                  _metrics(clean.directory / "office-t3__crm"))

    # The report again, from the bucket (rmjax plot), and results.load from the bucket.
    storage.path(f"{results}/s3sweep/report.md").unlink()
    plot = subprocess.run([sys.executable, "-m", "rmjax", "plot", f"{results}/s3sweep"],
                          env=_env(), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert plot.returncode == 0, plot.stderr[-3000:]
    assert f"report: {results}/s3sweep/report.md" in plot.stdout
    report = storage.path(f"{results}/s3sweep/report.md").read_text()
    assert f"from `{results}/s3sweep` (2 runs" in report and "## office-t3" in report
    pd.testing.assert_frame_equal(rmjax.results.load(f"{results}/s3sweep"),
                                  rmjax.results.load(local))


def test_run_lock_is_a_conditional_put(moto_s3):  # noqa: F811
    run = f"s3://{moto_s3.bucket()}/exp/run"
    with store.run_lock(run) as held:
        body = json.loads(storage.path(run + "/run.lock").read_text())
        assert body["pid"] == os.getpid() and body["token"] == held.token
        with pytest.raises(store.RunLocked, match="being trained by process"):
            store.RunLock(run).acquire()
    assert not storage.path(run + "/run.lock").exists()
    # A dead holder's lock (this host, no such process) is taken over.
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    storage.path(run + "/run.lock").write_text(json.dumps(
        {"host": __import__("socket").gethostname(), "pid": int(dead.stdout),
         "token": "old", "heartbeat": time.time()}))
    with store.run_lock(run) as held:
        assert json.loads(storage.path(run + "/run.lock").read_text())["token"] == held.token
    # One renewed by a live holder on another machine is not; one gone stale is.
    other = {"host": "elsewhere", "pid": 1, "token": "x", "heartbeat": time.time()}
    storage.path(run + "/run.lock").write_text(json.dumps(other))
    with pytest.raises(store.RunLocked):
        store.RunLock(run).acquire()
    storage.path(run + "/run.lock").write_text(json.dumps({**other, "heartbeat": 0}))
    store.RunLock(run).acquire().release()


def test_bad_urls_are_one_line_errors(moto_s3, tmp_path, monkeypatch, capsys):  # noqa: F811
    from rmjax.cli.outdir import prepare_output_dir

    with pytest.raises(UserError, match=r"unknown protocol 'nope://'"):
        prepare_output_dir("nope://bucket/prefix", "--results")
    with pytest.raises(UserError, match=r"--results s3://no-such-bucket/p: .*no such bucket "
                                        r"'no-such-bucket'"):
        prepare_output_dir("s3://no-such-bucket/p", "--results")
    bucket = moto_s3.bucket()
    exp = tmp_path / "e.toml"
    exp.write_text(EXP)
    monkeypatch.delenv("AWS_ACCESS_KEY_ID")
    monkeypatch.delenv("AWS_SECRET_ACCESS_KEY")
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", str(tmp_path / "none"))
    monkeypatch.setenv("AWS_CONFIG_FILE", str(tmp_path / "none"))
    from rmjax.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["sweep", str(exp), "--results", f"s3://{bucket}/p", "--no-progress"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0, err
    assert "no credentials" in err and f"--results s3://{bucket}/p" in err


def test_store_files_on_a_url(moto_s3):  # noqa: F811
    """The store's readers and writers, and the [sweep] results key's URL check."""
    run = f"s3://{moto_s3.bucket()}/e/r"
    assert store.read_summary(run) is None and not store.is_complete(run)
    store.write_results(run, [{"seed": 0, "step": 10, "episode_return": 1.5}],
                        {"complete": True})
    assert store.is_complete(run)
    assert store.read_metrics(run).to_dict("records") == [
        {"seed": 0, "step": 10, "episode_return": 1.5}]
    assert [p.name for p in storage.path(run).iterdir()] == ["metrics.csv", "summary.json"]
    assert storage.path("file:///tmp/x") == pathlib.Path("/tmp/x")


def test_sweep_results_key(moto_s3, tmp_path, capsys):  # noqa: F811
    """``[sweep] results`` is the store root when --results is not given; bad keys are
    one-line errors."""
    from rmjax.cli import main

    bucket = moto_s3.bucket()
    exp = tmp_path / "keyed.toml"
    exp.write_text(EXP.replace('name = "s3sweep"', 'name = "keyed"')
                   + f'[sweep]\nresults = "s3://{bucket}/root"\n')
    assert load_experiment(exp).results == f"s3://{bucket}/root"
    done = f"s3://{bucket}/root/keyed/office-t3__cpb"
    store.write_results(done, [], {"complete": True})
    with pytest.raises(SystemExit) as exit_:
        main(["sweep", str(exp), "--list"])
    assert exit_.value.code == 0
    listed = dict(line.split("\t")[:2] for line in capsys.readouterr().out.splitlines())
    assert listed == {"office-t3__cpb": "complete", "office-t3__crm": "new"}
    exp.write_text(EXP + '[sweep]\nresult = "x"\n')
    with pytest.raises(UserError, match=r"\[sweep\]: unknown key 'result'.*results"):
        load_experiment(exp)
    exp.write_text(EXP + '[sweep]\nresults = "nope://x/y"\n')
    with pytest.raises(UserError, match="unknown protocol 'nope://'"):
        load_experiment(exp)


def test_staged_upload_keeps_the_bucket_resumable(moto_s3, tmp_path):  # noqa: F811
    """A manifest goes up only once every block it names is in the bucket; blocks the bucket's
    manifest still names are never deleted."""
    import numpy as np

    from rmjax.store import checkpoint

    remote = storage.path(f"s3://{moto_s3.bucket()}/e/run")
    local = tmp_path / "stage"
    big = checkpoint.BLOCK_BYTES // 4 + 1  # float32s: just over one block
    template = {"x": np.zeros(big, np.float32)}
    staged = store.StagedRun(remote, local)
    staged.download()
    checkpoint.save(local, {"x": np.full(big, 1.0, np.float32)}, {"chunks_done": 1})
    staged.push()

    def restored_from_bucket(where):
        fresh = store.StagedRun(remote, tmp_path / where)
        fresh.download()
        return checkpoint.restore(fresh.local, template)

    carry, progress = restored_from_bucket("a")
    assert progress["chunks_done"] == 1 and float(carry["x"][0]) == 1.0
    checkpoint.save(local, {"x": np.full(big, 2.0, np.float32)}, {"chunks_done": 2})
    blocks = sorted((local / checkpoint.BLOCKS_DIR).iterdir())
    held = blocks[0].read_bytes()
    blocks[0].unlink()  # as if a later save had already removed it before this push read it
    staged.push()
    carry, progress = restored_from_bucket("b")  # still the first checkpoint, whole
    assert progress["chunks_done"] == 1 and float(carry["x"][0]) == 1.0
    blocks[0].write_bytes(held)
    staged.push()
    carry, progress = restored_from_bucket("c")
    assert progress["chunks_done"] == 2 and float(carry["x"][-1]) == 2.0
    names = {p.name for p in (remote / checkpoint.BLOCKS_DIR).iterdir()}
    assert names == {p.name for p in (local / checkpoint.BLOCKS_DIR).iterdir()}
