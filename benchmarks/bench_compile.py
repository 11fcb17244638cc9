"""Compile time of the training step (the jitted chunk), cold and with the persistent cache warm.

Two fresh processes share one new, empty JAX compilation cache directory: the first compiles
everything from scratch (cold) and fills the cache, the second finds it warm. Each builds the
trainer of one seed (``make_train``), runs the jitted init once (its first call includes its
compilation), then lowers (traces) and compiles the chunk, the call the training loop repeats.
Tracing is Python work and is paid in both; with a warm cache ``compile`` is a cache load.

Cases: swimmer-circle CRM (MJX physics + DDPG, the expensive one) and office-t3 CRM;
``--quick`` measures office-t3 only. Default device count (two CPU devices).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402

ITERATIONS = {"swimmer-circle": 2, "office-t3": 10_000}


def envs(opts: common.Options) -> tuple[str, ...]:
    return opts.pick(("office-t3",), ("swimmer-circle", "office-t3"))


def case(opts: common.Options, env: str, cache: str) -> dict:
    import jax

    from rmjax.train.loop import make_train
    from rmjax.train.run import seed_keys

    config = common.train_config(env, "crm", 1, iterations=ITERATIONS[env])
    with common.Stopwatch() as t_build:
        trainer = make_train(config)
    init, chunk, _, _, sharding = trainer.batched(1)
    keys = jax.device_put(seed_keys(config), sharding)
    with common.Stopwatch() as t_init:
        carry = common.block(init(keys))
    with common.Stopwatch() as t_trace:
        lowered = chunk.lower(carry)
    with common.Stopwatch() as t_compile:
        lowered.compile()
    m = {"make_train_s": t_build.seconds, "init_first_call_s": t_init.seconds,
         "chunk_trace_s": t_trace.seconds, "chunk_compile_s": t_compile.seconds,
         "chunk_total_s": t_trace.seconds + t_compile.seconds,
         "time_to_first_chunk_s": t_build.seconds + t_init.seconds + t_trace.seconds
         + t_compile.seconds}
    common.log(f"compile {env} ({cache}): chunk trace {m['chunk_trace_s']:.1f} s + compile "
               f"{m['chunk_compile_s']:.1f} s, init {m['init_first_call_s']:.1f} s")
    return common.record(opts, f"{env}/crm/{cache}", {"env": env, "algo": "crm", "seeds": 1,
                                                       "cache": cache}, m)


def main(argv=None) -> None:
    started = time.perf_counter()

    def extend(parser):
        parser.add_argument("--cache-state", choices=("cold", "warm"), help=argparse.SUPPRESS)

    opts = common.parse_args("compile", __doc__, extend, argv)
    if opts.worker_out is not None:
        common.configure(devices=opts.devices, cache_dir=opts.cache_dir)
        state = opts.extra["cache_state"]
        common.finish(opts, [case(opts, env, state) for env in envs(opts)], started)
        return
    records = []
    with tempfile.TemporaryDirectory(prefix="rmjax-bench-cache-") as cache_dir:
        for state in ("cold", "warm"):
            args = ["--results", str(opts.results), "--cache-state", state]
            args += ["--quick"] if opts.quick else []
            records += common.run_worker("bench_compile.py", args, cache_dir=cache_dir)
    common.finish(opts, records, started, notes={
        "cache": "cold = new empty persistent cache dir; warm = second process, same dir"})


if __name__ == "__main__":
    main()
