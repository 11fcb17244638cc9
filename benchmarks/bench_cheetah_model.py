"""What gym's half-cheetah model (the default since 2026-12-23) costs against brax's.

gym's file lets every body geom touch the floor (8 capsule-plane pairs: 16 contacts, 70
constraint rows) where brax's has 5 (10 contacts, 46 rows), and keeps MuJoCo's solver
defaults. Two measures, each for both models in the same process, alternating, so that a
shared machine's drift hits both alike:

- the product env alone (``cheetah-rm1`` step + RM + auto-reset, random actions, vmapped);
- one seed-batch of the whole training loop (``make_train`` with the task's defaults:
  DDPG, CPB and CRM, 2 seeds: one worker of the 4-seed, process-per-core layout).

Writes ``<results>/cheetah_model.json``. Not part of ``make bench`` (``run_all.py``); run it
by hand: ``python benchmarks/bench_cheetah_model.py [--quick]``.
"""

from __future__ import annotations

import pathlib
import statistics
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402

ENV = "cheetah-rm1"
MODELS = ("gym", "brax")


def env_rollout(model: str, batch: int, steps: int):
    """A jitted rollout of the product env: returns ``call()`` that runs ``steps`` steps."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import rmjax.envs

    env = rmjax.envs.make(ENV, model=model)
    acts = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (steps, batch, 6)), jnp.float32)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch))

    @jax.jit
    def roll(s, a):
        return jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a), None), s, a)[0]

    box = {"s": common.block(roll(state, acts))}

    def call():
        box["s"] = common.block(roll(box["s"], acts))

    return call


def loop_chunk(model: str, algo: str, seeds: int, iterations: int):
    """The training loop's compiled chunk for ``seeds`` seeds: ``call()`` runs one chunk."""
    from rmjax.train.loop import make_train
    from rmjax.train.run import seed_keys

    import jax

    config = common.train_config(ENV, algo, seeds, iterations=iterations, eval_episodes=0,
                                 env_options={"model": model})
    trainer = make_train(config)
    init, chunk, _, _, sharding = trainer.batched(seeds)
    carry = common.block(init(jax.device_put(seed_keys(config), sharding)))
    compiled = chunk.lower(carry).compile()
    box = {"c": common.block(compiled(carry)[0])}

    def call():
        box["c"] = common.block(compiled(box["c"])[0])

    steps = trainer.schedule.steps_per_chunk * seeds
    return call, steps


def alternate(calls: dict, rounds: int) -> dict:
    """Time ``calls[m]()`` for each model in turn, ``rounds`` times: seconds per call."""
    times = {m: [] for m in calls}
    for _ in range(rounds):
        for m, call in calls.items():
            t = time.perf_counter()
            call()
            times[m].append(time.perf_counter() - t)
    return times


def main() -> None:
    opts = common.parse_args("cheetah_model", __doc__)
    started = time.perf_counter()
    common.configure(devices=1, cache_dir=opts.cache_dir)
    rounds = opts.pick(3, 7)
    records = []
    for batch in (2, 16):
        steps = opts.pick(100, 400)
        times = alternate({m: env_rollout(m, batch, steps) for m in MODELS}, rounds)
        med = {m: statistics.median(t) for m, t in times.items()}
        rates = {m: batch * steps / med[m] for m in MODELS}
        common.log(f"product env, {batch} envs: " + ", ".join(
            f"{m} {rates[m]:.0f}" for m in MODELS) + " env steps/s")
        records.append(common.record(
            opts, f"{ENV}/product/envs={batch}", {"env": ENV, "envs": batch, "steps": steps},
            {"env_steps_per_s": rates, "call_s": times,
             "gym_over_brax_time": med["gym"] / med["brax"]}))
    for algo in ("cpb", "crm"):
        iterations = opts.pick(2, 6)
        built = {m: loop_chunk(m, algo, 2, iterations) for m in MODELS}
        times = alternate({m: c for m, (c, _) in built.items()}, rounds)
        steps = built["gym"][1]
        med = {m: statistics.median(t) for m, t in times.items()}
        rates = {m: steps / med[m] for m in MODELS}
        common.log(f"training loop {algo}, 2 seeds: " + ", ".join(
            f"{m} {rates[m]:.0f}" for m in MODELS) + " env steps/s")
        records.append(common.record(
            opts, f"{ENV}/loop/{algo}/seeds=2", {"env": ENV, "algo": algo, "seeds": 2,
                                                  "iterations_per_chunk": iterations},
            {"env_steps_per_s": rates, "call_s": times,
             "gym_over_brax_time": med["gym"] / med["brax"]}))
    common.finish(opts, records, started)


if __name__ == "__main__":
    main()
