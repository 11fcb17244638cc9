"""The run lock (rmjax.store.RunLock) on a local directory: a live holder is never
taken over; a dead one (process gone, Ray node dead, or no heartbeat for the stale time) is,
and a stalled holder that wakes up learns it lost the lock. (On object storage:
tests/test_s3.py.)"""

from __future__ import annotations

import json
import os
import pathlib
import select
import signal
import socket
import subprocess
import sys
import time

import pytest

from rmjax import store
from rmjax.store import LockLost, RunLock, RunLocked

ROOT = pathlib.Path(__file__).resolve().parents[1]

# A holder in another process: takes the lock, says so, then checks it every 50 ms.
HOLDER = """
import json, socket, sys, time
from rmjax.store import RunLock, LockLost
if sys.argv[3]:
    socket.gethostname = lambda: sys.argv[3]  # as if on another machine
lock = RunLock(sys.argv[1], info=json.loads(sys.argv[2]), heartbeat_s=0.1)
lock.acquire()
print("held", flush=True)
try:
    while True:
        lock.check()
        time.sleep(0.05)
except LockLost:
    print("lost", flush=True)
"""


def _holder(run_dir, host="", **info):
    # RMJAX_HOST_WORKER: `import rmjax` without JAX (the lock needs none; starts in a blink).
    env = {**os.environ, "PYTHONPATH": str(ROOT), "RMJAX_HOST_WORKER": "1"}
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(run_dir), json.dumps(info), host],
                            stdout=subprocess.PIPE, text=True, env=env)
    ready, _, _ = select.select([proc.stdout], [], [], 60)
    if not ready:
        proc.kill()
    assert ready and proc.stdout.readline().strip() == "held"
    return proc


def _read(run_dir):
    return json.loads((run_dir / store.LOCK_NAME).read_text())


def test_acquire_release(tmp_path):
    lock = RunLock(tmp_path, info={"ray_node_id": "n1"}, heartbeat_s=0.05).acquire()
    held = _read(tmp_path)
    assert held["token"] == lock.token and held["ray_node_id"] == "n1"
    assert held["pid"] == os.getpid() and held["pid_start"] == store.pid_start(os.getpid())
    first = held["heartbeat"]
    deadline = time.monotonic() + 10
    while _read(tmp_path)["heartbeat"] == first and time.monotonic() < deadline:
        time.sleep(0.02)
    assert _read(tmp_path)["heartbeat"] > first  # it beats
    lock.check()
    lock.release()
    assert not (tmp_path / store.LOCK_NAME).exists()
    assert lock.took_over is None
    with store.run_lock(tmp_path) as again:  # free again
        assert again.took_over is None
    assert sorted(os.listdir(tmp_path)) == []


def test_live_holder_kept_dead_one_taken_over(tmp_path):
    proc = _holder(tmp_path)
    try:
        waiter = RunLock(tmp_path, stale_s=0.5, heartbeat_s=0.1, wait_s=2.0, poll_s=0.05)
        with pytest.raises(RunLocked, match="being trained by process"):
            waiter.acquire()  # four stale times: it beats, so it is alive
        assert proc.poll() is None
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        waiter = RunLock(tmp_path, stale_s=3600)  # its process is gone: taken at once
        waiter.acquire()
        assert waiter.took_over["pid"] == proc.pid
        assert _read(tmp_path)["token"] == waiter.token
        waiter.release()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=10)


def test_stalled_holder_elsewhere_loses_after_stale_time(tmp_path):
    # A holder "on another host" (no pid check possible): only its heartbeat tells it alive.
    proc = _holder(tmp_path, host="elsewhere")
    try:
        assert _read(tmp_path)["host"] == "elsewhere"
        waiter = RunLock(tmp_path, stale_s=0.6, heartbeat_s=0.1, wait_s=1.5, poll_s=0.05)
        with pytest.raises(RunLocked):
            waiter.acquire()
        proc.send_signal(signal.SIGSTOP)  # alive, but its heartbeat stops
        waiter = RunLock(tmp_path, stale_s=0.6, heartbeat_s=0.1, wait_s=30, poll_s=0.05)
        waiter.acquire()
        assert waiter.took_over["host"] == "elsewhere"
        proc.send_signal(signal.SIGCONT)
        ready, _, _ = select.select([proc.stdout], [], [], 30)
        assert ready and proc.stdout.readline().strip() == "lost"  # its next beat sees it
        assert proc.wait(timeout=10) == 0
        assert _read(tmp_path)["token"] == waiter.token  # and it left the new lock alone
        waiter.release()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)
            proc.kill()
        proc.communicate(timeout=10)


