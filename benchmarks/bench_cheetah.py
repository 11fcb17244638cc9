"""The half-cheetah whole training loop, 4 seeds over one process per core (issue 9's goal:
cheetah-rm1, 4 seeds, at least 1,500 env steps/s in total on the 2 cores).

What users run: ``rmjax train cheetah-rm1 --algo crm --seeds 4`` spreads the seeds over one
single-device JAX process per core (2 + 2 here). This benchmark calls the same
``train_in_processes`` with the task's defaults (the original's ``half_cheetah_environment()``:
DDPG 2 x 256, batch 100, no observation normalisation, adaptive parameter noise, the Baselines
schedule of 100 env steps + 50 updates per iteration; CRM batches ``U x 100`` rows), replay
capacity 100k and no evaluation. Rates are timed between the first and the last chunk callback
(the first includes start-up and compilation), as in ``bench_seed_scaling``.

Cases (full): CPB and CRM, float32 and bfloat16 matmuls (``ddpg.matmul_dtype``); quick: CPB,
float32. ``bench_breakdown`` splits one worker's iteration (2 seeds) into its parts.

The other layout, ``--processes inline``: the 4 seeds in one process with the seed axis
``shard_map``ped over two CPU devices (``RMJAX_CPU_DEVICES=2``; no watchdog), run in a
sub-process and timed the same way (the same cases; for 8 swimmer seeds it is the faster
layout: ``bench_seed_scaling``). ``--layouts processes|inline`` runs one layout only.
"""

from __future__ import annotations

import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402

ENV = "cheetah-rm1"
SEEDS = 4
ITERATIONS_PER_CHUNK = 10


def plan(opts: common.Options) -> list[tuple[str, str]]:
    """``(algo, matmul_dtype)``."""
    if opts.quick:
        return [("cpb", "float32")]
    return [(a, d) for d in ("float32", "bfloat16") for a in ("cpb", "crm")]


def run_case(algo: str, dtype: str, chunks: int, timeout_s: float, inline: bool) -> dict:
    config = common.train_config(ENV, algo, SEEDS, iterations=ITERATIONS_PER_CHUNK * chunks,
                                 eval_points=chunks, eval_episodes=0,
                                 ddpg={"matmul_dtype": dtype})
    steps_per_chunk = ITERATIONS_PER_CHUNK * 100 * SEEDS
    metrics = (common.inline_run_rates(config, steps_per_chunk) if inline
               else common.process_run_rates(config, steps_per_chunk, timeout_s))
    return {**metrics, "batch_size": int(config.ddpg["batch_size"])}


def run_cases(opts: common.Options, inline: bool) -> list[dict]:
    chunks = opts.pick(3, 10)
    records = []
    for algo, dtype in plan(opts):
        m = run_case(algo, dtype, chunks, timeout_s=900.0, inline=inline)
        layout = f"inline, {m['devices']} devices" if inline else "processes"
        rate = m.get("env_steps_per_s")
        common.log(f"cheetah {ENV} {algo} {dtype} seeds={SEEDS} {layout}: {m['outcome']}, "
                   + (f"{rate:.0f} env steps/s in total" if rate else "no rate")
                   + f" ({m['wall_s']:.0f} s)")
        records.append(common.record(
            opts, f"{ENV}/{algo}/seeds={SEEDS}/{dtype}" + ("/inline" if inline else ""),
            {"env": ENV, "algo": algo, "seeds": SEEDS, "matmul_dtype": dtype,
             "iterations_per_chunk": ITERATIONS_PER_CHUNK, "chunks": chunks,
             "layout": layout}, m))
    return records


def _inline_layout(opts: common.Options) -> list[dict]:
    """The two-device, one-process layout, in a sub-process (its own device count)."""
    return common.inline_layout_records(
        opts, "bench_cheetah.py", f"{ENV}/crm/seeds={SEEDS}/float32/inline/failed",
        {"env": ENV, "algo": "crm", "seeds": SEEDS, "matmul_dtype": "float32"})


def _extend(parser):
    parser.add_argument("--layouts", default="processes,inline",
                        help="comma-separated: processes, inline")


def main() -> None:
    opts = common.parse_args("cheetah", __doc__, _extend)
    started = time.perf_counter()
    if opts.worker_out is not None:  # the in-process, two-device layout
        common.configure(devices=opts.devices, cache_dir=opts.cache_dir)
        common.finish(opts, run_cases(opts, inline=True), started)
        return
    layouts = opts.extra["layouts"].split(",")
    common.configure(devices=1, cache_dir=opts.cache_dir)
    records = run_cases(opts, inline=False) if "processes" in layouts else []
    if "inline" in layouts:
        records += _inline_layout(opts)
    common.finish(opts, records, started)


if __name__ == "__main__":
    main()
