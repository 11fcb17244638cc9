"""Whole training loop (environment, RM, CRM batch, learner): steps/s and updates/s.

Cases: swimmer-circle (MJX + DDPG) and office-t3 (grid + tabular Q-learning), CPB and CRM, at
1 and 5 seeds, each in a fresh process with one and with two JAX CPU devices
(``RMJAX_CPU_DEVICES``; the count is fixed when JAX starts). The seed axis is sharded over the
largest device count that divides the seeds (``Trainer.seed_sharding``), so 1 or 5 seeds on a
two-device process run on one device; every record reports ``devices_used``. ``--quick``
measures one seed on the default two-device process only.

Timed: the jitted chunk (a fixed number of learner iterations: 2 x (100 steps + 50 updates)
for DDPG, 2000 steps for Q-learning), after an explicit compile and one untimed warm-up call.
Rates are totals over the seeds; ``*_per_seed`` divides by the seeds.

The ``physics`` benchmark (``--physics``) lives here too: MJX swimmer environment steps/s,
batched over environments, against MuJoCo C (``mujoco.mj_step``) on the same model and solver
settings. If ``benchmarks/env_throughput.py`` defines ``bench_records(quick: bool) -> list of
dicts``, its records are added.
"""

from __future__ import annotations

import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402

ENVS = ("swimmer-circle", "office-t3")
ALGOS = ("cpb", "crm")
ITERATIONS = {"swimmer-circle": 2, "office-t3": 10_000}  # learner iterations per timed call


def plan(opts: common.Options) -> dict:
    return {"seeds": opts.pick((1,), (1, 5)), "devices": opts.pick((2,), (1, 2)),
            "repeats": opts.pick(3, 5)}


def training_case(opts: common.Options, env: str, algo: str, seeds: int, repeats: int) -> dict:
    from rmjax.train.loop import make_train

    config = common.train_config(env, algo, seeds, iterations=ITERATIONS[env])
    trainer = make_train(config)
    m = common.measure_chunk(trainer, repeats)
    info = trainer.learner.info
    replay = info.get("replay", {})
    params = {"env": env, "algo": algo, "seeds": seeds, "devices_available": common.machine()[
        "jax_devices"], "devices_used": m["devices_used"], "learner": trainer.learner.name,
        "steps_per_iteration": trainer.schedule.steps_per_iteration,
        "updates_per_iteration": trainer.learner.updates_per_iteration,
        "iterations_per_call": trainer.schedule.iterations_per_chunk,
        "rm_states": trainer.env.rm.num_states,
        "batch_rows": replay.get("batch_size"), "replay_mode": replay.get("mode"),
        "replay_capacity_steps": replay.get("capacity_steps")}
    common.log(f"training {env} {algo} seeds={seeds} devices={m['devices_used']}/"
               f"{params['devices_available']}: {m['env_steps_per_s']['median']:.0f} steps/s, "
               f"{m['updates_per_s']['median']:.0f} updates/s (compile {m['compile_s']:.1f} s)")
    return common.record(opts, f"{env}/{algo}/seeds={seeds}/devices={params['devices_available']}",
                         params, m)


def training_worker(opts: common.Options) -> list[dict]:
    p = plan(opts)
    return [training_case(opts, env, algo, seeds, p["repeats"])
            for env in opts.extra["envs"] for algo in ALGOS for seeds in p["seeds"]]


# -- physics ------------------------------------------------------------------------------------
def mujoco_c_rate(steps: int, repeats: int) -> dict:
    """Single-threaded MuJoCo C: env steps (frame skip x mj_step) of the swimmer model."""
    import mujoco
    import numpy as np

    from rmjax.envs import swimmer

    m = swimmer.load_mj_model()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(steps, m.nu))

    def run():
        mujoco.mj_resetData(m, d)
        for a in actions:
            d.ctrl[:] = a
            for _ in range(swimmer.FRAME_SKIP):
                mujoco.mj_step(m, d)

    run()  # warm-up
    t = common.time_calls(run, repeats)
    return {"env_steps_per_s": common.rate(steps, t),
            "physics_steps_per_s": common.rate(steps * swimmer.FRAME_SKIP, t), "call_s": t,
            "steps_per_call": steps}


