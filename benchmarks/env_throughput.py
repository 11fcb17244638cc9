"""Environment throughput: product-env steps/s (env x RM, auto-reset, CRM info) per task.

    .venv/bin/python benchmarks/env_throughput.py [--quick] [--envs a,b] [--batch-sizes 1,16]

Cases: each task (swimmer-circle, cheetah-rm1, office-t3; quick: swimmer-circle, office-t3)
at batch sizes 1, 16 and 256 (quick: 1, 16) of vmapped ``RMProductEnv.step``, in a fresh
process with one JAX CPU device and one with two (``RMJAX_CPU_DEVICES``); with two devices the
batch axis is sharded over both (``jax.sharding.NamedSharding``), a batch of 1 runs on one
device (records say ``devices_used``). Reference line: MuJoCo C on the same swimmer model and
solver settings, a single-thread ``mj_step`` loop and ``mujoco.rollout`` with one and two
threads at the same batch sizes.

Timed: a jitted ``lax.scan`` of ``steps`` product steps (random actions precomputed,
``steps = max(4, work // batch)`` so every call does about ``work`` env steps), after an
explicit lower + compile (reported as ``trace_s`` / ``compile_s``: never inside the
throughput) and one untimed warm-up call; the median, min and max over ``repeats`` calls.
The persistent compilation cache is not used here, so ``compile_s`` is a cold compile.

Writes ``benchmarks/results/env_throughput.json`` (``--results`` to change the directory)
with the machine record (device, CPU model, core count, library versions, git commit) and
the date. ``bench_records(quick)`` hands the stored records to the ``physics`` benchmark of
``run_all.py`` (measuring a quick set first when none are stored).
"""

from __future__ import annotations

import json
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "env_throughput"
ENVS = ("swimmer-circle", "cheetah-rm1", "office-t3")
QUICK_ENVS = ("swimmer-circle", "office-t3")
BATCH_SIZES = (1, 16, 256)
QUICK_BATCH_SIZES = (1, 16)
DEVICE_COUNTS = (1, 2)


def _csv(cast):
    return lambda s: tuple(cast(x) for x in s.split(",") if x)


def plan(opts: common.Options) -> dict:
    return {
        "envs": opts.extra.get("envs") or opts.pick(QUICK_ENVS, ENVS),
        "batch_sizes": opts.extra.get("batch_sizes") or opts.pick(QUICK_BATCH_SIZES,
                                                                  BATCH_SIZES),
        "work": opts.pick(256, 2048),  # env steps per timed call
        "repeats": opts.pick(3, 5),
    }


