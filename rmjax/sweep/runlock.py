"""A lease lock on one run directory, so that no run trains twice at the same time.

The Ray launcher's task takes ``<run>/run.lock`` before it trains a run and gives it back
when it ends. The lock is a JSON file created with ``O_EXCL`` (atomic on a local disk and on
NFSv3+), naming its holder (token, host, pid, Ray node) and a heartbeat counter that a thread
of the holder rewrites every ``beat_s`` seconds. A waiting task takes the lock over only when
its holder is known dead: the holder's process is gone (same host), the caller's
``owner_dead`` says so (another host; the launcher asks Ray whether the holder's node is
alive), or the heartbeat has not changed for ``ttl_s`` seconds on the waiter's own clock
(no clock agreement across machines needed). A live holder is never taken over.

The holder checks at each heartbeat that the file is still its own; one that finds it taken
(it stalled for longer than ``ttl_s``) marks itself ``lost`` and the launcher stops it at its
next chunk.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import socket
import threading
import time
import uuid
from typing import Callable

LOCK_FILE = "run.lock"
DEFAULT_TTL_S = 60.0
DEFAULT_BEAT_S = 5.0


class LockLost(RuntimeError):
    """The run's lock was taken over while this process held it (it stalled past the TTL)."""


def _stat(pid: int) -> list[str] | None:
    """``/proc/<pid>/stat``'s fields after the command name (Linux; None elsewhere)."""
    try:
        return pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def _start_time(pid: int) -> str | None:
    """The process's start time in clock ticks since boot, which tells a pid's reuse."""
    fields = _stat(pid)
    return fields[19] if fields else None


def process_alive(pid: int, start: str | None = None) -> bool:
    """``pid`` runs and is the process that started at ``start`` (a zombie, killed but not
    yet reaped, is dead)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    fields = _stat(pid)
    if fields is None:
        return True
    return fields[0] != "Z" and (start is None or fields[19] == start)


def read(path: str | os.PathLike) -> dict | None:
    """The lock's content (None: no lock, or a file being written that is not JSON yet)."""
    try:
        return json.loads(pathlib.Path(path).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _write_atomic(path: pathlib.Path, record: dict) -> None:
    tmp = path.with_name(f"{path.name}.{record['token']}.tmp")
    tmp.write_text(json.dumps(record))
    os.replace(tmp, path)


class RunLock:
    """``with RunLock(run_dir, info={...}):`` holds ``run_dir/run.lock`` for the block."""

    def __init__(self, run_dir: str | os.PathLike, *, info: dict | None = None,
                 ttl_s: float = DEFAULT_TTL_S, beat_s: float = DEFAULT_BEAT_S,
                 owner_dead: Callable[[dict], bool] | None = None, poll_s: float = 0.5,
                 on_wait: Callable[[dict], None] | None = None):
        self.path = pathlib.Path(run_dir) / LOCK_FILE
        self.ttl_s, self.beat_s, self.poll_s = ttl_s, beat_s, poll_s
        self.owner_dead, self.on_wait = owner_dead, on_wait
        pid = os.getpid()
        self.record = {"token": uuid.uuid4().hex, "host": socket.gethostname(), "pid": pid,
                       "pid_start": _start_time(pid), "taken_at": time.time(), "beat": 0,
                       **(info or {})}
        self.lost = False
        self.took_over: dict | None = None  # the dead holder's record, when there was one
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- taking ---------------------------------------------------------------------------
    def _try_create(self) -> bool:
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(self.record))
        return True

    def _holder_dead(self, holder: dict, unchanged_s: float) -> bool:
        if unchanged_s >= self.ttl_s:  # no heartbeat for a whole TTL: dead or stalled
            return True
        if holder.get("host") == self.record["host"] and isinstance(holder.get("pid"), int):
            # Same host: the process itself says (even when its Ray node is already reported
            # dead, wait until the process is gone, so that the two never overlap).
            return not process_alive(holder["pid"], holder.get("pid_start"))
        return self.owner_dead is not None and bool(self.owner_dead(holder))

    def _remove_dead(self, holder: dict) -> None:
        """Move the dead holder's file aside, then delete it; if what was moved is not that
        holder's (it was taken over meanwhile by another waiter), put it back."""
        aside = self.path.with_name(f"{LOCK_FILE}.{self.record['token']}.dead")
        try:
            os.rename(self.path, aside)
        except FileNotFoundError:
            return
        moved = read(aside)
        if moved is not None and moved.get("token") != holder.get("token"):
            with contextlib.suppress(FileExistsError):
                os.link(aside, self.path)
        aside.unlink(missing_ok=True)

    def acquire(self, timeout_s: float | None = None) -> None:
        """Wait until the lock is free or its holder dead, then take it (TimeoutError after
        ``timeout_s``)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        seen, seen_since, told = None, time.monotonic(), False
        while not self._try_create():
            holder = read(self.path)
            now = time.monotonic()
            key = None if holder is None else (holder.get("token"), holder.get("beat"))
            if key != seen:
                seen, seen_since = key, now
            if holder is not None:
                if self._holder_dead(holder, now - seen_since):
                    self._remove_dead(holder)
                    self.took_over = holder
                    continue
                if not told and self.on_wait is not None:
                    self.on_wait(holder)
                    told = True
            elif now - seen_since >= self.ttl_s:  # unreadable for a whole TTL: a torn write
                self._remove_dead({"token": None})
                continue
            if deadline is not None and now >= deadline:
                raise TimeoutError(f"{self.path}: held by {holder}")
            time.sleep(self.poll_s)
        self._thread = threading.Thread(target=self._beat, name="rmjax-run-lock", daemon=True)
        self._thread.start()

    # -- holding --------------------------------------------------------------------------
    def _beat(self) -> None:
        while not self._stop.wait(self.beat_s):
            current = read(self.path)
            if current is None or current.get("token") != self.record["token"]:
                if current is not None or not self.path.exists():
                    self.lost = True
                    return
                continue  # mid-rewrite by us cannot happen; a torn read: try again
            self.record["beat"] += 1
            _write_atomic(self.path, self.record)

    def check(self) -> None:
        if self.lost:
            raise LockLost(f"{self.path}: taken over by another task while this one ran")

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        current = read(self.path)
        if current is not None and current.get("token") == self.record["token"]:
            self.path.unlink(missing_ok=True)

    def __enter__(self) -> "RunLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
