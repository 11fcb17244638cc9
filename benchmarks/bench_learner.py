"""Learner efficiency: DDPG updates/s and the fraction of the machine's float32 matmul peak.

The learner alone (``rmjax.agents.ddpg.update``, no environment or replay), with the swimmer's
shapes: network input 10 + 4 (observation ++ one-hot RM state), 2 actions, actor and critic
2 x 256 ReLU, at batch 64 (CPB, and CRM without scaling) and 256 (CRM with the original
code's ``U * 64`` scaling, U = 4). One timed call is a ``lax.scan`` of 50 updates on a fixed
batch (one DDPG iteration's worth), after compiling and one warm-up call; one JAX device.

FLOPs per update are counted analytically over the dense layers (2 * rows * in * out per
matmul): the target ``Q'(s', mu'(s'))``; the critic loss forward and its backward (weight
gradients of every layer, input gradients of all but the first); the actor loss forward
through actor and critic, the critic's input gradients (every layer, down to the action) and
the actor's backward. Elementwise work (activations, Adam, the L2 penalty, soft updates) is
left out, so the fraction is a slight underestimate.

Precision: each batch runs in float32 and with ``matmul_dtype="bfloat16"`` (bfloat16 matmul
operands, float32 accumulation, parameters and optimiser; ``rmjax.agents.networks``). Both are
measured in float32-equivalent FLOPs against the float32 peak.

Layouts: one process on the whole machine (XLA's intra-op threads on every core), and one
process per core, pinned, all running at once (what ``rmjax train`` does with seeds: one
worker process per core). In the second the per-core rates are summed, and the peak is the sum
of the per-core peaks measured by the same processes at the same time.

Peak: the best median rate of square float32 ``jnp.matmul`` (1024, 2048, and 4096 in full
mode), measured in the same process before and after the learner (the load of a shared machine
drifts); also the rate of a matmul of the learner's own hidden-layer
shape (``rows x 256 @ 256 x 256``), the best a layer of that size can do here.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import os
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402

OBS, RM_STATES, ACTIONS, HIDDEN = 10, 4, 2, (256, 256)
UPDATES_PER_CALL = 50
BATCHES = (64, 256)
MATMUL_DTYPES = ("float32", "bfloat16")


def layer_dims(inputs: int, hidden: tuple[int, ...], outputs: int) -> list[tuple[int, int]]:
    sizes = [inputs, *hidden, outputs]
    return list(zip(sizes[:-1], sizes[1:]))


def ddpg_update_flops(rows: int, obs: int, actions: int, hidden=HIDDEN) -> int:
    """Matmul FLOPs of one DDPG update on ``rows`` rows (see the module docstring)."""
    def total(dims, skip_first=False):
        return sum(2 * rows * i * o for n, (i, o) in enumerate(dims) if not (skip_first and n == 0))

    actor = layer_dims(obs, hidden, actions)
    critic = layer_dims(obs + actions, hidden, 1)
    target = total(actor) + total(critic)
    critic_loss = total(critic) + total(critic) + total(critic, skip_first=True)
    actor_loss = (total(actor) + total(critic) + total(critic)  # forward, critic input grads
                  + total(actor) + total(actor, skip_first=True))  # actor weight + input grads
    return target + critic_loss + actor_loss


def matmul_rate(shape_a, shape_b, repeats: int, dtype: str = "float32") -> dict:
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.PRNGKey(0), shape_a, dtype)
    b = jax.random.normal(jax.random.PRNGKey(1), shape_b, dtype)
    fn = jax.jit(jnp.matmul).lower(a, b).compile()
    common.block(fn(a, b))
    t = common.time_calls(lambda: common.block(fn(a, b)), repeats)
    flops = 2 * shape_a[0] * shape_a[1] * shape_b[1]
    return {"shape": [list(shape_a), list(shape_b)], "call_s": t,
            "flops_per_s": common.rate(flops, t)}


def swimmer_rows(key, batch: int):
    """A random batch of ``batch`` network-input rows of the swimmer's shapes."""
    import jax
    import jax.numpy as jnp

    from rmjax.experience import network_transition
    from rmjax.experience.rows import Batch

    k = jax.random.split(key, 4)
    rows = Batch(obs_env=jax.random.normal(k[0], (batch, OBS)),
                 rm_state=jax.random.randint(k[1], (batch,), 0, RM_STATES),
                 action=jax.random.uniform(k[2], (batch, ACTIONS), minval=-1, maxval=1),
                 reward=jnp.zeros((batch,)), next_obs_env=jax.random.normal(k[3], (batch, OBS)),
                 next_rm_state=jax.random.randint(k[1], (batch,), 0, RM_STATES),
                 terminal=jnp.zeros((batch,), bool))
    return network_transition(rows, RM_STATES)


