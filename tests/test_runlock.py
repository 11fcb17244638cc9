"""The run lock: a live holder is never taken over; a dead one (process gone, node dead, or
no heartbeat for the TTL) is, and a stalled holder that wakes up learns it lost the lock."""

from __future__ import annotations

import json
import os
import pathlib
import select
import signal
import subprocess
import sys
import time

import pytest

from rmjax.sweep import runlock
from rmjax.sweep.runlock import LockLost, RunLock

ROOT = pathlib.Path(__file__).resolve().parents[1]

# A holder in another process: takes the lock, says so, then checks it every 50 ms.
HOLDER = """
import json, sys, time
from rmjax.sweep.runlock import RunLock, LockLost
lock = RunLock(sys.argv[1], info=json.loads(sys.argv[2]), beat_s=0.1)
lock.acquire()
print("held", flush=True)
try:
    while True:
        lock.check()
        time.sleep(0.05)
except LockLost:
    print("lost", flush=True)
"""


def _holder(run_dir, **info):
    # RMJAX_HOST_WORKER: `import rmjax` without JAX (the lock needs none; starts in a blink).
    env = {**os.environ, "PYTHONPATH": str(ROOT), "RMJAX_HOST_WORKER": "1"}
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(run_dir), json.dumps(info)],
                            stdout=subprocess.PIPE, text=True, env=env)
    ready, _, _ = select.select([proc.stdout], [], [], 60)
    if not ready:
        proc.kill()
    assert ready and proc.stdout.readline().strip() == "held"
    return proc


def test_acquire_release(tmp_path):
    with RunLock(tmp_path, info={"ray_node_id": "n1"}, beat_s=0.05) as lock:
        held = runlock.read(tmp_path / runlock.LOCK_FILE)
        assert held["token"] == lock.record["token"] and held["ray_node_id"] == "n1"
        assert held["pid"] == os.getpid()
        time.sleep(0.3)
        assert runlock.read(tmp_path / runlock.LOCK_FILE)["beat"] >= 2  # it beats
        lock.check()
    assert not (tmp_path / runlock.LOCK_FILE).exists()
    assert lock.took_over is None
    with RunLock(tmp_path) as again:  # free again
        assert again.took_over is None
    assert sorted(os.listdir(tmp_path)) == []


def test_live_holder_kept_dead_one_taken_over(tmp_path):
    proc = _holder(tmp_path)
    try:
        waiter = RunLock(tmp_path, ttl_s=0.5, beat_s=0.1, poll_s=0.05)
        with pytest.raises(TimeoutError, match="held by"):
            waiter.acquire(timeout_s=2.0)  # four TTLs: it beats, so it is alive
        assert proc.poll() is None
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        waiter = RunLock(tmp_path, ttl_s=60, poll_s=0.05)  # its process is gone: no TTL wait
        waiter.acquire(timeout_s=10)
        assert waiter.took_over["pid"] == proc.pid
        assert runlock.read(tmp_path / runlock.LOCK_FILE)["token"] == waiter.record["token"]
        waiter.release()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=10)


def test_stalled_holder_elsewhere_loses_after_ttl(tmp_path):
    # A holder "on another host" (no pid check possible): only its heartbeat tells it alive.
    proc = _holder(tmp_path, host="elsewhere")
    try:
        waiter = RunLock(tmp_path, ttl_s=0.6, beat_s=0.1, poll_s=0.05)
        with pytest.raises(TimeoutError):
            waiter.acquire(timeout_s=1.5)
        proc.send_signal(signal.SIGSTOP)  # alive, but its heartbeat stops
        waiter.acquire(timeout_s=10)
        assert waiter.took_over["host"] == "elsewhere"
        proc.send_signal(signal.SIGCONT)
        ready, _, _ = select.select([proc.stdout], [], [], 30)
        assert ready and proc.stdout.readline().strip() == "lost"  # its next beat sees it
        assert proc.wait(timeout=10) == 0
        assert runlock.read(tmp_path / runlock.LOCK_FILE)["token"] == waiter.record["token"]
        waiter.release()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)
            proc.kill()
        proc.communicate(timeout=10)


def test_holder_on_dead_node_taken_over_at_once(tmp_path):
    stale = {"token": "t0", "host": "elsewhere", "pid": 1, "beat": 3, "ray_node_id": "gone"}
    (tmp_path / runlock.LOCK_FILE).write_text(json.dumps(stale))
    asked = []

    def dead(holder):
        asked.append(holder["ray_node_id"])
        return holder["ray_node_id"] == "gone"

    lock = RunLock(tmp_path, ttl_s=3600, owner_dead=dead, poll_s=0.05)
    lock.acquire(timeout_s=5)
    assert asked == ["gone"] and lock.took_over["token"] == "t0"
    lock.release()
    # The same record on a live node is waited for.
    (tmp_path / runlock.LOCK_FILE).write_text(json.dumps({**stale, "ray_node_id": "alive"}))
    with pytest.raises(TimeoutError):
        RunLock(tmp_path, ttl_s=3600, owner_dead=dead, poll_s=0.05).acquire(timeout_s=0.3)


def test_lost_lock_is_noticed(tmp_path):
    lock = RunLock(tmp_path, beat_s=0.05)
    lock.acquire()
    other = {**lock.record, "token": "someone-else"}
    (tmp_path / runlock.LOCK_FILE).write_text(json.dumps(other))
    deadline = time.monotonic() + 5
    while not lock.lost and time.monotonic() < deadline:
        time.sleep(0.02)
    with pytest.raises(LockLost):
        lock.check()
    lock.release()  # leaves the other holder's lock alone
    assert runlock.read(tmp_path / runlock.LOCK_FILE)["token"] == "someone-else"


def test_process_alive():
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        start = runlock._start_time(child.pid)
        assert runlock.process_alive(child.pid, start)
        assert not runlock.process_alive(child.pid, str(int(start) + 1))  # a reused pid
        child.kill()
        deadline = time.monotonic() + 10  # killed, not yet reaped: a zombie, dead
        while runlock.process_alive(child.pid) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not runlock.process_alive(child.pid, start)
        assert os.path.exists(f"/proc/{child.pid}")  # still a zombie until we wait for it
    finally:
        child.kill()
        child.wait(timeout=10)
    assert not runlock.process_alive(child.pid)
