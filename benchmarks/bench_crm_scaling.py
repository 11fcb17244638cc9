"""CRM cost against the number of RM states: swimmer-circle with ``swimmer_laps_rm(k)``.

``swimmer_laps_rm(k)`` pays +1000 every k laps; it has 4k states over the same propositions,
so the environment, labels and learner are unchanged and only the RM grows. For k = 1, 4, 16,
64 (4 to 256 states) and both CRM replay modes (``rows``: U counterfactual rows stored per
step; ``ground``: one ground transition per step, expanded at sample time) this measures:

- replay memory per environment step (:func:`bytes_per_env_step`) and in total, from the
  buffer's shapes (``jax.eval_shape``, nothing allocated), for every case;
- whole-loop environment steps/s (one seed, one device; timed as in ``bench_training``).

Batch: a fixed 64 rows per update (``scale_with_rm_states = false``), so the learner's work
is the same for every k and the numbers show what CRM itself costs as U grows (RM step_all,
counterfactual rows, replay writes and sampling, the U-wide one-hot input). The replay keeps
100k environment steps (capacity ``100k * U`` rows). With the original code's scaling (the
default, batch ``64 * U``) the learner's work grows linearly in U on top of this; see the
learner benchmark for its cost per row. ``--quick`` times k = 1, 4 in ground mode only.
"""

from __future__ import annotations

import math
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402

LAPS = (1, 4, 16, 64)
MODES = ("ground", "rows")
KEEP_STEPS = common.BENCH_REPLAY_CAPACITY  # environment steps held by the replay
ITERATIONS = 2


def plan(opts: common.Options) -> dict:
    return {"timed": opts.pick({(k, "ground") for k in (1, 4)},
                               {(k, m) for k in LAPS for m in MODES}),
            "repeats": opts.pick(3, 5)}


def bytes_per_env_step(buffer) -> int:
    """Bytes of storage one environment step occupies in a replay buffer (works on
    ``jax.eval_shape`` output)."""
    import jax
    import jax.numpy as jnp

    per_slot = sum(math.prod(x.shape[1:]) * jnp.dtype(x.dtype).itemsize
                   for x in jax.tree.leaves(buffer.data))
    return int(per_slot * buffer.rows_per_step)


def total_bytes(buffer) -> int:
    """Bytes of the whole replay buffer's storage."""
    import jax
    import jax.numpy as jnp

    return int(sum(math.prod(x.shape) * jnp.dtype(x.dtype).itemsize
                   for x in jax.tree.leaves(buffer.data)))


def make_env(laps: int):
    """The swimmer product env with ``swimmer_laps_rm(laps)`` in place of the built-in RM."""
    import dataclasses

    import rmjax.envs
    from rmjax.errors import UserError
    from rmjax.rm import compile_rm, swimmer_laps_rm

    rm = compile_rm(swimmer_laps_rm(laps))
    try:  # the swimmer factory's own override (also rebuilds its lap-counting events)
        task = rmjax.envs.make_task("swimmer-circle", rm=rm)
    except UserError:
        task = dataclasses.replace(rmjax.envs.make_task("swimmer-circle"), rm=rm)
    return rmjax.envs.RMProductEnv(task)


def case(opts: common.Options, env, laps: int, mode: str, timed: bool, repeats: int) -> dict:
    import jax

    from rmjax.train.loop import make_train

    U = env.rm.num_states
    config = common.train_config("swimmer-circle", "crm", 1, iterations=ITERATIONS,
                                 replay_mode=mode, scale_with_rm_states=False,
                                 replay_capacity=KEEP_STEPS * U)
    trainer = make_train(config, env=env)
    buf = jax.eval_shape(trainer.init, jax.random.PRNGKey(0)).learner.replay
    metrics = {"replay_bytes_per_env_step": bytes_per_env_step(buf),
               "replay_total_bytes": total_bytes(buf),
               "replay_rows_per_env_step": buf.rows_per_step}
    if timed:
        metrics.update(common.measure_chunk(trainer, repeats))
    params = {**common.trainer_params(trainer), "laps": laps, "timed": timed}
    rate = (f", {metrics['env_steps_per_s']['median']:.0f} steps/s "
            f"(compile {metrics['compile_s']:.1f} s)" if timed else "")
    common.log(f"crm_scaling k={laps} U={U} {mode}: "
               f"{metrics['replay_bytes_per_env_step']} B/step{rate}")
    return common.record(opts, f"U={U}/{mode}", params, metrics)


def worker(opts: common.Options) -> list[dict]:
    p = plan(opts)
    records = []
    for laps in LAPS:
        env = make_env(laps)
        for mode in MODES:
            records.append(case(opts, env, laps, mode, (laps, mode) in p["timed"],
                                p["repeats"]))
    return records


def main(argv=None) -> None:
    started = time.perf_counter()
    opts = common.parse_args("crm_scaling", __doc__, argv=argv)
    common.configure(devices=opts.devices or 1, cache_dir=opts.cache_dir)
    common.finish(opts, worker(opts), started, notes={
        "batch": "fixed 64 rows per update (scale_with_rm_states = false)",
        "replay": f"{KEEP_STEPS} environment steps in both modes",
        "timed_call": f"{ITERATIONS} learner iterations (100 steps + 50 updates each)"})


if __name__ == "__main__":
    main()