# -- JAX product envs ---------------------------------------------------------------------------
def product_case(name: str, batch: int, work: int, repeats: int,
                 partition: str = "shard_map") -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    import rmjax.envs

    env = rmjax.envs.make(name)
    devices = jax.devices()
    n_dev = max(d for d in range(1, len(devices) + 1) if batch % d == 0)
    mesh = Mesh(np.array(devices[:n_dev]), ("env",))
    batch_sharding = NamedSharding(mesh, PartitionSpec("env"))
    steps = max(4, work // batch)

    rng = np.random.default_rng(0)
    if getattr(env.unwrapped, "discrete_actions", False):
        n_act = int(getattr(env.unwrapped, "num_actions", 4))
        actions = rng.integers(0, n_act, size=(steps, batch, env.action_size)).astype(np.int32)
    else:
        actions = rng.uniform(-1, 1, size=(steps, batch, env.action_size)).astype(np.float32)
    actions = jax.device_put(actions, NamedSharding(mesh, PartitionSpec(None, "env")))
    keys = jax.device_put(jax.random.split(jax.random.PRNGKey(0), batch), batch_sharding)

    def local_rollout(state, actions):
        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, s.reward

        state, rewards = jax.lax.scan(body, state, actions)
        return state, jnp.sum(rewards, axis=0)

    if partition == "shard_map":
        # Each device runs its own slice: no cross-device reduction inside MJX's vmapped
        # solver while-loops (their "all converged?" test would otherwise span devices).
        rollout = jax.shard_map(local_rollout, mesh=mesh,
                                in_specs=(PartitionSpec("env"), PartitionSpec(None, "env")),
                                out_specs=(PartitionSpec("env"), PartitionSpec("env")),
                                check_vma=False)  # MJX's solver conds are not VMA-typed
    else:
        rollout = local_rollout

    with common.Stopwatch() as t_reset_compile:
        reset = jax.jit(jax.vmap(env.reset), in_shardings=batch_sharding,
                        out_shardings=batch_sharding).lower(keys).compile()
    state = common.block(reset(keys))
    with common.Stopwatch() as t_trace:
        lowered = jax.jit(rollout, in_shardings=(batch_sharding, actions.sharding),
                          out_shardings=(batch_sharding, batch_sharding)).lower(state, actions)
    with common.Stopwatch() as t_compile:
        fn = lowered.compile()
    box = {"state": state}

    def call():
        box["state"] = common.block(fn(box["state"], actions))[0]

    with common.Stopwatch() as t_first:
        call()
    t = common.time_calls(call, repeats)
    n = steps * batch
    return {"env": name, "batch": batch, "devices_used": n_dev, "partition": partition,
            "steps_per_call": n,
            "scan_steps": steps, "reset_compile_s": t_reset_compile.seconds,
            "trace_s": t_trace.seconds, "compile_s": t_compile.seconds,
            "first_call_s": t_first.seconds, "call_s": t, "env_steps_per_s": common.rate(n, t),
            "env_steps_per_s_per_device": common.rate(n / n_dev, t)}


# -- MuJoCo C reference ---------------------------------------------------------------------------
def mujoco_c_loop(work: int, repeats: int) -> dict:
    """One swimmer, single-thread ``mj_step`` loop (frame skip 4), same model and solver."""
    import mujoco
    import numpy as np

    from rmjax.envs import swimmer

    m = swimmer.load_mj_model()
    d = mujoco.MjData(m)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(work, m.nu))

    def run():
        mujoco.mj_resetData(m, d)
        d.qpos[0:2] = swimmer.START_XY
        for a in actions:
            d.ctrl[:] = a
            for _ in range(swimmer.FRAME_SKIP):
                mujoco.mj_step(m, d)

    run()
    t = common.time_calls(run, repeats)
    return {"engine": "mujoco C mj_step loop", "batch": 1, "threads": 1, "steps_per_call": work,
            "call_s": t, "env_steps_per_s": common.rate(work, t)}


def mujoco_c_rollout(batch: int, threads: int, work: int, repeats: int) -> dict | None:
    """``mujoco.rollout`` of ``batch`` swimmers on ``threads`` threads (one MjData each)."""
    import mujoco
    import numpy as np

    try:
        from mujoco import rollout as mj_rollout
    except ImportError:
        return None
    from rmjax.envs import swimmer

    m = swimmer.load_mj_model()
    datas = [mujoco.MjData(m) for _ in range(threads)]
    steps = max(4, work // batch)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    d = mujoco.MjData(m)
    d.qpos[0:2] = swimmer.START_XY
    s0 = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, s0, spec)
    init = np.tile(s0, (batch, 1))
    ctrl = np.random.default_rng(0).uniform(-1, 1, size=(batch, steps, m.nu))
    ctrl = np.repeat(ctrl, swimmer.FRAME_SKIP, axis=1)  # hold each action for the frame skip
    nstep = steps * swimmer.FRAME_SKIP

    def run():
        mj_rollout.rollout(m, datas if threads > 1 else datas[0], init, ctrl, nstep=nstep)

    run()
    t = common.time_calls(run, repeats)
    n = steps * batch
    return {"engine": "mujoco.rollout", "batch": batch, "threads": threads,
            "steps_per_call": n, "call_s": t, "env_steps_per_s": common.rate(n, t)}


