"""The result store: one directory per run, every file written atomically.

``<run>/config.json``   the full resolved config, library versions, git commit, machine
``<run>/metrics.csv``   long format, one row per seed and evaluation point
``<run>/learner.csv``   the learner's diagnostics, one row per seed and chunk (docs/tracking.md)
``<run>/tb/seed_<s>/``  TensorBoard event files of both (rmjax.store.tracking)
``<run>/summary.json``  final-point statistics over seeds; ``"complete": true`` once done
``<run>/checkpoint.msgpack``  the training carry (see rmjax.store.checkpoint)
``<run>/run.lock``      who trains the run now (:class:`RunLock`; removed when it stops)

The root may be a local directory or an fsspec URL (:mod:`rmjax.storage`). A run in a
remote store trains in a local staging copy (:class:`StagedRun`): downloaded when it starts
or resumes, uploaded after every chunk, so a machine with an empty disk resumes from the
bucket alone. The checkpoint format is :mod:`rmjax.store.checkpoint`; TensorBoard event
files are :mod:`rmjax.store.tracking`. The runner (:mod:`rmjax.train.runner`) writes runs
here; sweeps, the report and ``rmjax.results.load`` read them.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import pathlib
import platform
import socket
import subprocess
import threading
import time
import uuid
from typing import Any, Callable

from rmjax import storage
from rmjax.errors import UserError
from rmjax.store import checkpoint
from rmjax.store.checkpoint import atomic_write_bytes, atomic_write_text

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
        atomic_write_text(storage.path(run_dir) / LEARNER_CSV, learner_csv(rows))


def write_config(run_dir: str | os.PathLike, config, extra: dict | None = None):
    """``config.json``: the run's config (a ``TrainConfig``, any pydantic model), the machine
    and library versions, and ``extra``."""
    record = {"config": config.model_dump(mode="json"), **environment_record(), **(extra or {})}
    atomic_write_text(storage.path(run_dir) / "config.json",
                      json.dumps(record, indent=2, default=str) + "\n")


def write_results(run_dir: str | os.PathLike, rows: list[dict], summary: dict) -> None:
    run_dir = storage.path(run_dir)
    atomic_write_text(run_dir / "metrics.csv", metrics_csv(rows))
    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")


def read_summary(run_dir: str | os.PathLike) -> dict | None:
    path = storage.path(run_dir) / "summary.json"
    try:
        if not path.is_file():
            return None
        return json.loads(path.read_text())
    except (json.JSONDecodeError, FileNotFoundError):
        return None


def is_complete(run_dir: str | os.PathLike) -> bool:
    summary = read_summary(run_dir)
    return bool(summary and summary.get("complete"))


def read_metrics(run_dir: str | os.PathLike):
    import pandas as pd

    path = storage.path(run_dir) / "metrics.csv"
    if storage.is_remote(path):
        return pd.read_csv(io.BytesIO(path.read_bytes()))
    return pd.read_csv(path)


# -- run locks ---------------------------------------------------------------------------------

LOCK_NAME = "run.lock"
HEARTBEAT_S = 30.0  # the holder rewrites its lock this often
STALE_S = 300.0  # a lock not rewritten for this long belongs to a dead holder


class RunLocked(UserError):
    """Another live process trains this run."""


class LockLost(RuntimeError):
    """This process's run lock was taken over while it held it (it stalled past ``stale_s``)."""


def _proc_stat(pid: int) -> list[str] | None:
    """``/proc/<pid>/stat``'s fields after the command name (Linux; None elsewhere)."""
    try:
        return pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def pid_start(pid: int) -> str | None:
    """The process's start time in clock ticks since boot: tells a reused pid apart."""
    fields = _proc_stat(pid)
    return fields[19] if fields else None


