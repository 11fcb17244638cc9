"""Whole training loop (environment, RM, CRM batch, learner): steps/s and updates/s.

Cases: swimmer-circle (MJX + DDPG) and office-t3 (grid + tabular Q-learning), CPB and CRM, at
1 and 5 seeds, each in a fresh process with one and with two JAX CPU devices
(``RMJAX_CPU_DEVICES``; the count is fixed when JAX starts). Other learners on swimmer-circle,
CRM (``LEARNER_CASES``: TD3 and SAC with their own defaults; the same schedule of 100 steps
and 50 updates per iteration as DDPG, so the same chunk), at 1 seed, in full mode
(``--learners`` picks them, also in quick mode; ``--learners none`` drops them), and the water
round robin with its Double DQN, CPB and CRM (CRM also with bfloat16 matmuls) at 1 seed
(``WATER_CASES``, full mode or
``--water``: what experiments/water.toml costs on this machine). The seed axis
is sharded over the largest device count that divides the seeds (``Trainer.seed_sharding``),
so 1 or 5 seeds on a two-device process run on one device; every record reports
``devices_used``. ``--quick`` measures one seed on the default two-device process only.

Timed: the jitted chunk (a fixed number of learner iterations: 2 x (100 steps + 50 updates)
for DDPG, 2000 steps for Q-learning), after an explicit compile and one untimed warm-up call.
Rates are totals over the seeds; ``*_per_seed`` divides by the seeds.

The ``physics`` benchmark (``--physics``) lives here too: MJX swimmer steps/s (the product
env, as the loop steps it) at 1 env (quick) and 1, 32, 256 vmapped envs (full; two CPU devices,
the batch sharded over both), against MuJoCo C on the same model and solver settings: a
single-thread ``mj_step`` loop, and ``mujoco.rollout`` on two threads at the same batch. The
measuring functions are ``benchmarks/env_throughput.py``'s (``mujoco_c_loop``,
``mujoco_c_rollout``, ``product_case``) when that file provides them, else local fallbacks.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402

ENVS = ("swimmer-circle", "office-t3")
ALGOS = ("cpb", "crm")
ITERATIONS = {"swimmer-circle": 2, "office-t3": 10_000,  # learner iterations per timed call
              "water-m1": 40}
# (env, algo, learner) cases beyond the tasks' own learners; each compiles its own swimmer
# chunk (about a minute on 2 cores), so quick mode leaves them out unless --learners asks.
LEARNER_CASES = (("swimmer-circle", "crm", "td3"), ("swimmer-circle", "crm", "sac"))
# The water round robin with experiments/water.toml's Double DQN (3 x 1024, dueling heads of
# 256; one update per step, batch 32, x U = 77 under CRM), full mode only: what a water run
# costs here. ``learning_starts = 0`` so the timed calls update (the loop gates updates on it).
# CRM also with bfloat16 matmuls (dqn.matmul_dtype): the cheapest this CPU can run it.
WATER_CASES = (("water-m1", "cpb", "float32"), ("water-m1", "crm", "float32"),
               ("water-m1", "crm", "bfloat16"))


def water_options(matmul_dtype: str) -> dict:
    return {"learner": "ddqn", "dqn": {"dueling": True, "head_hidden": [256],
                                       "learning_starts": 0, "matmul_dtype": matmul_dtype}}


def plan(opts: common.Options) -> dict:
    return {"seeds": opts.extra.get("seeds") or opts.pick((1,), (1, 5)),
            # Several CPU devices in one process hang at random under jaxlib 0.10.2 (see
            # rmjax/train/processes.py); ``--device-counts 1,2`` still measures them.
            "devices": opts.extra.get("device_counts") or (1,),
            "repeats": opts.pick(3, 5),
            "learners": opts.pick((), tuple(lr for _, _, lr in LEARNER_CASES))
            if opts.extra.get("learners") is None else opts.extra["learners"],
            "water": opts.pick(False, True) if opts.extra.get("water") is None
            else opts.extra["water"]}


def training_case(opts: common.Options, env: str, algo: str, seeds: int, repeats: int,
                  learner: str | None = None, options: dict | None = None) -> dict:
    """One case; ``learner`` None is the task's own (the case name then leaves it out);
    ``options``: further config overrides (``learner`` among them names the case)."""
    from rmjax.train.loop import make_train

    extra = dict(options or {})
    if learner is not None:
        extra["learner"] = learner
    learner = extra.get("learner")
    config = common.train_config(env, algo, seeds, iterations=ITERATIONS[env], **extra)
    trainer = make_train(config)
    m = common.measure_chunk(trainer, repeats)
    params = {**common.trainer_params(trainer), "devices_available": common.machine()[
        "jax_devices"], "devices_used": m["devices_used"], "task_learner": learner is None}
    common.log(f"training {env} {algo} {trainer.learner.name} seeds={seeds} "
               f"devices={m['devices_used']}/"
               f"{params['devices_available']}: {m['env_steps_per_s']['median']:.0f} steps/s, "
               f"{m['updates_per_s']['median']:.0f} updates/s (compile {m['compile_s']:.1f} s)")
    dtype = (extra.get("dqn") or extra.get("ddpg") or {}).get("matmul_dtype", "float32")
    params["matmul_dtype"] = dtype
    name = (f"{env}/{algo}" + ("" if learner is None else f"/{learner}")
            + ("" if dtype == "float32" else f"/{dtype}"))
    return common.record(opts, f"{name}/seeds={seeds}/devices={params['devices_available']}",
                         params, m)


def training_worker(opts: common.Options) -> list[dict]:
    p = plan(opts)
    envs = [e for e in opts.extra["envs"] if e != "none"]  # --envs none: other cases only
    records = [training_case(opts, env, algo, seeds, p["repeats"])
               for env in envs for algo in ALGOS for seeds in p["seeds"]]
    records += [training_case(opts, env, algo, 1, p["repeats"], learner)
                for env, algo, learner in LEARNER_CASES
                if learner in p["learners"] and env in opts.extra["envs"]]
    if p["water"]:
        records += [training_case(opts, env, algo, 1, p["repeats"],
                                  options=water_options(dtype))
                    for env, algo, dtype in WATER_CASES]
    return records


# -- physics ------------------------------------------------------------------------------------
def physics_functions():
    """``(c_loop, c_rollout, product_case, source)``: the measuring functions of
    ``benchmarks/env_throughput.py`` (one implementation for both benchmarks)."""
    import env_throughput as et

    return et.mujoco_c_loop, et.mujoco_c_rollout, et.product_case, "env_throughput.py"


def physics_worker(opts: common.Options) -> list[dict]:
    c_loop, c_rollout, product_case, source = physics_functions()
    repeats, work = opts.pick(3, 5), opts.pick(256, 2048)
    batches = opts.pick((1,), (1, 32, 256))
    c = c_loop(work, repeats)
    base = c["env_steps_per_s"]["median"]
    common.log(f"physics MuJoCo C loop: {base:.0f} env steps/s (functions of {source})")
    records = [common.record(opts, "mujoco-c/loop/1", {"engine": "mujoco C mj_step loop",
                                                       "num_envs": 1, "threads": 1,
                                                       "source": source}, c)]
    rollout_rates = {}
    for batch in batches[1:]:
        r = c_rollout(batch, 2, work, repeats)
        if r is not None:
            rollout_rates[batch] = r["env_steps_per_s"]["median"]
            r["speedup_vs_mujoco_c"] = rollout_rates[batch] / base
            records.append(common.record(opts, f"mujoco-c/rollout/{batch}", {
                "engine": "mujoco.rollout", "num_envs": batch, "threads": 2, "source": source},
                r))
    for batch in batches:
        m = product_case("swimmer-circle", batch, work, repeats)
        m["speedup_vs_mujoco_c"] = m["env_steps_per_s"]["median"] / base
        if batch in rollout_rates:
            m["speedup_vs_mujoco_rollout"] = m["env_steps_per_s"]["median"] / rollout_rates[batch]
        common.log(f"physics MJX swimmer x{batch} on {m['devices_used']} device(s): "
                   f"{m['env_steps_per_s']['median']:.0f} env steps/s "
                   f"({m['speedup_vs_mujoco_c']:.2f} x the C loop)")
        records.append(common.record(opts, f"mjx/{batch}", {
            "engine": "mjx", "num_envs": batch, "devices_used": m["devices_used"],
            "devices_available": common.machine()["jax_devices"], "source": source,
            "what": "RMProductEnv.step (swimmer + RM), vmapped, jitted scan"}, m))
    return records


def csv(cast):
    return lambda text: tuple(cast(x) for x in text.split(",") if x)


def learner_list(text: str) -> tuple[str, ...]:
    names = () if text.strip() == "none" else csv(str)(text)
    known = {lr for _, _, lr in LEARNER_CASES}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown learner case(s) {unknown}; "
                                         f"expected some of {sorted(known)} or 'none'")
    return names


# -- entry point --------------------------------------------------------------------------------
def main(argv=None) -> None:
    started = time.perf_counter()

    def extend(parser):
        parser.add_argument("--physics", action="store_true",
                            help="run the physics benchmark (MJX vs MuJoCo C) instead")
        parser.add_argument("--envs", type=csv(str), default=ENVS,
                            help="comma-separated tasks (default: %(default)s; 'none': only "
                                 "the --learners and --water cases)")
        parser.add_argument("--seeds", type=csv(int), default=None,
                            help="comma-separated seed counts (default 1,5; quick 1), e.g. "
                                 "2,6 to see two devices used")
        parser.add_argument("--device-counts", type=csv(int), default=None,
                            help="JAX CPU device counts, one process each (default 1; two "
                                 "devices in one process can hang under jaxlib 0.10.2)")
        parser.add_argument("--water", action=argparse.BooleanOptionalAction, default=None,
                            help="the water round robin's DDQN cases (WATER_CASES; default: "
                                 "in full mode)")
        parser.add_argument("--learners", type=learner_list, default=None,
                            help="learners of LEARNER_CASES to run (default: all in full "
                                 "mode, none in quick mode; 'none' for none), e.g. td3,sac")

    opts = common.parse_args("training", __doc__, extend, argv)
    if opts.extra["physics"]:
        opts.name = "physics"
        common.configure(devices=opts.devices, cache_dir=opts.cache_dir)
        common.finish(opts, physics_worker(opts), started)
        return
    if opts.worker_out is not None:
        common.configure(devices=opts.devices, cache_dir=opts.cache_dir)
        common.finish(opts, training_worker(opts), started)
        return
    records = []
    for devices in plan(opts)["devices"]:
        args = [*common.forwarded_args(opts), "--envs", ",".join(opts.extra["envs"])]
        if opts.extra["seeds"]:
            args += ["--seeds", ",".join(map(str, opts.extra["seeds"]))]
        if opts.extra["learners"] is not None:
            args += ["--learners", ",".join(opts.extra["learners"]) or "none"]
        if opts.extra["water"] is not None:
            args += ["--water" if opts.extra["water"] else "--no-water"]
        records += common.run_worker("bench_training.py", args, devices=devices,
                                     cache_dir=opts.cache_dir)
    common.finish(opts, records, started, notes={
        "timed_call": {env: f"{n} learner iterations" for env, n in ITERATIONS.items()},
        "devices": "seeds are sharded over the largest device count dividing them"})


if __name__ == "__main__":
    main()
