"""Where one DDPG iteration's time goes: physics, RM and CRM rows, replay, updates, noise
adaptation, evaluation and host work, measured by ablation on one single-device process pinned
to one core (as ``rmjax train`` runs each worker).

An iteration is the Baselines schedule: 100 environment steps, then 50 updates of ``U x 64``
rows. Each part is the difference between two compiled variants of the same chunk (the
task's default config, replay capacity 100k, no evaluation), so every number includes what
XLA fuses around it:

- ``collect``: the chunk with ``updates_per_iteration = 0`` and no exploration noise: acting,
  physics, labels, the RM step and its ``step_all`` rows, replay add, normaliser update;
- ``noise``: adaptive parameter noise on top of ``collect``: acting with each env's perturbed
  actor and redrawing it when an episode ends (the stddev adaptation runs with the updates);
- ``updates``: the full chunk minus the ``updates_per_iteration = 0`` chunk with noise: 50
  updates with their replay sampling and CRM expansion, and the noise adaptation;
- ``physics``: the product env's step alone (random actions, 100 steps; from
  ``env_throughput.product_case``), part of ``collect``;
- ``evaluation``: one ``evaluate`` call (the config's greedy episodes, 1000 steps each), per
  evaluation point;
- ``host``: a checkpoint of the whole carry (replay included) and a metrics fetch, per chunk.

Per seed and per env step; a ``seeds`` argument of 4 shows a worker's share of 8 seeds. Cases:
swimmer-circle CRM (1 seed; 1 and 4 in full mode) and, in full mode, cheetah-rm1 CPB and CRM at
2 seeds (a worker's share of the 4 seeds of the cheetah goal); ``--env``/``--algo`` pick one.
"""

from __future__ import annotations

import os
import pathlib
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402

ITERATIONS = 2


def chunk_seconds(env: str, algo: str, seeds: int, repeats: int, **overrides) -> float:
    from rmjax.train.loop import make_train

    config = common.train_config(env, algo, seeds, iterations=ITERATIONS,
                                 eval_episodes=0, **overrides)
    m = common.measure_chunk(make_train(config), repeats)
    return m["chunk_s"]["median"] / (ITERATIONS * 100)


def eval_and_host_seconds(env: str, algo: str, seeds: int,
                          repeats: int) -> tuple[float, float, int]:
    import jax

    from rmjax.store import checkpoint
    from rmjax.train.loop import make_train
    from rmjax.train.run import seed_keys

    config = common.train_config(env, algo, seeds, iterations=ITERATIONS)
    trainer = make_train(config)
    init, chunk, evaluate, summarize, sharding = trainer.batched(seeds)
    carry = common.block(chunk(init(jax.device_put(seed_keys(config), sharding)))[0])
    keys = jax.device_put(seed_keys(config), sharding)
    common.block(evaluate(carry, keys))
    t_eval = common.time_calls(lambda: common.block(evaluate(carry, keys)), repeats)
    with tempfile.TemporaryDirectory() as tmp:
        def host():
            checkpoint.save(tmp, carry, {"rows": []})
            jax.device_get(summarize(carry))

        host()
        t_host = common.time_calls(host, repeats)
    return t_eval["median"], t_host["median"], config.eval_episodes


def main() -> None:
    def extend(p):
        p.add_argument("--seeds", type=int, default=None,
                       help="seeds in the process (default 1; 1 and 4 in full mode)")
        p.add_argument("--env", default=None, help="one task (default: swimmer-circle CRM, "
                                                   "and cheetah-rm1 CPB and CRM in full mode)")
        p.add_argument("--algo", default="crm", help="with --env (default crm)")

    opts = common.parse_args("breakdown", __doc__, extend=extend)
    if hasattr(os, "sched_setaffinity"):  # one core, as a training worker process runs
        os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
    common.configure(devices=1, cache_dir=opts.cache_dir)
    import env_throughput as et

    started = time.perf_counter()
    repeats = opts.pick(3, 5)
    records = []
    seed_counts = [opts.extra["seeds"]] if opts.extra.get("seeds") else opts.pick((1,), (1, 4))
    if opts.extra.get("env"):
        cases = [(opts.extra["env"], opts.extra["algo"], s) for s in seed_counts]
    else:  # cheetah: a worker's share (2) of the 4 seeds of issue 9's cheetah goal
        cases = [("swimmer-circle", "crm", s) for s in seed_counts]
        cases += opts.pick([], [("cheetah-rm1", "cpb", 2), ("cheetah-rm1", "crm", 2)])
    for env, algo, seeds in cases:
        full = chunk_seconds(env, algo, seeds, repeats)
        no_updates = chunk_seconds(env, algo, seeds, repeats, updates_per_iteration=0)
        collect = chunk_seconds(env, algo, seeds, repeats, updates_per_iteration=0,
                                ddpg={"noise": "none"})
        physics = 1.0 / et.product_case(env, seeds, 100 * seeds,
                                        repeats)["env_steps_per_s"]["median"] * seeds
        t_eval, t_host, episodes = eval_and_host_seconds(env, algo, seeds, repeats)
        per_step = {  # seconds per env step of every seed together
            "iteration": full, "collect": collect, "physics": physics,
            "rm_rows_replay_acting": max(collect - physics, 0.0),
            "noise": max(no_updates - collect, 0.0), "updates": max(full - no_updates, 0.0),
        }
        m = {"seconds_per_env_step": per_step,
             "share_of_iteration": {k: v / full for k, v in per_step.items()},
             "evaluation_call_s": t_eval, "eval_episodes": episodes,
             "host_per_chunk_s": t_host}
        common.log(f"breakdown {env} {algo} seeds={seeds}: " + ", ".join(
            f"{k} {1e3 * v:.3f} ms" for k, v in per_step.items())
            + f"; eval call {t_eval:.2f} s; host {t_host:.2f} s")
        records.append(common.record(opts, f"{env}/{algo}/seeds={seeds}",
                                     {"env": env, "algo": algo, "seeds": seeds,
                                      "iterations": ITERATIONS}, m))
    common.finish(opts, records, started)


if __name__ == "__main__":
    main()
