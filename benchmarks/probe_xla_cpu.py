"""Probes of what XLA CPU does with the learners' operations (not part of ``run_all``).

Three measurements behind the "What limits the learner" notes of docs/performance.md, each on
one core (run it as ``taskset -c 1 python benchmarks/probe_xla_cpu.py``):

- ``matmul_forms``: GFLOP/s of a 256 x 256 x 256 product in the forms a dense layer's
  forward and backward passes use (``x @ W``, ``x^T g``, ``g W^T``), in float32 and with
  bfloat16 operands and float32 accumulation; and ``x^T g`` with the transpose materialised
  (``rmjax.agents.networks.materialised_transpose``, what the bfloat16 weight gradient uses).
- ``ddpg_seeds``: milliseconds per seed-update of the swimmer-shaped DDPG update (2 x 256,
  256 rows) for 1 seed, 4 vmapped seeds and 4 seeds under ``lax.map``, float32 and bfloat16.
- ``conv_nesting``: milliseconds of the Doom DQN update (Nature torso, 64 rows) at the top
  level of a program, inside a ``lax.cond`` and inside a one-trip ``lax.scan``.

Writes ``<results>/xla_cpu_probe.json`` (default ``benchmarks/results``).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import sys
import time

import jax
import jax.numpy as jnp

import rmjax
import rmjax.envs  # noqa: F401  (registers the host tasks the conv probe's defaults come from)

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def median_time(fn, *args, repeats: int = 5, inner: int = 1) -> float:
    out = jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(inner):
            out = fn(*args)
        jax.block_until_ready(out)
        times.append((time.perf_counter() - t) / inner)
    return sorted(times)[len(times) // 2]


def matmul_forms(n: int = 256) -> dict:
    from rmjax.agents.networks import materialised_transpose
    bf = jnp.bfloat16
    k = jax.random.split(jax.random.PRNGKey(0), 3)
    x, g, w = (jax.random.normal(kk, (n, n)) for kk in k)
    flops = 2 * n ** 3

    def bdot(a, b):
        return jnp.matmul(a.astype(bf), b.astype(bf), preferred_element_type=jnp.float32)

    forms = {"float32 x@W": lambda x, w: x @ w, "float32 x^T g": lambda x, g: x.T @ g,
             "float32 g W^T": lambda g, w: g @ w.T, "bfloat16 x@W": bdot,
             "bfloat16 x^T g": lambda x, g: bdot(x.T, g),
             # transposed after the convert, as the VJP does (before it, XLA CPU fails)
             "bfloat16 x^T g (materialised)": lambda x, g: bdot(
                 materialised_transpose(x.astype(bf)), g),
             "bfloat16 g W^T": lambda g, w: bdot(g, w.T)}
    args = {"x@W": (x, w), "x^T g": (x, g), "x^T g (materialised)": (x, g), "g W^T": (g, w)}
    out = {}
    for name, f in forms.items():
        t = median_time(jax.jit(f), *args[name.split(" ", 1)[1]], repeats=7, inner=20)
        out[name] = {"gflop_per_s": flops / t / 1e9}
    return out


def ddpg_seeds(updates: int = 20) -> dict:
    from bench_learner import ACTIONS, HIDDEN, OBS, RM_STATES, swimmer_rows

    from rmjax.agents import ddpg

    out = {}
    for dtype in ("float32", "bfloat16"):
        cfg = ddpg.DDPGConfig(hidden=HIDDEN, matmul_dtype=dtype)
        for seeds, mode in ((1, "vmap"), (4, "vmap"), (4, "lax.map")):
            keys = jax.random.split(jax.random.PRNGKey(0), seeds)
            state = jax.vmap(lambda k: ddpg.init(k, cfg, OBS + RM_STATES, ACTIONS))(keys)
            batches = jax.vmap(lambda k: swimmer_rows(k, 256))(keys)

            def many(s, b):
                return jax.lax.scan(lambda s, _: (ddpg.update(s, b, None)[0], None), s, None,
                                    length=updates)[0]

            f = (jax.vmap(many) if mode == "vmap"
                 else lambda s, b: jax.lax.map(lambda sb: many(*sb), (s, b)))
            t = median_time(jax.jit(f), state, batches)
            out[f"{dtype} {seeds} seeds {mode}"] = {"ms_per_seed_update":
                                                    1e3 * t / updates / seeds}
    return out


def conv_nesting(rows: int = 64) -> dict:
    from rmjax.agents import dqn
    from rmjax.agents.base import Transition
    from rmjax.hostenv.tasks import DOOM_DQN

    cfg = dqn.DQNConfig.from_options(dict(DOOM_DQN, double=True))
    net = dqn.make_network(cfg, 3)
    d = 60 * 80 * 4 + 2
    state = dqn.init(jax.random.PRNGKey(0), cfg, d, 3)
    k = jax.random.split(jax.random.PRNGKey(1), 2)
    batch = Transition(obs=jax.random.randint(k[0], (rows, d), 0, 255).astype(jnp.uint8),
                       action=jnp.zeros((rows,), jnp.int32), reward=jnp.zeros((rows,)),
                       next_obs=jax.random.randint(k[1], (rows, d), 0, 255).astype(jnp.uint8),
                       terminal=jnp.zeros((rows,), bool))

    def top(s, b):
        return dqn.update(s, b, cfg, net)[0]

    def in_cond(s, b):
        return jax.lax.cond(s.updates >= 0, lambda s: top(s, b), lambda s: s, s)

    def in_scan(s, b):
        return jax.lax.scan(lambda c, _: (top(c, b), None), s, None, length=1)[0]

    return {name: {"ms_per_update": 1e3 * median_time(jax.jit(f), state, batch)}
            for name, f in (("top level", top), ("inside cond", in_cond),
                            ("inside one-trip scan", in_scan))}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=pathlib.Path, default=HERE / "results")
    args = parser.parse_args(argv)
    doc = {"benchmark": "xla_cpu_probe", "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
           "machine": {"processor": platform.processor(), "python": platform.python_version(),
                       "jax": jax.__version__, "rmjax": getattr(rmjax, "__version__", "")}}
    for name, probe in (("matmul_forms", matmul_forms), ("ddpg_seeds", ddpg_seeds),
                        ("conv_nesting", conv_nesting)):
        doc[name] = probe()
        print(name, json.dumps(doc[name], indent=1), file=sys.stderr, flush=True)
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / "xla_cpu_probe.json").write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
