"""Checkpoint cost: the seconds and bytes of one save, for a full replay buffer.

A run checkpoints after every chunk (one evaluation point). Cases: swimmer-circle CRM with
5 seeds and cheetah-rm1 CRM with 20 seeds, each at the task's replay capacity (1e6 real
transitions per seed) and filled (the state of a run after 1M steps, the worst case).
``--quick``: swimmer, 2 seeds, capacity 1e5.

The carry is built from the trainer's shapes (``jax.eval_shape`` of ``init``, no compilation)
and filled with random bytes. For each case:

- ``single file``: the earlier format, every leaf in one msgpack file rewritten per chunk
  (``flax.serialization.msgpack_serialize`` + an atomic write), as rmjax did before.
- ``blocks, first save``: :func:`rmjax.store.checkpoint.save` into an empty directory.
- ``blocks, after a chunk``: the same, after one chunk's writes: each seed's ring buffer gets
  ``steps_per_chunk`` new consecutive rows in every replay array, and every small leaf changes.
- ``restore``: :func:`rmjax.store.checkpoint.restore` of that checkpoint.

Written bytes are the sizes of the files each save created. Every save ends with fsync, so
the times include the disk (a shared virtual disk here: noisy).
"""

from __future__ import annotations

import os
import pathlib
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402

REPEATS = 3


def cases(opts: common.Options) -> list[tuple[str, int, int | None]]:
    return opts.pick([("swimmer-circle", 2, 100_000)],
                     [("swimmer-circle", 5, None), ("cheetah-rm1", 20, None)])


def _carry(env: str, seeds: int, capacity: int | None):
    import jax
    import numpy as np

    from rmjax.train.config import merge, resolve_config
    from rmjax.train.defaults import task_defaults
    from rmjax.train.loop import make_train

    values = merge(task_defaults(env, None), {"env": env, "algo": "crm", "seeds": seeds})
    if capacity is not None:
        values["replay_capacity"] = capacity
    config = resolve_config(values, source=f"benchmark {env}")
    trainer = make_train(config)
    shapes = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)

    def filled(s):
        leaf = np.empty((seeds, *s.shape), s.dtype)
        leaf.reshape(-1).view(np.uint8)[:] = rng.integers(0, 256, leaf.nbytes, np.uint8)
        return leaf

    return config, trainer.schedule.steps_per_chunk // trainer.schedule.num_envs, \
        jax.tree.map(filled, shapes)


def _one_chunk_of_writes(carry, rows: int, capacity: int, chunk: int):
    """Each seed's ring buffer gets ``rows`` new rows at its chunk's position; small leaves
    all change (learner parameters, env states, statistics)."""
    import jax
    import numpy as np

    def touch(leaf):
        if leaf.ndim >= 2 and leaf.shape[1] == capacity:
            start = (chunk * rows) % (capacity - rows)
            as_bytes = leaf.reshape(leaf.shape[0], capacity, -1).view(np.uint8)  # a view
            as_bytes[:, start:start + rows] ^= 1  # new contents, same dtype and shape
        elif leaf.nbytes:
            leaf.reshape(-1).view(np.uint8)[:] ^= 1
        return leaf

    return jax.tree.map(touch, carry)


def _written(directory: pathlib.Path, before: set[str]) -> int:
    return sum(p.stat().st_size for p in directory.rglob("*")
               if p.is_file() and str(p) not in before)


def _files(directory: pathlib.Path) -> set[str]:
    return {str(p) for p in directory.rglob("*") if p.is_file()}


def _single_file_save(directory: pathlib.Path, carry, progress: dict) -> None:
    import json

    import jax
    import numpy as np
    from flax import serialization

    from rmjax.store.checkpoint import atomic_write_bytes

    leaves = [np.asarray(x) for x in jax.tree.leaves(carry)]
    state = {"leaves": {str(i): leaf for i, leaf in enumerate(leaves)},
             "num_leaves": len(leaves), "progress_json": json.dumps(progress)}
    atomic_write_bytes(directory / "single.msgpack", serialization.msgpack_serialize(state))


def case(opts: common.Options, env: str, seeds: int, capacity: int | None,
         scratch: pathlib.Path) -> list[dict]:
    import jax

    from rmjax.store import checkpoint

    config, rows, carry = _carry(env, seeds, capacity)
    total = sum(x.nbytes for x in jax.tree.leaves(carry))
    progress = {"chunks_done": 1, "rows": [{"seed": s, "step": 0} for s in range(seeds)]}
    params = {"env": env, "algo": "crm", "seeds": seeds, "replay_capacity":
              config.replay_capacity, "rows_per_chunk_per_seed": rows, "carry_bytes": total}
    records = []

    def add(how: str, seconds: list[float], written: list[int]):
        t = common.timing(seconds)
        m = {"seconds": t, "written_bytes": max(written), "carry_bytes": total,
             "written_fraction": max(written) / total}
        common.log(f"checkpoint {env} x{seeds} {how}: {t['median']:.2f} s, "
                   f"{max(written) / 2**20:.1f} MiB written of {total / 2**20:.0f} MiB")
        records.append(common.record(opts, f"{env}/x{seeds}/{how}", dict(params, how=how), m))

    single = scratch / "single"
    single.mkdir()
    times, written = [], []
    for _ in range(opts.pick(1, REPEATS)):
        t0 = time.perf_counter()
        _single_file_save(single, carry, progress)
        times.append(time.perf_counter() - t0)
        written.append((single / "single.msgpack").stat().st_size)
    add("single file", times, written)
    os.unlink(single / "single.msgpack")

    first_t, first_w, chunk_t, chunk_w, restore_t = [], [], [], [], []
    for r in range(opts.pick(1, REPEATS)):
        directory = scratch / f"blocks{r}"
        t0 = time.perf_counter()
        checkpoint.save(directory, carry, progress)
        first_t.append(time.perf_counter() - t0)
        first_w.append(_written(directory, set()))
        carry = _one_chunk_of_writes(carry, rows, config.replay_capacity, r + 1)
        before = _files(directory)
        t0 = time.perf_counter()
        checkpoint.save(directory, carry, progress)
        chunk_t.append(time.perf_counter() - t0)
        chunk_w.append(_written(directory, before))
        t0 = time.perf_counter()
        restored, _ = checkpoint.restore(directory, carry)
        restore_t.append(time.perf_counter() - t0)
        del restored
        for p in sorted(directory.rglob("*"), reverse=True):
            p.unlink() if p.is_file() else p.rmdir()
    add("blocks, first save", first_t, first_w)
    add("blocks, after a chunk", chunk_t, chunk_w)
    add("restore", restore_t, [0])
    return records


def main(argv=None) -> None:
    started = time.perf_counter()
    opts = common.parse_args("checkpoint", __doc__, None, argv)
    common.configure(devices=1, cache_dir=opts.cache_dir)
    records = []
    base = pathlib.Path(os.environ.get("RMJAX_BENCH_SCRATCH", "results"))
    base.mkdir(parents=True, exist_ok=True)  # on the disk runs write to, not a tmpfs
    for env, seeds, capacity in cases(opts):
        with tempfile.TemporaryDirectory(prefix=".bench-checkpoint-", dir=base) as scratch:
            records += case(opts, env, seeds, capacity, pathlib.Path(scratch))
    from rmjax.store.checkpoint import BLOCK_BYTES

    common.finish(opts, records, started, notes={"block_bytes": BLOCK_BYTES})


if __name__ == "__main__":
    main()
