"""A vectorised pool of host environments stepped in parallel worker processes.

:class:`HostEnvPool` runs ``num_envs`` Gymnasium-style environments over ``num_workers``
processes (:mod:`rmjax.hostenv.worker`), each with a *labeller* ``labeller(info_before,
action, reward, info_after) -> (props, features, events)``. Parent and workers share one
memory block of every array, one row per environment; a step is a one-word command per worker
over a socket. The pool never resets an environment on its own (the caller's reward machine
may end an episode too); every episode has its own seed (:func:`episode_seed`). A worker that
dies, raises or hangs is restarted and its episodes are dropped; repeated failures raise
:class:`HostEnvError`. The data path, the seeding and the failure rules: docs/host_envs.md,
"The pool" and "Module notes: pool".
"""

from __future__ import annotations

import dataclasses
import math
import mmap
import os
import pathlib
import pickle
import signal
import socket
import subprocess
import sys
import time
from multiprocessing.connection import Connection, wait
from typing import Any, Callable, NamedTuple

import numpy as np

from rmjax.hostenv.worker import views


class HostEnvError(RuntimeError):
    """A host environment keeps failing (the message carries the worker's last traceback)."""


class StepResult(NamedTuple):
    """One pool step, one row per environment (copies: the pool's memory is reused)."""

    obs: np.ndarray  # [N, *obs_shape]: the next observation (before any reset)
    reward: np.ndarray  # f32[N]: the environment's own reward
    terminated: np.ndarray  # bool[N]
    truncated: np.ndarray  # bool[N]
    props: np.ndarray  # bool[N, P]
    features: np.ndarray  # f32[N, F]
    events: np.ndarray  # f32[N, E]
    dropped: np.ndarray  # bool[N]: the worker failed; the row's obs starts a new episode


def episode_seed(seed: int, row: int, episode: int) -> int:
    """The seed of episode ``episode`` of environment ``row`` in a pool seeded ``seed``."""
    state = np.random.SeedSequence([int(seed), int(row), int(episode)]).generate_state(1)
    return int(state[0] & 0x7FFFFFFF)


@dataclasses.dataclass
class _Worker:
    index: int
    rows: list[int]
    proc: subprocess.Popen | None = None
    conn: Connection | None = None
    consecutive_failures: int = 0