def pid_alive(pid: int, start: str | None = None) -> bool:
    """``pid`` runs and, given ``start`` (:func:`pid_start`), is the process that started
    then; a killed process its parent has not reaped yet (a zombie) is dead."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    fields = _proc_stat(pid)
    if fields is None:
        return True
    return fields[0] != "Z" and (start is None or fields[19] == start)


class RunLock:
    """``<run>/run.lock``: at most one process trains a run at a time, across machines.

    Taken by exclusive creation (``O_EXCL`` locally, a conditional PUT on object storage)
    and rewritten every ``heartbeat_s`` by a thread. The file names its holder (host, pid
    and its start time, token, heartbeat time) plus ``info`` (the Ray launcher adds
    ``ray_node_id``). A holder is dead, and its lock taken over, when: it is on this host
    and its process is gone; it is on another host and ``owner_dead(record)`` says so (Ray:
    its node is dead); or its lock went unrenewed for ``stale_s``, judged by its heartbeat
    time or by this waiter's own clock while it waits (no clock agreement needed then). A
    live-looking holder raises :class:`RunLocked` at once, or after ``wait_s`` seconds of
    waiting for it to release or die. ``took_over`` is then the dead holder's record.
    A holder whose lock was taken over (it stalled) notices at its next heartbeat:
    ``lost`` turns true and :meth:`check` raises :class:`LockLost`.
    """

    def __init__(self, run_dir, *, heartbeat_s: float = HEARTBEAT_S, stale_s: float = STALE_S,
                 wait_s: float = 0.0, info: dict | None = None,
                 owner_dead: Callable[[dict], bool] | None = None,
                 poll_s: float | None = None):
        self.run_dir = storage.path(run_dir)
        self.path = self.run_dir / LOCK_NAME
        self.heartbeat_s, self.stale_s, self.wait_s = heartbeat_s, stale_s, wait_s
        self.poll_s = min(heartbeat_s, 1.0) if poll_s is None else poll_s
        self.info, self.owner_dead = dict(info or {}), owner_dead
        self.token = uuid.uuid4().hex
        self.took_over: dict | None = None
        self.lost = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._seen: tuple[bytes, float] | None = None  # (lock seen, since: our monotonic clock)

    def _body(self) -> bytes:
        pid = os.getpid()
        return json.dumps({**self.info, "host": socket.gethostname(), "pid": pid,
                           "pid_start": pid_start(pid), "token": self.token,
                           "heartbeat": time.time()}).encode()

    def _create(self) -> bool:
        if isinstance(self.path, storage.RemotePath):
            return self.path.create_exclusive(self._body())
        self.run_dir.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)
        except FileExistsError:
            return False
        with os.fdopen(fd, "wb") as fh:
            fh.write(self._body())
        return True

    def _read(self) -> tuple[bytes, dict] | None:
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return None
        try:
            return raw, json.loads(raw)
        except ValueError:  # torn by a crash mid-write (local): nobody holds it
            return raw, {}

    def _unchanged_s(self, raw: bytes) -> float:
        """How long this waiter has seen the lock file unchanged (each heartbeat changes it)."""
        now = time.monotonic()
        if self._seen is None or self._seen[0] != raw:
            self._seen = (raw, now)
        return now - self._seen[1]

    def _dead(self, raw: bytes, held: dict) -> bool:
        if self._unchanged_s(raw) > self.stale_s:
            return True
        if time.time() - float(held.get("heartbeat", 0)) > self.stale_s:
            return True
        if held.get("host") == socket.gethostname():
            # Same host: only the process says (even when its Ray node is reported dead, wait
            # for the process to be gone, so that the two never train at once).
            return not pid_alive(int(held["pid"]), held.get("pid_start"))
        return self.owner_dead is not None and bool(self.owner_dead(held))

    def acquire(self) -> "RunLock":
        deadline = time.monotonic() + self.wait_s
        while True:
            try:
                return self._try_acquire()
            except RunLocked:
                if time.monotonic() >= deadline:
                    raise
                time.sleep(min(self.poll_s, max(0.01, deadline - time.monotonic())))

    def _try_acquire(self) -> "RunLock":
        for _ in range(3):
            if self._create():
                self._thread = threading.Thread(target=self._beat, daemon=True,
                                                name="rmjax-run-lock")
                self._thread.start()
                return self
            found = self._read()
            if found is None:
                continue  # released meanwhile
            raw, held = found
            if not self._dead(raw, held):
                since = time.strftime("%Y-%m-%d %H:%M:%S",
                                      time.localtime(float(held.get("heartbeat", 0))))
                raise RunLocked(f"{self.run_dir}: this run is being trained by process "
                                f"{held.get('pid')} on {held.get('host')} (lock {self.path}, "
                                f"last renewed {since}); if that process is gone, delete the "
                                "lock or wait for it to go stale")
            again = self._read()  # remove the dead holder's lock unless it changed meanwhile
            if again is not None and again[0] == raw:
                self.path.unlink(missing_ok=True)
                self.took_over = held or None
        raise RunLocked(f"{self.run_dir}: could not take the run's lock {self.path} (another "
                        "process keeps taking it)")

    def _ours(self) -> bool:
        found = self._read()
        return found is not None and found[1].get("token") == self.token

    def _beat(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            try:
                self._renew()
            except Exception:  # noqa: BLE001 - a missed heartbeat is retried next time
                continue
            if self.lost:
                return

    def _renew(self) -> None:
        """One heartbeat: rewrite the lock if it is still ours, else mark it lost. The check
        comes after the new body is written and synced (``only_if``): a holder stopped (SIGSTOP,
        a VM pause) between check and replace would overwrite a new holder's lock when it
        wakes, and the write and sync were most of that window under load. Not a
        compare-and-swap: see docs/experiments.md."""
        if not atomic_write_bytes(self.path, self._body(), only_if=self._ours):
            self.lost = True  # taken over (we were thought dead): the lock is another's now

    def check(self) -> None:
        """Raise :class:`LockLost` if another process has taken this lock over."""
        if self.lost:
            raise LockLost(f"{self.path}: taken over by another process while this one "
                           f"trained the run (no heartbeat for {self.stale_s:g} s)")

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        with contextlib.suppress(Exception):
            if self._ours():
                self.path.unlink(missing_ok=True)


@contextlib.contextmanager
def run_lock(run_dir, **kwargs):
    """Hold the run's :class:`RunLock` for the body; :class:`RunLocked` if someone else does."""
    lock = RunLock(run_dir, **kwargs).acquire()
    try:
        yield lock
    finally:
        lock.release()


