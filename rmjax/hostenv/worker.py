"""A host-environment worker process: runs a few environments of a
:class:`~rmjax.hostenv.pool.HostEnvPool` and writes their steps into the pool's shared memory.

Started by the pool as ``python -m rmjax.hostenv.worker SOCKET_FD MEMORY_FD`` with
``RMJAX_HOST_WORKER=1`` (so ``import rmjax`` does not load JAX). The socket carries small
pickled commands; every array goes through the shared memory block (a ``memfd`` mapped by
parent and workers). Commands, each answered ``("ok", payload)`` or ``("error", traceback)``:

- ``("init", spec)``: build the environments ``spec["env_fn"]()`` for the pool rows
  ``spec["rows"]``, reset each with its seed, write the observations; payload: the pid.
- ``("step",)``: step every environment with its row of ``action``; write ``obs`` (the next
  observation; environments are *not* reset here), ``reward``, ``terminated``,
  ``truncated``, ``props``, ``features``, ``events`` (from the labeller).
- ``("reset", [(row, seed), ...])``: reset those environments, write their observations.
- ``("close",)``: close the environments and exit.
"""

from __future__ import annotations

import mmap
import os
import pickle
import sys
import traceback

import numpy as np

from multiprocessing.connection import Connection


def views(buffer, layout: dict) -> dict[str, np.ndarray]:
    """numpy views of the arrays ``layout`` places in ``buffer``
    (``name -> (offset, shape, dtype)``)."""
    return {name: np.ndarray(shape, dtype=np.dtype(dtype), buffer=buffer, offset=offset)
            for name, (offset, shape, dtype) in layout.items()}


class _Envs:
    def __init__(self, spec: dict, arrays: dict[str, np.ndarray]):
        self.rows = list(spec["rows"])
        self.labeller = spec["labeller"]
        self.a = arrays
        self.envs = [spec["env_fn"]() for _ in self.rows]
        self.infos = [None] * len(self.rows)
        for i, seed in enumerate(spec["seeds"]):
            self._reset(i, seed)

    def _reset(self, i: int, seed: int) -> None:
        obs, info = self.envs[i].reset(seed=int(seed))
        self.infos[i] = info
        self.a["obs"][self.rows[i]] = obs

    def reset(self, requests) -> None:
        where = {row: i for i, row in enumerate(self.rows)}
        for row, seed in requests:
            self._reset(where[row], seed)

    def step(self) -> None:
        a = self.a
        for i, row in enumerate(self.rows):
            action = a["action"][row]
            obs, reward, terminated, truncated, info = self.envs[i].step(
                action.item() if action.ndim == 0 else action)
            props, features, events = self.labeller(self.infos[i], action, reward, info)
            self.infos[i] = info
            a["obs"][row] = obs
            a["reward"][row] = reward
            a["terminated"][row] = bool(terminated)
            a["truncated"][row] = bool(truncated)
            a["props"][row] = props
            a["features"][row] = features
            a["events"][row] = events

    def close(self) -> None:
        for env in self.envs:
            close = getattr(env, "close", None)
            if close is not None:
                close()


def main(sock_fd: int, mem_fd: int) -> None:
    # Engines the environments start (ViZDoom's) must not inherit these: a dead worker's
    # socket has to close for the parent to see it.
    os.set_inheritable(sock_fd, False)
    os.set_inheritable(mem_fd, False)
    conn = Connection(sock_fd)
    size = os.fstat(mem_fd).st_size
    buffer = mmap.mmap(mem_fd, size)
    envs = None
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            break
        cmd = msg[0]
        try:
            if cmd == "init":
                spec = pickle.loads(msg[1])
                envs = _Envs(spec, views(buffer, spec["layout"]))
                payload = os.getpid()
            elif cmd == "step":
                envs.step()
                payload = None
            elif cmd == "reset":
                envs.reset(msg[1])
                payload = None
            elif cmd == "close":
                if envs is not None:
                    envs.close()
                conn.send(("ok", None))
                break
            else:
                raise ValueError(f"unknown command {cmd!r}")
        except Exception:  # reported to the parent, which restarts this worker
            conn.send(("error", traceback.format_exc()))
            continue
        conn.send(("ok", payload))
    if envs is not None and cmd != "close":  # the parent went away: stop the engines too
        envs.close()


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]))
