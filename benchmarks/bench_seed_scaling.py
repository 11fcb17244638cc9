"""Seed scaling and reliability of the whole swimmer CRM loop in the process layout.

What users run: ``rmjax train swimmer-circle --algo crm --seeds S`` spreads the seeds over one
single-device JAX process per core (``rmjax.train.processes``). This benchmark calls the same
``train_in_processes`` with the Baselines schedule (100 env steps + 50 updates per iteration),
the original code's CRM batch scaling (``U * 64`` rows), no evaluation, replay capacity 100k.

Throughput: the parent's progress callbacks mark when every worker has finished chunk c; the
aggregate env steps/s is ``(last - first chunk) * steps_per_chunk * real seeds / seconds``
between the first and the last callback (the first chunk includes start-up and compilation).
Padding seeds (5 seeds on 2 cores run as 3 + 3) cost time but are not counted.

Reliability: every run has a watchdog (no chunk for 300 s, or 4x the slowest chunk, restarts
the worker; 2 restarts and the run fails) and a hard timeout; each record says whether the
run finished, how many restarts it needed, and its wall time. The 5- and 8-seed runs repeat
(3 times each in full mode) so a hang would show up as a failed or restarted run.

Cases (full): 1, 5, 8 seeds in float32, and 1 and 8 seeds with bfloat16 matmuls
(``ddpg.matmul_dtype``), 3 runs each (the ratios take the median of each case, the 1-seed
baseline included); quick: 1 and 8 seeds, float32, once. The other layout, 8 seeds in
one process with the seed axis ``shard_map``ped over two CPU devices (``RMJAX_CPU_DEVICES=2``,
``--processes inline``; no watchdog), runs in a sub-process (float32 and bfloat16, 3 times
each in full mode; float32 once in quick mode), timed the same way. ``--layouts
processes|inline`` runs one layout only (its JSON then holds only that layout's records).
"""

from __future__ import annotations

import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402

ITERATIONS_PER_CHUNK = 4
CHUNKS = 5


def plan(opts: common.Options) -> list[tuple[int, str, int]]:
    """``(seeds, matmul_dtype, repeats)``."""
    if opts.quick:
        return [(1, "float32", 1), (8, "float32", 1)]
    # The 1-seed baselines repeat too: every ratio divides by them.
    return [(1, "float32", 3), (5, "float32", 3), (8, "float32", 3), (1, "bfloat16", 3),
            (8, "bfloat16", 3)]


def _config(seeds: int, matmul_dtype: str):
    return common.train_config("swimmer-circle", "crm", seeds,
                               iterations=ITERATIONS_PER_CHUNK * CHUNKS,
                               eval_points=CHUNKS, eval_episodes=0,
                               ddpg={"matmul_dtype": matmul_dtype})


def inline_run(seeds: int, matmul_dtype: str) -> dict:
    """This process, all its devices: the seed axis shard_mapped over them, no watchdog."""
    return common.inline_run_rates(_config(seeds, matmul_dtype),
                                   ITERATIONS_PER_CHUNK * 100 * seeds)


def scaling_run(seeds: int, matmul_dtype: str, timeout_s: float) -> dict:
    return common.process_run_rates(_config(seeds, matmul_dtype),
                                    ITERATIONS_PER_CHUNK * 100 * seeds, timeout_s)


def _params(seeds, dtype, run, repeats, layout):
    return {"env": "swimmer-circle", "algo": "crm", "seeds": seeds, "matmul_dtype": dtype,
            "run": run, "repeats": repeats, "iterations_per_chunk": ITERATIONS_PER_CHUNK,
            "chunks": CHUNKS, "batch_rows": 256, "layout": layout}


def _log(seeds, dtype, layout, run, repeats, m):
    rate = m.get("env_steps_per_s")
    common.log(f"seed_scaling swimmer CRM seeds={seeds} {dtype} {layout} run {run}/{repeats}: "
               f"{m['outcome']}, restarts {m['restarts']}, "
               + (f"{rate:.0f} env steps/s in total" if rate else "no rate")
               + f" ({m['wall_s']:.0f} s)")


INLINE_SEEDS = 8


def _inline_layout(opts) -> list[dict]:
    """The two-device, one-process layout, run in a sub-process (see the module doc)."""
    return common.inline_layout_records(
        opts, "bench_seed_scaling.py",
        f"swimmer-circle/crm/seeds={INLINE_SEEDS}/float32/inline/failed",
        _params(INLINE_SEEDS, "float32", 1, 1, "inline, 2 devices"))


def _extend(parser):
    parser.add_argument("--layouts", default="processes,inline",
                        help="comma-separated: processes, inline")


def main() -> None:
    opts = common.parse_args("seed_scaling", __doc__, _extend)
    layouts = opts.extra["layouts"].split(",")
    started = time.perf_counter()
    if opts.worker_out is not None:  # the in-process, two-device layout
        common.configure(devices=opts.devices, cache_dir=opts.cache_dir)
        repeats = opts.pick(1, 3)
        records = []
        for dtype in opts.pick(("float32",), ("float32", "bfloat16")):
            for r in range(repeats):
                m = inline_run(INLINE_SEEDS, dtype)
                layout = f"inline, {m['devices']} devices"
                _log(INLINE_SEEDS, dtype, layout, r + 1, repeats, m)
                records.append(common.record(
                    opts, f"swimmer-circle/crm/seeds={INLINE_SEEDS}/{dtype}/inline/run={r + 1}",
                    _params(INLINE_SEEDS, dtype, r + 1, repeats, layout), m))
        common.finish(opts, records, started)
        return
    common.configure(devices=1, cache_dir=opts.cache_dir)
    records = []
    for seeds, dtype, repeats in (plan(opts) if "processes" in layouts else []):
        for r in range(repeats):
            m = scaling_run(seeds, dtype, timeout_s=900.0)
            _log(seeds, dtype, "processes", r + 1, repeats, m)
            records.append(common.record(
                opts, f"swimmer-circle/crm/seeds={seeds}/{dtype}/run={r + 1}",
                _params(seeds, dtype, r + 1, repeats, "processes"), m))
    if "inline" in layouts:
        records += _inline_layout(opts)
    common.finish(opts, records, started)


if __name__ == "__main__":
    main()
