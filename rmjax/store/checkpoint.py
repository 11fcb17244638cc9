"""Checkpoints of the whole training carry, written atomically and incrementally.

A checkpoint (:func:`save`, :func:`restore`) holds the leaves of every seed's carry (learner,
replay, environment states, keys, statistics) plus host-side progress; the structure comes
back from the template given to :func:`restore`. ``checkpoint.msgpack`` is the manifest
(progress, small leaves inline); large leaves (the replay's arrays) are stored as
content-named blocks under ``checkpoint.blocks/``, so a save writes only the blocks that
changed. New blocks are written first, then the manifest is replaced; a kill at any moment
leaves the previous checkpoint or the new one, and a full disk raises
:class:`CheckpointWriteError`. Also the atomic file writes the store uses
(:func:`atomic_write_bytes`, :func:`atomic_write_text`). The layout and why blocks:
docs/architecture.md, "Module notes: checkpoint".
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import pathlib
import tempfile
from typing import Any, Callable

import jax
import numpy as np
from flax import serialization

from rmjax import storage
from rmjax.errors import UserError

CHECKPOINT_NAME = "checkpoint.msgpack"
BLOCKS_DIR = "checkpoint.blocks"
BLOCK_BYTES = 1 << 20  # leaves of at least this size are stored in blocks of this size
FORMAT = 2
_UMASK = os.umask(0)
os.umask(_UMASK)
_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


class CheckpointWriteError(UserError):
    """The disk is full (or over quota); what was on disk before the write is intact."""


def _no_space(path: pathlib.Path, exc: OSError) -> CheckpointWriteError:
    return CheckpointWriteError(
        f"{path}: no space left on the device ({exc.strerror}); the previous checkpoint and "
        "results are intact: free some space and rerun the same command to resume")


def atomic_write_bytes(path: str | os.PathLike, data: bytes | memoryview, *,
                       sync_dir: bool = False,
                       only_if: Callable[[], bool] | None = None) -> bool:
    """Write ``data`` to ``path`` via a temporary file and ``os.replace`` (never torn); a
    remote ``path`` (:mod:`rmjax.storage`) is one PUT of the whole object. With ``only_if``,
    the replace happens only if it returns true, asked after the data is written and synced
    so that little time separates the check from the replace; returns whether it wrote."""
    if storage.is_remote(path):
        if only_if is not None and not only_if():
            return False
        storage.path(path).write_bytes(data)
        return True
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp creates 0600; results are meant to be shared
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        if only_if is not None and not only_if():
            os.unlink(tmp)
            return False
        os.replace(tmp, path)
        if sync_dir:
            _fsync_dir(path.parent)
        return True
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.errno in _NO_SPACE:
            raise _no_space(path, exc) from None
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def _fsync_dir(directory: pathlib.Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _block_name(block: memoryview) -> str:
    return hashlib.blake2b(block, digest_size=20).hexdigest()


def _store_blocks(blocks_dir: pathlib.Path, leaf: np.ndarray, written: set[str]) -> dict:
    """Write the blocks of ``leaf`` not yet on disk; return its manifest entry."""
    flat = memoryview(np.ascontiguousarray(leaf).reshape(-1).view(np.uint8))
    names = []
    for start in range(0, len(flat), BLOCK_BYTES):
        block = flat[start:start + BLOCK_BYTES]
        name = _block_name(block)
        if name not in written and not (blocks_dir / name).is_file():
            atomic_write_bytes(blocks_dir / name, block)
        written.add(name)
        names.append(name)
    return {"dtype": leaf.dtype.str, "shape": list(leaf.shape), "blocks": names}


def save(directory: str | os.PathLike, carry: Any, progress: dict) -> None:
    """Write ``carry`` (any pytree of arrays, e.g. MJX data inside) and ``progress``."""
    directory = pathlib.Path(directory)
    blocks_dir = directory / BLOCKS_DIR
    leaves = [np.asarray(x) for x in jax.tree.leaves(jax.device_get(carry))]
    inline, blocked, referenced = {}, {}, set()
    for i, leaf in enumerate(leaves):
        if leaf.nbytes >= BLOCK_BYTES:
            blocks_dir.mkdir(parents=True, exist_ok=True)
            blocked[str(i)] = _store_blocks(blocks_dir, leaf, referenced)
        else:
            inline[str(i)] = leaf
    if blocked:
        _fsync_dir(blocks_dir)  # the blocks' names are durable before the manifest names them
    state = {"format": FORMAT, "leaves": inline, "blocked_json": json.dumps(blocked),
             "num_leaves": len(leaves), "progress_json": json.dumps(progress)}
    atomic_write_bytes(directory / CHECKPOINT_NAME, serialization.msgpack_serialize(state),
                       sync_dir=True)
    _remove_unreferenced(blocks_dir, referenced)


def _remove_unreferenced(blocks_dir: pathlib.Path, referenced: set[str]) -> None:
    """Delete blocks (and temporary files of killed saves) the current manifest does not use."""
    if not blocks_dir.is_dir():
        return
    for entry in os.scandir(blocks_dir):
        if entry.name not in referenced:
            try:
                os.unlink(entry.path)
            except FileNotFoundError:
                pass


def exists(directory: str | os.PathLike) -> bool:
    return (storage.path(directory) / CHECKPOINT_NAME).is_file()


def referenced_blocks(manifest: bytes) -> set[str]:
    """The block names a checkpoint manifest (``checkpoint.msgpack``'s bytes) refers to."""
    state = serialization.msgpack_restore(manifest)
    blocked = json.loads(state.get("blocked_json", "{}"))
    return {name for entry in blocked.values() for name in entry["blocks"]}


def _load_blocked(path: pathlib.Path, blocks_dir: pathlib.Path, entry: dict) -> np.ndarray:
    dtype = np.dtype(entry["dtype"])
    out = np.empty(int(np.prod(entry["shape"], dtype=np.int64)) * dtype.itemsize, np.uint8)
    pos = 0
    for name in entry["blocks"]:
        try:
            data = (blocks_dir / name).read_bytes()
        except FileNotFoundError:
            raise UserError(f"{path}: block {name} of the checkpoint is missing from "
                            f"{blocks_dir}; the checkpoint is damaged (delete the run "
                            "directory to start over)") from None
        out[pos:pos + len(data)] = np.frombuffer(data, np.uint8)
        pos += len(data)
    if pos != out.size:
        raise UserError(f"{path}: blocks hold {pos} bytes, the array needs {out.size}; the "
                        "checkpoint is damaged (delete the run directory to start over)")
    return out.view(dtype).reshape(entry["shape"])


def restore(directory: str | os.PathLike, carry_template: Any) -> tuple[Any, dict]:
    """Load a checkpoint into the structure of ``carry_template`` (arrays, or shapes from
    ``jax.eval_shape``); UserError on a mismatch."""
    directory = pathlib.Path(directory)
    path = directory / CHECKPOINT_NAME
    try:
        state = serialization.msgpack_restore(path.read_bytes())
        blocked = json.loads(state.get("blocked_json", "{}"))
    except Exception as exc:  # a torn or foreign file: never silently start over
        raise UserError(f"{path}: not a readable rmjax checkpoint ({exc})") from None
    template, treedef = jax.tree.flatten(carry_template)
    if state.get("num_leaves") != len(template):
        raise UserError(f"{path}: checkpoint holds {state.get('num_leaves')} arrays but this "
                        f"config needs {len(template)}; it was written by another config "
                        f"(delete it to start over)")
    leaves = []
    for i, t in enumerate(template):  # arrays or jax.ShapeDtypeStruct (from jax.eval_shape)
        if str(i) in blocked:
            x = _load_blocked(path, directory / BLOCKS_DIR, blocked[str(i)])
        else:
            x = np.asarray(state["leaves"][str(i)])
        if x.shape != tuple(t.shape):
            raise UserError(f"{path}: array {i} has shape {x.shape}, this config needs "
                            f"{tuple(t.shape)} (written by another config?)")
        leaves.append(x.astype(t.dtype, copy=False))
    return jax.tree.unflatten(treedef, leaves), json.loads(state["progress_json"])
