"""Checkpoints of the whole training carry, written atomically.

A checkpoint is one msgpack file (``flax.serialization``) holding the carry of every seed
(learner, replay buffer, environment states, RNG keys, statistics) plus host-side progress
(chunks done, metric rows so far). It is written to a temporary file in the same directory
and moved into place with ``os.replace``, so a run killed at any moment leaves either the
previous checkpoint or the new one, never a torn file.
"""

from __future__ import annotations

import json
import os
import pathlib
import tempfile
from typing import Any

import jax
import numpy as np
from flax import serialization

from rmjax.errors import UserError

CHECKPOINT_NAME = "checkpoint.msgpack"
_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp creates 0600; results are meant to be shared
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def save(directory: str | os.PathLike, carry: Any, progress: dict) -> None:
    """Write ``carry`` (any pytree of arrays, e.g. MJX data inside) and ``progress``.

    Only the leaves are stored, in ``jax.tree.leaves`` order; the structure comes back from the
    template given to :func:`restore` (the same config builds the same structure).
    """
    leaves = [np.asarray(x) for x in jax.tree.leaves(jax.device_get(carry))]
    state = {"leaves": {str(i): leaf for i, leaf in enumerate(leaves)},
             "num_leaves": len(leaves),
             "progress_json": json.dumps(progress)}
    atomic_write_bytes(pathlib.Path(directory) / CHECKPOINT_NAME,
                       serialization.msgpack_serialize(state))


def exists(directory: str | os.PathLike) -> bool:
    return (pathlib.Path(directory) / CHECKPOINT_NAME).is_file()


def restore(directory: str | os.PathLike, carry_template: Any) -> tuple[Any, dict]:
    """Load a checkpoint into the structure of ``carry_template`` (arrays, or shapes from
    ``jax.eval_shape``); UserError on a mismatch."""
    path = pathlib.Path(directory) / CHECKPOINT_NAME
    try:
        state = serialization.msgpack_restore(path.read_bytes())
    except Exception as exc:  # a torn or foreign file: never silently start over
        raise UserError(f"{path}: not a readable rmjax checkpoint ({exc})") from None
    template, treedef = jax.tree.flatten(carry_template)
    if state.get("num_leaves") != len(template):
        raise UserError(f"{path}: checkpoint holds {state.get('num_leaves')} arrays but this "
                        f"config needs {len(template)}; it was written by another config "
                        f"(delete it to start over)")
    leaves = []
    for i, t in enumerate(template):  # arrays or jax.ShapeDtypeStruct (from jax.eval_shape)
        x = np.asarray(state["leaves"][str(i)])
        if x.shape != tuple(t.shape):
            raise UserError(f"{path}: array {i} has shape {x.shape}, this config needs "
                            f"{tuple(t.shape)} (written by another config?)")
        leaves.append(x.astype(t.dtype))
    return jax.tree.unflatten(treedef, leaves), json.loads(state["progress_json"])