def update_rate(batch: int, repeats: int, matmul_dtype: str = "float32") -> dict:
    import jax

    from rmjax.agents import ddpg

    key = jax.random.PRNGKey(0)
    state = ddpg.init(key, ddpg.DDPGConfig(hidden=HIDDEN, matmul_dtype=matmul_dtype),
                      OBS + RM_STATES, ACTIONS)
    rows = swimmer_rows(key, batch)

    def many(state, keys):
        return jax.lax.scan(lambda s, kk: (ddpg.update(s, rows, kk)[0], None),
                            state, keys)[0]

    keys = jax.random.split(key, UPDATES_PER_CALL)
    with common.Stopwatch() as t_compile:
        fn = jax.jit(many).lower(state, keys).compile()
    box = {"state": common.block(fn(state, keys))}

    def call():
        box["state"] = common.block(fn(box["state"], keys))

    t = common.time_calls(call, repeats)
    flops = ddpg_update_flops(batch, OBS + RM_STATES, ACTIONS)
    return {"compile_s": t_compile.seconds, "call_s": t, "updates_per_call": UPDATES_PER_CALL,
            "updates_per_s": common.rate(UPDATES_PER_CALL, t),
            "rows_per_s": common.rate(UPDATES_PER_CALL * batch, t),
            "flops_per_update": flops,
            "flops_per_s": common.rate(UPDATES_PER_CALL * flops, t)}


def peak_rates(opts: common.Options, repeats: int) -> list[dict]:
    return [matmul_rate((n, n), (n, n), repeats) for n in opts.pick((1024, 2048),
                                                                   (1024, 2048, 4096))]


def worker(opts: common.Options) -> list[dict]:
    repeats = opts.pick(3, 7)
    before = peak_rates(opts, repeats)
    updates = []
    for batch in BATCHES:
        layer = matmul_rate((batch, HIDDEN[0]), (HIDDEN[0], HIDDEN[1]), repeats)
        for dtype in MATMUL_DTYPES:
            m = update_rate(batch, repeats, dtype)
            m["layer_matmul_flops_per_s"] = layer["flops_per_s"]
            m["fraction_of_layer_matmul"] = (m["flops_per_s"]["median"]
                                             / layer["flops_per_s"]["median"])
            updates.append((batch, dtype, m))
    after = peak_rates(opts, repeats)  # measured on both sides: the machine's load drifts
    peak = max(p["flops_per_s"]["median"] for p in before + after)
    common.log(f"learner: matmul peak {peak / 1e9:.1f} GFLOP/s")
    records = [common.record(opts, f"matmul/{p['shape'][0][0]}/{when}",
                             {"kind": "peak matmul", "when": when}, p)
               for when, ps in (("before", before), ("after", after)) for p in ps]
    f32 = {batch: m["updates_per_s"]["median"] for batch, dtype, m in updates
           if dtype == "float32"}
    for batch, dtype, m in updates:
        m["peak_flops_per_s"] = peak
        m["fraction_of_peak"] = m["flops_per_s"]["median"] / peak
        m["speedup_over_float32"] = m["updates_per_s"]["median"] / f32[batch]
        common.log(f"learner batch {batch} {dtype}: {m['updates_per_s']['median']:.0f} "
                   f"updates/s, {m['flops_per_s']['median'] / 1e9:.1f} GFLOP/s = "
                   f"{100 * m['fraction_of_peak']:.0f}% of the float32 peak")
        records.append(common.record(
            opts, f"ddpg/batch={batch}/{dtype}",
            {"kind": "ddpg update", "batch_rows": batch, "matmul_dtype": dtype,
             "hidden": list(HIDDEN), "network_input": OBS + RM_STATES, "actions": ACTIONS}, m))
    return records


def per_core_records(opts: common.Options) -> list[dict]:
    """Run :func:`worker` in one pinned process per core, all at once; their records, tagged
    with the core."""
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if len(cores) < 2:
        common.log("learner: one core only, no per-core layout")
        return []
    args = [*common.forwarded_args(opts), "--devices", "1"]
    with concurrent.futures.ThreadPoolExecutor(len(cores)) as pool:
        futures = [pool.submit(common.run_worker, "bench_learner.py",
                               [*args, "--pin-core", str(core)]) for core in cores]
        per_core = [f.result() for f in futures]
    records = []
    for core, recs in zip(cores, per_core):
        for r in recs:
            r["case"] += f"/core={core}"
            r["params"].update(layout="process per core", core=core, cores=len(cores))
            records.append(r)
    return records


def main(argv=None) -> None:
    started = time.perf_counter()
    opts = common.parse_args("learner", __doc__, argv=argv, extend=lambda p: p.add_argument(
        "--pin-core", type=int, default=None, help=argparse.SUPPRESS))
    pin = opts.extra.get("pin_core")
    if pin is not None:
        os.sched_setaffinity(0, {pin})  # before JAX sizes its thread pools
    records = per_core_records(opts) if opts.worker_out is None else []
    common.configure(devices=opts.devices or 1, cache_dir=opts.cache_dir)
    own = worker(opts)
    if pin is None:
        for r in own:
            r["params"]["layout"] = "one process"
    common.finish(opts, own + records, started, notes={
        "flops": "analytic, dense-layer matmuls only (see bench_learner.py)"})


if __name__ == "__main__":
    main()
