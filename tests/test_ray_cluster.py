"""Ray across real nodes: a head and a second node (``ray.cluster_utils.Cluster``, one CPU
each, on this machine) running a sweep through ``rmjax sweep --launcher ray --address``;
the second node removed mid-run (the run is retried on the head and resumes from its
checkpoint), with the results in a local directory and in moto's S3 server; the driver
killed with SIGKILL and started again (the run locks keep each run to one live task)."""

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

from moto_s3 import moto_s3  # noqa: F401
from rmjax import storage
from rmjax import store
from rmjax.train import processes as seed_processes

pytestmark = [pytest.mark.slow,
              pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")]

ROOT = pathlib.Path(__file__).resolve().parents[1]
TIMEOUT_S = 420  # one sweep of the four runs; generous for a loaded 2-core machine

# Four one-seed runs of one compiled function (only the seed differs), ten chunks each, so
# a run is caught between checkpoints; no evaluation episodes (nothing more to compile).
EXP = """
name = "cluster"
[defaults]
seeds = 1
steps = 8_000
eval_points = 10
eval_episodes = 0
stats_window = 10
[[grid]]
env = "office-t1"
algo = "crm"
seed = [0, 1, 2, 3]
[report]
threshold = 0.5
bootstrap_reps = 10
"""
RUNS = [f"office-t1__crm__seed={s}" for s in range(4)]


LOCK = "run.lock"  # <run>/run.lock, held by the task training the run


def _read_lock(run_dir):
    try:
        return json.loads((run_dir / LOCK).read_bytes())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _alive(holder):
    """The lock holder's process runs (a zombie, killed and not yet reaped, does not; nor
    another process with its pid, when the lock gives the start time)."""
    try:
        os.kill(holder["pid"], 0)
    except ProcessLookupError:
        return False
    try:
        stat = pathlib.Path(f"/proc/{holder['pid']}/stat").read_text()
        fields = stat.rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return True
    start = holder.get("pid_start")
    return fields[0] != "Z" and (start is None or fields[19] == start)


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    env.setdefault("RMJAX_CPU_DEVICES", "1")
    return env


@pytest.fixture(scope="module")
def cluster(moto_s3):  # noqa: F811 - started first: the nodes' workers inherit its AWS_*
    # imported here, not at module level: importing ray takes seconds, and collection
    # imports every test module in every xdist worker (these tests are all slow)
    pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    saved = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = _env()["PYTHONPATH"]  # the nodes' workers import this rmjax
    c = Cluster(initialize_head=True,
                head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        yield c
    finally:
        c.shutdown()
        if saved is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = saved


def _second_node(cluster):
    """The cluster's one worker node (added if the last test removed it)."""
    if not cluster.worker_nodes:
        cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    (node,) = cluster.worker_nodes
    return node


def _start_driver(cluster, exp_file, results, log):
    cmd = [sys.executable, "-m", "rmjax", "sweep", str(exp_file), "--results", str(results),
           "--no-progress", "--no-report", "--launcher", "ray", "--address", cluster.address]
    return subprocess.Popen(cmd, env=_env(), cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)


def _finish(proc, log_path, timeout=TIMEOUT_S) -> str:
    try:
        proc.wait(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
    return log_path.read_text()


def _launcher(run_dir):
    try:
        return json.loads((run_dir / "config.json").read_bytes()).get("launcher")
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _in_flight(exp_dir, node_id=None):
    """A run (on ``node_id``, if given) past its first chunk (checkpoint and metrics
    written) and not finished."""
    for name in RUNS:
        run_dir = exp_dir / name
        rec = _launcher(run_dir)
        if rec is None or (node_id is not None and rec.get("ray_node_id") != node_id):
            continue
        summary = store.read_summary(run_dir) or {}
        if seed_processes.has_checkpoint(run_dir) and summary.get("chunks_done", 0) >= 1 \
                and not summary.get("complete"):
            return run_dir
    return None


def _wait_for(predicate, proc, timeout=TIMEOUT_S):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        found = predicate()
        if found is not None:
            return found
        time.sleep(0.01)
    return None


def _stamps(run_dir):
    """What shows a file rewritten: its mtime (local), its content (object storage; every
    rewrite by a retrained run changes the wall times in them)."""
    files = ("config.json", "metrics.csv", "summary.json", "checkpoint.msgpack")
    if storage.is_remote(run_dir):
        return {f: (run_dir / f).read_bytes() for f in files}
    return {f: (run_dir / f).stat().st_mtime_ns for f in files}


def _finished(exp_dir):
    return {name: _stamps(exp_dir / name) for name in RUNS if store.is_complete(exp_dir / name)}


def _metrics(run_dir, wall_time=False):
    df = store.read_metrics(run_dir)
    return df if wall_time else df.drop(columns=["wall_time_s"])


def _assert_same_results(exp_dir, clean_dir):
    for name in RUNS:
        assert store.is_complete(exp_dir / name), name
        assert not (exp_dir / name / LOCK).exists(), name
        pd.testing.assert_frame_equal(_metrics(exp_dir / name), _metrics(clean_dir / name))


@pytest.fixture(scope="module")
def clean(cluster, tmp_path_factory):
    """The sweep run across both nodes without interruption: ``(experiment dir, log)``."""
    _second_node(cluster)
    tmp = tmp_path_factory.mktemp("clean")
    exp_file = tmp / "cluster.toml"
    exp_file.write_text(EXP)
    log_path = tmp / "driver.log"
    with open(log_path, "w") as log:
        out = _finish(_start_driver(cluster, exp_file, tmp / "results", log), log_path)
    return tmp / "results" / "cluster", out


def test_sweep_runs_on_both_nodes(cluster, clean):
    exp_dir, out = clean
    head, worker = cluster.head_node.node_id, _second_node(cluster).node_id
    nodes = {}
    for name in RUNS:
        assert store.is_complete(exp_dir / name), out[-3000:]
        rec = _launcher(exp_dir / name)
        assert rec["name"] == "ray" and rec["address"] == cluster.address
        assert len(rec["ray_node_id"]) == 56 and int(rec["ray_node_id"], 16) >= 0
        assert rec["host"] and "took_over_from" not in rec
        nodes[name] = rec["ray_node_id"]
        assert not (exp_dir / name / LOCK).exists()
    assert set(nodes.values()) == {head, worker}, nodes


@pytest.mark.parametrize("where", ["local", "s3"])
def test_node_lost_mid_run(cluster, clean, tmp_path, moto_s3, where):  # noqa: F811
    worker = _second_node(cluster)
    head = cluster.head_node.node_id
    exp_file = tmp_path / "cluster.toml"
    exp_file.write_text(EXP)
    results = tmp_path / "results" if where == "local" else \
        f"s3://{moto_s3.bucket()}/results"
    exp_dir = storage.path(results) / "cluster"
    log_path = tmp_path / "driver.log"
    with open(log_path, "w") as log:
        proc = _start_driver(cluster, exp_file, results, log)
        try:
            victim = _wait_for(lambda: _in_flight(exp_dir, worker.node_id), proc)
            assert victim is not None, f"no run caught mid-way on the second node:\n" \
                                       f"{log_path.read_text()[-3000:]}"
            finished = _finished(exp_dir)
            cluster.remove_node(worker, allow_graceful=False)  # as a crash: SIGKILL
            # Its rows so far (their wall times too): the resumed run must keep those its
            # checkpoint covers (in a bucket metrics.csv may be one upload ahead of the
            # checkpoint; summary.json never is: it is uploaded after the checkpoint).
            before = _metrics(victim, wall_time=True)
            kept = min(len(before), store.read_summary(victim)["chunks_done"])
        finally:
            out = _finish(proc, log_path)
    assert proc.returncode == 0, out[-3000:]
    assert kept >= 1
    _assert_same_results(exp_dir, clean[0])
    rec = _launcher(victim)
    assert rec["ray_node_id"] == head, rec  # retried on the surviving node
    # The dead task's lock was taken over (absent when its worker had time to give it back).
    assert rec.get("took_over_from", {"ray_node_id": worker.node_id})["ray_node_id"] == \
        worker.node_id, rec
    after = _metrics(victim, wall_time=True)
    assert len(after) > len(before)
    # Resumed from the checkpoint: the first attempt's rows, wall times included, are kept
    # (a run started over would have measured other wall times).
    pd.testing.assert_frame_equal(after.iloc[:kept], before.iloc[:kept])
    for name, stamps in finished.items():  # nothing finished was redone
        assert _stamps(exp_dir / name) == stamps, name


def test_driver_killed_and_run_again(cluster, clean, tmp_path):
    _second_node(cluster)
    exp_file = tmp_path / "cluster.toml"
    exp_file.write_text(EXP)
    results = tmp_path / "results"
    exp_dir = results / "cluster"
    log_path = tmp_path / "driver.log"
    with open(log_path, "w") as log:
        proc = _start_driver(cluster, exp_file, results, log)
        try:
            caught = _wait_for(lambda: _in_flight(exp_dir), proc)
            assert caught is not None, log_path.read_text()[-3000:]
            # The locks of the runs in flight as it dies (their tasks die soon after).
            holders = {n: _read_lock(exp_dir / n) for n in RUNS}
            holders = {n: h for n, h in holders.items() if h is not None}
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
        finally:
            _finish(proc, log_path, timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert holders, f"{caught.name} was in flight but held no lock"
    finished = _finished(exp_dir)

    stolen = []
    log2_path = tmp_path / "driver2.log"
    with open(log2_path, "w") as log:
        again = _start_driver(cluster, exp_file, results, log)
        try:
            deadline = time.monotonic() + TIMEOUT_S
            while again.poll() is None and time.monotonic() < deadline:
                for name, old in holders.items():
                    now = _read_lock(exp_dir / name)
                    # Taken by another task while the old holder still lives: trained twice.
                    if now is not None and now["token"] != old["token"] \
                            and _alive(old):
                        stolen.append((name, old, now))
                time.sleep(0.02)
        finally:
            out = _finish(again, log2_path)
    assert again.returncode == 0, out[-3000:]
    assert not stolen, stolen
    _assert_same_results(exp_dir, clean[0])
    for name, stamps in finished.items():
        assert _stamps(exp_dir / name) == stamps, name
        assert f"{name}: already complete, skipped" in out
    for name, old in holders.items():
        assert not _alive(old)
        took = _launcher(exp_dir / name).get("took_over_from")
        assert took is None or took["pid"] == old["pid"], (name, took, old)
    assert "resumed" in out
