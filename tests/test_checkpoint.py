"""Checkpoints: incremental block storage, the old single-file format, SIGKILL and a full disk."""

from __future__ import annotations

import errno
import os
import pathlib
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
from flax import serialization

from rmjax.errors import UserError
from rmjax.store import checkpoint

ROWS, WIDTH = 40_000, 16  # a 2.4 MiB float32 "replay" leaf: three blocks of 1 MiB


def _carry(rng, seeds=2):
    return {"replay": rng.standard_normal((seeds, ROWS, WIDTH)).astype(np.float32),
            "empty": np.zeros((seeds, ROWS, WIDTH), np.float32),  # not yet filled
            "step": np.arange(seeds, dtype=np.int32),
            "params": {"w": rng.standard_normal((8, 8)).astype(np.float32)}}


def _equal(a, b):
    return jax.tree.all(jax.tree.map(np.array_equal, a, b))


def _blocks(directory):
    return {p.name: p.stat().st_mtime_ns for p in (directory / checkpoint.BLOCKS_DIR).iterdir()}


def test_a_save_writes_only_the_blocks_that_changed(tmp_path):
    rng = np.random.default_rng(0)
    carry = _carry(rng)
    checkpoint.save(tmp_path, carry, {"chunks_done": 1})
    first = _blocks(tmp_path)
    # The random leaf (4.9 MiB) is 5 blocks; the all-zero leaf is 4 identical full blocks,
    # stored once, plus its shorter tail.
    per_leaf = -(-carry["replay"].nbytes // checkpoint.BLOCK_BYTES)
    assert len(first) == per_leaf + 2  # the zero leaf: full zero blocks + its shorter tail
    restored, progress = checkpoint.restore(tmp_path, carry)
    assert _equal(restored, carry) and progress == {"chunks_done": 1}

    # A chunk writes 1,000 consecutive rows of one seed (a ring buffer) and the small leaves.
    carry["replay"][1, 5_000:6_000] += 1.0
    carry["step"] += 1
    time.sleep(0.01)
    checkpoint.save(tmp_path, carry, {"chunks_done": 2})
    second = _blocks(tmp_path)
    new = set(second) - set(first)
    assert len(new) == 1  # 64 KB of rows, inside one block
    assert all(second[name] == first[name] for name in set(second) & set(first))
    assert len(second) == len(first)  # the replaced block was removed
    restored, progress = checkpoint.restore(tmp_path, carry)
    assert _equal(restored, carry) and progress == {"chunks_done": 2}


def test_the_single_file_format_still_restores(tmp_path):
    carry = _carry(np.random.default_rng(1))
    leaves = jax.tree.leaves(carry)
    state = {"leaves": {str(i): leaf for i, leaf in enumerate(leaves)},
             "num_leaves": len(leaves), "progress_json": '{"chunks_done": 3}'}
    (tmp_path / checkpoint.CHECKPOINT_NAME).write_bytes(serialization.msgpack_serialize(state))
    restored, progress = checkpoint.restore(tmp_path, carry)
    assert _equal(restored, carry) and progress == {"chunks_done": 3}
    checkpoint.save(tmp_path, carry, progress)  # rewritten in the block format
    assert (tmp_path / checkpoint.BLOCKS_DIR).is_dir()
    assert _equal(checkpoint.restore(tmp_path, carry)[0], carry)


def test_a_missing_block_is_a_clear_error(tmp_path):
    carry = _carry(np.random.default_rng(2))
    checkpoint.save(tmp_path, carry, {})
    next((tmp_path / checkpoint.BLOCKS_DIR).iterdir()).unlink()
    with pytest.raises(UserError, match="block .* is missing.*damaged"):
        checkpoint.restore(tmp_path, carry)


def test_a_full_disk_fails_clearly_and_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    rng = np.random.default_rng(3)
    carry = _carry(rng)
    checkpoint.save(tmp_path, carry, {"chunks_done": 1})
    before = {p.name: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}

    # The device fills up half-way through the next save: the second file written fails.
    real_fsync, calls = os.fsync, []

    def fsync_until_full(fd):
        calls.append(fd)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_fsync(fd)

    monkeypatch.setattr(checkpoint.os, "fsync", fsync_until_full)
    changed = dict(carry, replay=carry["replay"] + 1.0)
    with pytest.raises(checkpoint.CheckpointWriteError, match="no space left.*previous "
                       "checkpoint and results are intact"):
        checkpoint.save(tmp_path, changed, {"chunks_done": 2})
    monkeypatch.undo()
    after = {p.name: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    assert {k: v for k, v in after.items() if k in before} == before
    assert not [k for k in after if k.endswith(".tmp")]
    restored, progress = checkpoint.restore(tmp_path, carry)
    assert _equal(restored, carry) and progress == {"chunks_done": 1}
    # Once there is space again, the next save succeeds and drops the orphaned blocks.
    checkpoint.save(tmp_path, changed, {"chunks_done": 2})
    assert _equal(checkpoint.restore(tmp_path, changed)[0], changed)
    assert len(_blocks(tmp_path)) == len(before) - 1


_SAVER = """
import sys, numpy as np
from rmjax.store import checkpoint
directory = sys.argv[1]
rng = np.random.default_rng(0)
replay = np.zeros((2, 400_000, 8), np.float32)  # 24 MiB
i = 0
while True:
    i += 1
    replay[i % 2, (i * 9_000) % 390_000:][:9_000] = rng.standard_normal((9_000, 8))
    replay[:, :4] = i  # every save changes the first block of each seed
    checkpoint.save(directory, {"replay": replay, "i": np.int64(i)}, {"i": i})
    print(i, flush=True)
"""


def test_sigkill_during_saves_leaves_a_restorable_checkpoint(tmp_path):
    """A real process saving in a loop, killed at several points: the checkpoint left always
    restores, to the state of a completed save."""
    template = {"replay": np.zeros((2, 400_000, 8), np.float32), "i": np.int64(0)}
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    for delay in (0.3, 0.55, 0.8):
        proc = subprocess.Popen([sys.executable, "-c", _SAVER, str(tmp_path)], env=env,
                                stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "1"  # the first save is complete
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
        carry, progress = checkpoint.restore(tmp_path, template)
        i = progress["i"]
        assert int(carry["i"]) == i and np.all(carry["replay"][:, :4] == i)