def test_stale_on_the_waiters_clock(tmp_path):
    # A holder elsewhere whose clock runs an hour ahead: its heartbeat time looks fresh, but
    # the lock does not change while this waiter watches it for the stale time.
    ahead = {"token": "t0", "host": "elsewhere", "pid": 1, "heartbeat": time.time() + 3600}
    (tmp_path / store.LOCK_NAME).write_text(json.dumps(ahead))
    with pytest.raises(RunLocked):
        RunLock(tmp_path, stale_s=60).acquire()
    lock = RunLock(tmp_path, stale_s=0.3, wait_s=30, poll_s=0.05).acquire()
    assert lock.took_over["token"] == "t0"
    lock.release()


def test_holder_on_dead_node_taken_over_at_once(tmp_path):
    stale = {"token": "t0", "host": "elsewhere", "pid": 1, "heartbeat": time.time(),
             "ray_node_id": "gone"}
    (tmp_path / store.LOCK_NAME).write_text(json.dumps(stale))
    asked = []

    def dead(holder):
        asked.append(holder["ray_node_id"])
        return holder["ray_node_id"] == "gone"

    lock = RunLock(tmp_path, stale_s=3600, owner_dead=dead).acquire()
    assert asked == ["gone"] and lock.took_over["token"] == "t0"
    lock.release()
    # The same record on a live node is waited for; on this host the process decides, not
    # the node (pid 1 lives).
    (tmp_path / store.LOCK_NAME).write_text(json.dumps({**stale, "ray_node_id": "alive"}))
    with pytest.raises(RunLocked):
        RunLock(tmp_path, stale_s=3600, owner_dead=dead, wait_s=0.3, poll_s=0.05).acquire()
    (tmp_path / store.LOCK_NAME).write_text(json.dumps({**stale, "host": socket.gethostname()}))
    with pytest.raises(RunLocked):
        RunLock(tmp_path, stale_s=3600, owner_dead=dead).acquire()


def test_lost_lock_is_noticed(tmp_path):
    lock = RunLock(tmp_path, heartbeat_s=0.05).acquire()
    other = {**_read(tmp_path), "token": "someone-else"}
    (tmp_path / store.LOCK_NAME).write_text(json.dumps(other))
    deadline = time.monotonic() + 5
    while not lock.lost and time.monotonic() < deadline:
        time.sleep(0.02)
    with pytest.raises(LockLost):
        lock.check()
    lock.release()  # leaves the other holder's lock alone
    assert _read(tmp_path)["token"] == "someone-else"


def test_pid_alive():
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        start = store.pid_start(child.pid)
        assert store.pid_alive(child.pid, start)
        assert not store.pid_alive(child.pid, str(int(start) + 1))  # a reused pid
        child.kill()
        deadline = time.monotonic() + 10  # killed, not yet reaped: a zombie, dead
        while store.pid_alive(child.pid) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not store.pid_alive(child.pid, start)
        assert os.path.exists(f"/proc/{child.pid}")  # still a zombie until we wait for it
    finally:
        child.kill()
        child.wait(timeout=10)
    assert not store.pid_alive(child.pid)


def test_reused_pid_is_a_dead_holder(tmp_path):
    # This process's pid with another start time: the holder that wrote it is gone.
    mine = {"token": "t0", "host": socket.gethostname(), "pid": os.getpid(),
            "pid_start": str(int(store.pid_start(os.getpid())) + 1), "heartbeat": time.time()}
    (tmp_path / store.LOCK_NAME).write_text(json.dumps(mine))
    lock = RunLock(tmp_path, stale_s=3600).acquire()
    assert lock.took_over["token"] == "t0"
    lock.release()


def test_run_finished_meanwhile_is_returned_unchanged(tmp_path):
    # run_to_dir waits for a live holder; the holder finishes the run and dies; the waiter,
    # once it holds the lock, returns the finished run without rewriting any of its files.
    from rmjax.train.runner import run_to_dir
    from rmjax.train.config import resolve_config

    config = resolve_config({"env": "office-t1", "algo": "crm", "steps": 1000, "seeds": 1})
    run_dir = tmp_path / "run"
    proc = _holder(run_dir)
    try:
        summary = {"complete": True, "chunks_done": 4, "num_chunks": 4, "steps": 1000}
        (run_dir / "config.json").write_text(json.dumps({"config": {"steps": 1000}}))
        (run_dir / "metrics.csv").write_text("seed,step,episode_return\n0,1000,0.5\n")
        (run_dir / "summary.json").write_text(json.dumps(summary))
        stamps = {f.name: f.stat().st_mtime_ns for f in run_dir.iterdir()
                  if f.name != store.LOCK_NAME}
        with pytest.raises(RunLocked):  # held, and no wait
            run_to_dir(config, run_dir)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        result = run_to_dir(config, run_dir, lock_wait_s=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=10)
    assert result.summary == summary and result.resumed_from_chunk == 4
    assert result.rows == [{"seed": 0, "step": 1000, "episode_return": 0.5}]
    assert {f.name: f.stat().st_mtime_ns for f in run_dir.iterdir()} == stamps  # no lock left