def _layout(num_envs: int, fields: dict[str, tuple[tuple[int, ...], Any]]):
    layout, offset = {}, 0
    for name, (shape, dtype) in fields.items():
        dtype = np.dtype(dtype)
        offset = -(-offset // 64) * 64  # 64-byte aligned arrays
        full = (num_envs,) + tuple(shape)
        layout[name] = (offset, full, dtype.str)
        offset += int(math.prod(full)) * dtype.itemsize
    return layout, max(offset, 1)


class HostEnvPool:
    """``num_envs`` host environments in ``num_workers`` processes; see the module doc."""

    def __init__(self, env_fn: Callable[[], Any], labeller, num_envs: int, *,
                 obs_shape: tuple[int, ...], obs_dtype=np.uint8,
                 action_shape: tuple[int, ...] = (), action_dtype=np.int32,
                 num_workers: int | None = None, seed: int = 0,
                 episode_counts: list[int] | None = None,
                 step_timeout_s: float = 60.0, start_timeout_s: float = 120.0,
                 max_consecutive_failures: int = 3):
        self._closed, self._workers = True, []
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        num_workers = min(num_envs, num_workers or os.cpu_count() or 1)
        self.num_envs, self.num_workers, self.seed = num_envs, num_workers, int(seed)
        self.step_timeout_s, self.start_timeout_s = step_timeout_s, start_timeout_s
        self.max_consecutive_failures = max_consecutive_failures
        self._env_fn, self._labeller = env_fn, labeller
        P, F, E = (len(labeller.prop_names), len(labeller.feature_names),
                   len(labeller.event_names))
        self.layout, size = _layout(num_envs, {
            "obs": (tuple(obs_shape), obs_dtype), "action": (tuple(action_shape), action_dtype),
            "reward": ((), np.float32), "terminated": ((), np.bool_),
            "truncated": ((), np.bool_), "props": ((P,), np.bool_),
            "features": ((F,), np.float32), "events": ((E,), np.float32)})
        self._mem_fd = os.memfd_create("rmjax-host-pool")
        os.ftruncate(self._mem_fd, size)
        self._mem = mmap.mmap(self._mem_fd, size)
        self._arrays = views(self._mem, self.layout)
        # Episode counters per environment: the episode now running (its seed's index).
        self.episodes = list(episode_counts) if episode_counts is not None else [0] * num_envs
        if len(self.episodes) != num_envs:
            raise ValueError(f"episode_counts has {len(self.episodes)} entries, expected "
                             f"{num_envs}")
        self.restarts = 0
        self.dropped_episodes = 0
        self.failures: list[dict] = []
        bounds = np.linspace(0, num_envs, num_workers + 1).round().astype(int)
        self._workers = [_Worker(w, list(range(bounds[w], bounds[w + 1])))
                         for w in range(num_workers)]
        self._closed = False  # a good step resets a worker's failure count, a restart not
        try:
            for w in self._workers:
                self._launch(w)
            status = self._gather(self._workers, self.start_timeout_s)
            for w in self._workers:
                if status[w.index][0] != "ok":
                    self._fail(w, *status[w.index], during="start")
        except BaseException:
            self.close()
            raise

    # -- properties ------------------------------------------------------------------------
    @property
    def pids(self) -> list[int]:
        """The worker processes' ids (worker order)."""
        return [w.proc.pid for w in self._workers]

    def rows_of(self, worker: int) -> list[int]:
        return list(self._workers[worker].rows)

    @property
    def obs(self) -> np.ndarray:
        """A copy of the observation rows (after the last step or reset)."""
        return self._arrays["obs"].copy()

    def counters(self) -> dict:
        return {"worker_restarts": self.restarts, "dropped_episodes": self.dropped_episodes}

    # -- stepping --------------------------------------------------------------------------
    def step(self, actions) -> StepResult:
        """Step every environment with its action (no resets: see :meth:`reset`)."""
        a = self._arrays
        a["action"][...] = np.asarray(actions).reshape(a["action"].shape)
        sent = [w for w in self._workers if self._send(w, ("step",))]
        status = {w.index: ("dead", None) for w in self._workers}
        status.update(self._gather(sent, self.step_timeout_s))
        dropped = np.zeros(self.num_envs, bool)
        failed = []
        for w in self._workers:
            if status[w.index][0] == "ok":
                w.consecutive_failures = 0
            else:
                failed.append(w)
        # Copy the good rows before a restarted worker writes its first observations.
        out = StepResult(a["obs"].copy(), a["reward"].copy(), a["terminated"].copy(),
                         a["truncated"].copy(), a["props"].copy(), a["features"].copy(),
                         a["events"].copy(), dropped)
        for w in failed:
            self.dropped_episodes += len(w.rows)
            self._fail(w, *status[w.index], during="step")
            rows = w.rows
            dropped[rows] = True
            out.obs[rows] = a["obs"][rows]
            for arr in (out.reward, out.terminated, out.truncated, out.props, out.features,
                        out.events):
                arr[rows] = 0
        return out

    def reset(self, mask) -> np.ndarray:
        """Start the next episode of every environment where ``mask`` (bool[N]); returns the
        observations of all rows (the others unchanged)."""
        mask = np.asarray(mask, bool)
        requests: dict[int, list] = {}
        for w in self._workers:
            for row in w.rows:
                if mask[row]:
                    self.episodes[row] += 1
                    seed = episode_seed(self.seed, row, self.episodes[row])
                    requests.setdefault(w.index, []).append((row, seed))
        busy = [w for w in self._workers if w.index in requests]
        sent = [w for w in busy if self._send(w, ("reset", requests[w.index]))]
        status = {w.index: ("dead", None) for w in busy}
        status.update(self._gather(sent, self.step_timeout_s))
        for w in busy:
            if status[w.index][0] != "ok":  # the restart resets every row of the worker
                self._fail(w, *status[w.index], during="reset")
        return self._arrays["obs"].copy()

    @staticmethod
    def _send(w: _Worker, msg) -> bool:
        """Send ``msg`` to worker ``w``; False when its socket is closed (it died)."""
        try:
            w.conn.send(msg)
            return True
        except OSError:
            return False

    # -- workers ---------------------------------------------------------------------------
    def _launch(self, w: _Worker) -> None:
        """Start worker ``w`` and send it its environments (each row's current episode)."""
        parent, child = socket.socketpair()
        import rmjax

        env = dict(os.environ, RMJAX_HOST_WORKER="1")
        src = str(pathlib.Path(rmjax.__file__).resolve().parents[1])
        env["PYTHONPATH"] = os.pathsep.join(p for p in (src, env.get("PYTHONPATH")) if p)
        w.proc = subprocess.Popen(
            [sys.executable, "-m", "rmjax.hostenv.worker", str(child.fileno()),
             str(self._mem_fd)], pass_fds=(child.fileno(), self._mem_fd), env=env,
            stdin=subprocess.DEVNULL, start_new_session=True)  # its own process group
        child.close()
        w.conn = Connection(parent.detach())
        spec = {"env_fn": self._env_fn, "labeller": self._labeller, "rows": w.rows,
                "layout": self.layout,
                "seeds": [episode_seed(self.seed, r, self.episodes[r]) for r in w.rows]}
        self._send(w, ("init", pickle.dumps(spec)))  # a dead child shows in _gather

    def _gather(self, workers: list[_Worker], timeout: float) -> dict[int, tuple[str, Any]]:
        """Each worker's answer: ``("ok", payload)``, ``("error", traceback)``, ``("dead",
        None)`` or ``("hung", None)`` (no answer within ``timeout`` seconds)."""
        status: dict[int, tuple[str, Any]] = {}
        by_conn = {w.conn: w for w in workers}
        deadline = time.monotonic() + timeout
        while by_conn:
            remaining = deadline - time.monotonic()
            ready = wait(list(by_conn), timeout=max(0.0, remaining)) if remaining > 0 else []
            if not ready:
                for w in by_conn.values():
                    status[w.index] = ("hung", None)
                break
            for conn in ready:
                w = by_conn.pop(conn)
                try:
                    status[w.index] = conn.recv()
                except (EOFError, OSError):
                    status[w.index] = ("dead", None)
        return status

    def _fail(self, w: _Worker, kind: str, detail, during: str) -> None:
        """Record the failure of worker ``w``, kill it and start a fresh one (new episodes
        for its rows), or raise after too many failures in a row."""
        code = self._kill(w)
        w.consecutive_failures += 1
        reason = {"dead": f"exited (status {code})", "hung": "did not answer in time",
                  "error": "raised"}.get(kind, kind)
        self.failures.append({"worker": w.index, "during": during, "reason": kind,
                              "detail": detail, "time": time.time()})
        if w.consecutive_failures > self.max_consecutive_failures:
            self.close()
            tail = f":\n{detail}" if detail else ""
            raise HostEnvError(f"host environment worker {w.index} {reason} during {during} "
                               f"{w.consecutive_failures} times in a row; giving up{tail}")
        for row in w.rows:
            self.episodes[row] += 1
        self.restarts += 1
        self._launch(w)
        status = self._gather([w], self.start_timeout_s)[w.index]
        if status[0] != "ok":
            self._fail(w, *status, during="restart")

    def _kill(self, w: _Worker) -> int | None:
        if w.conn is not None:
            w.conn.close()
            w.conn = None
        if w.proc is None:
            return None
        try:  # the worker and what it started (a ViZDoom engine runs as a child process)
            os.killpg(w.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        try:
            return w.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            return None

    def close(self) -> None:
        """Stop the workers (politely, then by force) and free the shared memory."""
        if self._closed:
            return
        self._closed = True
        live = [w for w in self._workers if w.conn is not None]
        live = [w for w in live if self._send(w, ("close",))]
        self._gather(live, 5.0)
        for w in self._workers:
            self._kill(w)
        self._arrays = {}
        try:
            self._mem.close()
        except BufferError:  # a view still alive somewhere: the mapping goes with it
            pass
        os.close(self._mem_fd)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