# -- remote runs, trained in a local staging copy ---------------------------------------------

SUMMARY = "summary.json"


def _is_temporary(rel: str) -> bool:
    name = rel.rsplit("/", 1)[-1]
    return name.startswith(".") and name.endswith(".tmp")  # atomic_write_bytes' temporaries


class StagedRun:
    """A remote run directory mirrored in a local one: :meth:`download` once, then
    :meth:`push` after every chunk and at the end.

    A push uploads what changed since the last one, in an order that keeps the remote copy
    resumable at every moment: first the files other than checkpoint manifests and
    ``summary.json`` (the checkpoint's new blocks among them), then each manifest whose blocks
    are all uploaded (a seed worker may be saving meanwhile: a manifest whose blocks are
    already gone waits for the next push), then ``summary.json`` (``"complete": true`` last),
    and only then removes remote files gone locally that no uploaded manifest names.
    """

    def __init__(self, remote: "storage.RemotePath", local: pathlib.Path):
        self.remote, self.local = remote, pathlib.Path(local)
        self.sent: dict[str, tuple[int, int]] = {}  # rel -> (size, mtime_ns) uploaded
        self.present: set[str] = set()  # remote files (as far as this copy knows)
        self.manifest_blocks: dict[str, set[str]] = {}  # remote manifest rel -> its blocks

    def _local_files(self) -> dict[str, tuple[int, int]]:
        out = {}
        for root, _dirs, files in os.walk(self.local):
            for f in files:
                full = pathlib.Path(root) / f
                rel = full.relative_to(self.local).as_posix()
                if _is_temporary(rel):
                    continue
                try:
                    st = full.stat()
                except FileNotFoundError:
                    continue
                out[rel] = (st.st_size, st.st_mtime_ns)
        return out

    def download(self) -> None:
        rels = storage.download(self.remote, self.local,
                                keep=lambda r: r != LOCK_NAME and not _is_temporary(r))
        for rel in rels:
            self.present.add(rel)
            if rel.rsplit("/", 1)[-1] == checkpoint.CHECKPOINT_NAME:
                self.manifest_blocks[rel] = checkpoint.referenced_blocks(
                    (self.local / rel).read_bytes())
        self.sent = {rel: st for rel, st in self._local_files().items() if rel in self.present}

    def _upload(self, rels: list[str], files: dict[str, tuple[int, int]]) -> dict[str, bytes]:
        payload, done = {}, {}
        for rel in rels:
            try:
                payload[(self.remote / rel).path] = (self.local / rel).read_bytes()
            except FileNotFoundError:  # removed since the listing (an old block)
                continue
            done[rel] = payload[(self.remote / rel).path]
        if payload:
            self.remote.fs.pipe(payload)  # each file one PUT (atomic), sent concurrently
        for rel in done:
            self.sent[rel] = files[rel]
            self.present.add(rel)
        return done

    def push(self) -> None:
        files = self._local_files()
        changed = [rel for rel, st in files.items() if self.sent.get(rel) != st]
        is_manifest = [r for r in changed if r.rsplit("/", 1)[-1] == checkpoint.CHECKPOINT_NAME]
        self._upload([r for r in changed if r not in is_manifest and r != SUMMARY], files)
        for rel in is_manifest:
            try:
                data = (self.local / rel).read_bytes()
                blocks = checkpoint.referenced_blocks(data)
            except (FileNotFoundError, ValueError):
                continue
            blocks_dir = posixpath_join(rel.rpartition("/")[0], checkpoint.BLOCKS_DIR)
            if all(posixpath_join(blocks_dir, b) in self.present for b in blocks):
                if self._upload([rel], files):
                    self.manifest_blocks[rel] = blocks
        if SUMMARY in changed:
            self._upload([SUMMARY], files)
        kept = {posixpath_join(posixpath_join(m.rpartition("/")[0], checkpoint.BLOCKS_DIR), b)
                for m, blocks in self.manifest_blocks.items() for b in blocks}
        gone = [r for r in self.present if r not in files and r not in kept]
        if gone:
            self.remote.fs.rm([(self.remote / r).path for r in gone])
            self.present.difference_update(gone)
            for r in gone:
                self.sent.pop(r, None)


def posixpath_join(head: str, tail: str) -> str:
    return f"{head}/{tail}" if head else tail