# -- worker / parent ------------------------------------------------------------------------------
def worker(opts: common.Options) -> list[dict]:
    import jax

    p = plan(opts)
    n_dev = len(jax.devices())
    records = []
    if n_dev == 1:  # the MuJoCo C reference, once
        c = mujoco_c_loop(p["work"], p["repeats"])
        common.log(f"{NAME}: MuJoCo C loop {c['env_steps_per_s']['median']:.0f} env steps/s")
        records.append(common.record(opts, "mujoco-c/loop/1", {"engine": "mujoco-c-loop",
                                                               "env": "swimmer", "batch": 1,
                                                               "threads": 1}, c))
        for batch in p["batch_sizes"]:
            for threads in (1, 2):
                r = mujoco_c_rollout(batch, threads, p["work"], p["repeats"])
                if r is None:
                    continue
                common.log(f"{NAME}: mujoco.rollout x{batch} ({threads} threads) "
                           f"{r['env_steps_per_s']['median']:.0f} env steps/s")
                records.append(common.record(
                    opts, f"mujoco-c/rollout/{batch}/{threads}t",
                    {"engine": "mujoco-rollout", "env": "swimmer", "batch": batch,
                     "threads": threads}, r))
    for name in p["envs"]:
        for batch in p["batch_sizes"]:
            parts = ["shard_map"] + (["jit"] if n_dev > 1 and batch % 2 == 0 else [])
            for part in parts:
                m = product_case(name, batch, p["work"], p["repeats"], part)
                common.log(f"{NAME}: {name} x{batch} on {m['devices_used']}/{n_dev} devices "
                           f"({part}): {m['env_steps_per_s']['median']:.0f} env steps/s "
                           f"(compile {m['compile_s']:.1f} s)")
                suffix = "" if part == "shard_map" else "/jit-sharded"
                records.append(common.record(
                    opts, f"{name}/{batch}/{n_dev}dev{suffix}",
                    {"engine": "rmjax-product", "env": name, "batch": batch,
                     "process_devices": n_dev, "partition": part}, m))
    return records


def extend(parser) -> None:
    parser.add_argument("--envs", type=_csv(str), default=None,
                        help=f"comma-separated tasks (default: {','.join(ENVS)}; "
                             f"quick: {','.join(QUICK_ENVS)})")
    parser.add_argument("--batch-sizes", type=_csv(int), default=None,
                        help="comma-separated batch sizes (default: 1,16,256; quick: 1,16)")
    parser.add_argument("--device-counts", type=_csv(int), default=DEVICE_COUNTS,
                        help="JAX CPU device counts, one process each (default: 1,2)")


def _worker_args(opts: common.Options) -> list[str]:
    args = ["--results", str(opts.results)] + (["--quick"] if opts.quick else [])
    for key, flag in (("envs", "--envs"), ("batch_sizes", "--batch-sizes")):
        if opts.extra.get(key):
            args += [flag, ",".join(map(str, opts.extra[key]))]
    return args


def measure(opts: common.Options, started: float) -> list[dict]:
    records = []
    for n in opts.extra.get("device_counts") or DEVICE_COUNTS:
        common.log(f"{NAME}: process with {n} CPU device(s)")
        records += common.run_worker("env_throughput.py", _worker_args(opts), devices=n)
    common.finish(opts, records, started, notes={
        "timed_call": "lax.scan of vmapped RMProductEnv.step, ~work env steps per call",
        "compile": "cold (no persistent cache); excluded from the rates",
        "sharding": "batch axis over the largest device count dividing it",
        "reference": "MuJoCo C on the same swimmer model and solver settings"})
    return records


def main(argv=None) -> None:
    started = time.perf_counter()
    opts = common.parse_args(NAME, __doc__, extend, argv)
    if opts.worker_out is not None:
        import os

        os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
        if opts.devices is not None:
            os.environ["RMJAX_CPU_DEVICES"] = str(opts.devices)
        import rmjax  # noqa: F401  (device count before jax starts; no persistent cache)

        common.finish(opts, worker(opts), started)
        return
    measure(opts, started)


def bench_records(quick: bool) -> list[dict]:
    """The stored records (``results/env_throughput.json``); measures a quick set if none."""
    path = common.RESULTS_DIR / f"{NAME}.json"
    if not path.is_file():
        opts = common.parse_args(NAME, __doc__, extend, ["--quick"] if quick else [])
        measure(opts, time.perf_counter())
    doc = json.loads(path.read_text())
    return [{"case": r["case"], "params": {**r["params"], "measured": r["date"],
                                           "mode": r["mode"]}, "metrics": r["metrics"]}
            for r in doc["records"]]


if __name__ == "__main__":
    main()