def mjx_rate(num_envs: int, steps: int, repeats: int) -> dict:
    """MJX swimmer (the base env, no RM): ``steps`` env steps of ``num_envs`` vmapped envs."""
    import jax
    import jax.numpy as jnp

    from rmjax.envs import swimmer

    env = swimmer.SwimmerEnv()
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), num_envs))
    actions = jax.random.uniform(jax.random.PRNGKey(1), (steps, num_envs, env.action_size),
                                 minval=-1, maxval=1)

    def rollout(state, actions):
        return jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a), None), state, actions)[0]

    with common.Stopwatch() as t_compile:
        fn = jax.jit(rollout).lower(state, actions).compile()
    common.block(fn(state, actions))
    t = common.time_calls(lambda: common.block(fn(state, actions)), repeats)
    n = steps * num_envs
    return {"num_envs": num_envs, "steps_per_call": n, "compile_s": t_compile.seconds,
            "call_s": t, "env_steps_per_s": common.rate(n, t),
            "physics_steps_per_s": common.rate(n * swimmer.FRAME_SKIP, t),
            "dtype": str(jnp.zeros(()).dtype)}


def physics_worker(opts: common.Options) -> list[dict]:
    repeats = opts.pick(3, 5)
    c = mujoco_c_rate(opts.pick(500, 2000), repeats)
    common.log(f"physics MuJoCo C: {c['env_steps_per_s']['median']:.0f} env steps/s")
    records = [common.record(opts, "mujoco-c/1 env/1 thread",
                             {"engine": "mujoco C", "num_envs": 1, "threads": 1}, c)]
    for n in opts.pick((1,), (1, 32, 256)):
        m = mjx_rate(n, opts.pick(100, 200), repeats)
        m["speedup_vs_mujoco_c"] = (m["env_steps_per_s"]["median"]
                                    / c["env_steps_per_s"]["median"])
        common.log(f"physics MJX x{n}: {m['env_steps_per_s']['median']:.0f} env steps/s "
                   f"({m['speedup_vs_mujoco_c']:.2f} x C)")
        records.append(common.record(opts, f"mjx/{n} envs", {"engine": "mjx", "num_envs": n}, m))
    records += external_physics_records(opts)
    return records


def external_physics_records(opts: common.Options) -> list[dict]:
    """Records from ``benchmarks/env_throughput.py`` when it offers ``bench_records(quick)``."""
    path = common.BENCH_DIR / "env_throughput.py"
    if not path.is_file():
        return []
    import importlib

    module = importlib.import_module("env_throughput")
    fn = getattr(module, "bench_records", None)
    if fn is None:
        common.log("physics: env_throughput.py has no bench_records(quick); skipped")
        return []
    return [common.record(opts, f"env_throughput/{r.get('case', i)}",
                          r.get("params", {}), r.get("metrics", r))
            for i, r in enumerate(fn(opts.quick))]


# -- entry point --------------------------------------------------------------------------------
def main(argv=None) -> None:
    started = time.perf_counter()

    def extend(parser):
        parser.add_argument("--physics", action="store_true",
                            help="run the physics benchmark (MJX vs MuJoCo C) instead")
        parser.add_argument("--envs", type=lambda s: tuple(s.split(",")), default=ENVS,
                            help="comma-separated tasks (default: %(default)s)")

    opts = common.parse_args("training", __doc__, extend, argv)
    if opts.extra["physics"]:
        opts.name = "physics"
        common.configure(devices=opts.devices or 1, cache_dir=opts.cache_dir)
        common.finish(opts, physics_worker(opts), started)
        return
    if opts.worker_out is not None:
        common.configure(devices=opts.devices, cache_dir=opts.cache_dir)
        common.finish(opts, training_worker(opts), started)
        return
    records = []
    for devices in plan(opts)["devices"]:
        args = [*common.forwarded_args(opts), "--envs", ",".join(opts.extra["envs"])]
        records += common.run_worker("bench_training.py", args, devices=devices,
                                     cache_dir=opts.cache_dir)
    common.finish(opts, records, started, notes={
        "timed_call": {env: f"{n} learner iterations" for env, n in ITERATIONS.items()},
        "devices": "seeds are sharded over the largest device count dividing them"})


if __name__ == "__main__":
    main()
