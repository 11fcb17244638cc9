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


def run_case(algo: str, dtype: str, chunks: int, timeout_s: float) -> dict:
    config = common.train_config(ENV, algo, SEEDS, iterations=ITERATIONS_PER_CHUNK * chunks,
                                 eval_points=chunks, eval_episodes=0,
                                 ddpg={"matmul_dtype": dtype})
    metrics = common.process_run_rates(config, ITERATIONS_PER_CHUNK * 100 * SEEDS, timeout_s)
    return {**metrics, "batch_size": int(config.ddpg["batch_size"])}


def main() -> None:
    opts = common.parse_args("cheetah", __doc__)
    common.configure(devices=1, cache_dir=opts.cache_dir)
    started = time.perf_counter()
    chunks = opts.pick(3, 10)
    records = []
    for algo, dtype in plan(opts):
        m = run_case(algo, dtype, chunks, timeout_s=900.0)
        rate = m.get("env_steps_per_s")
        common.log(f"cheetah {ENV} {algo} {dtype} seeds={SEEDS}: {m['outcome']}, "
                   + (f"{rate:.0f} env steps/s in total" if rate else "no rate")
                   + f" ({m['wall_s']:.0f} s)")
        records.append(common.record(
            opts, f"{ENV}/{algo}/seeds={SEEDS}/{dtype}",
            {"env": ENV, "algo": algo, "seeds": SEEDS, "matmul_dtype": dtype,
             "iterations_per_chunk": ITERATIONS_PER_CHUNK, "chunks": chunks,
             "layout": "processes"}, m))
    common.finish(opts, records, started)


if __name__ == "__main__":
    main()
