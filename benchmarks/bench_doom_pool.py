"""ViZDoom host-environment pool: env steps/s at 1, 2 and 4 workers against one game in a
plain loop (issue 11's goal: at least 80% of the single-game rate per core used).

    .venv/bin/python benchmarks/bench_doom_pool.py [--quick] [--scenario basic]
        [--workers 1,2,4] [--envs-per-worker 1,2]

Needs the ``doom`` extra (``make venv-doom``); without it the benchmark writes no record and
says so. Cases, all with random actions and seed 001's preprocessing (grey 80 x 60, frame
skip 4, 4 stacked frames) and the game-variable labeller:

- ``engine``: the bare engine, ``make_action(buttons, 4)`` and the screen buffer, one game in
  this process (the reference of ViZDoom itself);
- ``single``: one :class:`~rmjax.hostenv.doom.DoomEnv` plus its labeller in a plain loop in
  this process (what a pool worker does per environment);
- ``pool-w{W}-e{E}``: a :class:`~rmjax.hostenv.pool.HostEnvPool` of ``W`` workers with ``E``
  environments each, stepped by the parent (actions in, observations/labels out through the
  shared memory), episodes reset as they end;
- ``train-ddqn-{cpb,crm}``: the whole host training loop (``rmjax.train.host_loop.train_host``,
  what ``rmjax train doom-basic --learner ddqn --algo cpb|crm`` runs): the task's pool (4 games
  in one worker per core), acting, the jitted RM/CRM side, replay and one Double DQN update of batch 32
  (x U rows under CRM) per iteration of 4 env steps, with ``learning_starts`` lowered so that
  every timed chunk updates. Its rate is the median of the chunks' env steps/s after the
  first (which compiles).

Each case runs ``repeats`` windows of ``seconds`` after a warm-up window and reports the
median env steps/s (min/max over the windows), and for the pool ``per_core_efficiency`` =
rate / (single rate x min(W, cores)). Writes ``benchmarks/results/doom_pool.json``.
"""

from __future__ import annotations

import os
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "doom_pool"


def _extend(parser):
    parser.add_argument("--scenario", default="basic")
    parser.add_argument("--workers", default="1,2,4")
    parser.add_argument("--envs-per-worker", default="1,2")
    parser.add_argument("--seconds", type=float, default=None)
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--train-steps", type=int, default=None,
                        help="env steps of each training case (0: no training cases)")


def _windows(step_fn, seconds: float, repeats: int) -> dict:
    """Steps per second over ``repeats`` windows of about ``seconds`` (after a warm-up)."""
    def window():
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            n += step_fn()
        return n / (time.perf_counter() - t0)

    window()  # warm-up (engine start-up effects, caches)
    rates = sorted(window() for _ in range(repeats))
    return {"median": rates[len(rates) // 2], "min": rates[0], "max": rates[-1],
            "windows": rates}


def main() -> None:
    opts = common.parse_args(NAME, __doc__, _extend)
    common.configure(devices=1, cache_dir=opts.cache_dir)
    started = time.perf_counter()
    try:
        import vizdoom  # noqa: F401
    except ImportError:
        common.log("vizdoom is not installed (make venv-doom): no records")
        common.finish(opts, [], started, {"skipped": "vizdoom not installed"})
        return
    import numpy as np

    from rmjax.hostenv.doom import DoomEnv, DoomLabeller
    from rmjax.hostenv.pool import HostEnvPool

    ex = opts.extra
    scenario = ex["scenario"]
    seconds = ex["seconds"] or opts.pick(1.5, 6.0)
    repeats = ex["repeats"] or opts.pick(2, 3)
    workers = [int(w) for w in ex["workers"].split(",")]
    per_worker = [int(e) for e in ex["envs_per_worker"].split(",")]
    if opts.quick:
        per_worker = per_worker[:1]
    cores = os.cpu_count() or 1
    rng = np.random.default_rng(0)
    records = []
    base = {"scenario": scenario, "frame_skip": 4, "obs": "grey 80x60 x4 stacked",
            "cores": cores, "seconds": seconds, "repeats": repeats}

    # -- the bare engine --------------------------------------------------------------------
    env = DoomEnv(scenario)
    env.reset(seed=0)
    game, buttons = env._game, env._buttons

    def engine_step():
        if game.is_episode_finished():
            game.new_episode()
        game.make_action(buttons[int(rng.integers(len(buttons)))], 4)
        state = game.get_state()
        if state is not None:
            state.screen_buffer  # noqa: B018 (the copy out of the engine is part of a step)
        return 1

    engine = _windows(engine_step, seconds, repeats)
    common.log(f"engine: {engine['median']:.0f} steps/s")
    records.append(common.record(opts, "engine", base, {"env_steps_per_s": engine}))

    # -- one DoomEnv + labeller in a plain loop ---------------------------------------------
    lab = DoomLabeller()
    state = {"info": env.reset(seed=1)[1]}

    def single_step():
        a = int(rng.integers(env.num_actions))
        obs, r, term, trunc, info = env.step(a)
        lab(state["info"], a, r, info)
        state["info"] = env.reset()[1] if (term or trunc) else info
        return 1

    single = _windows(single_step, seconds, repeats)
    env.close()
    common.log(f"single: {single['median']:.0f} steps/s")
    records.append(common.record(opts, "single", base, {"env_steps_per_s": single}))

    # -- the pool ---------------------------------------------------------------------------
    import functools

    for e in per_worker:
        for w in workers:
            n = w * e
            pool = HostEnvPool(functools.partial(DoomEnv, scenario), DoomLabeller(), n,
                               obs_shape=(60 * 80 * 4,), num_workers=w, seed=0)
            try:
                def pool_step():
                    res = pool.step(rng.integers(0, env.num_actions, n))
                    ended = res.terminated | res.truncated
                    if ended.any():
                        pool.reset(ended)
                    return n

                r = _windows(pool_step, seconds, repeats)
            finally:
                pool.close()
            used = min(w, cores)
            eff = r["median"] / (single["median"] * used)
            common.log(f"pool w={w} e={e}: {r['median']:.0f} steps/s "
                       f"({eff:.0%} of the single rate per core used)")
            records.append(common.record(
                opts, f"pool-w{w}-e{e}", {**base, "workers": w, "envs_per_worker": e,
                                          "num_envs": n},
                {"env_steps_per_s": r, "per_core_efficiency": eff,
                 "single_env_steps_per_s": single["median"]}))
    train_steps = ex["train_steps"] if ex["train_steps"] is not None else opts.pick(800, 4000)
    if train_steps:
        records += _training_cases(opts, scenario, train_steps)
    common.finish(opts, records, started, {
        "load_average": os.getloadavg(),
        "note": "per_core_efficiency = pool rate / (single rate x min(workers, cores))"})


def _training_cases(opts, scenario: str, steps: int) -> list[dict]:
    """The whole host training loop, DDQN CPB and CRM (see the module doc)."""
    from rmjax.train.config import merge, resolve_config
    from rmjax.train.defaults import task_defaults
    from rmjax.train.host_loop import train_host

    env = f"doom-{scenario}"
    chunk = max(steps // 8, 100)
    records = []
    for algo in ("cpb", "crm"):
        values = merge(task_defaults(env, "ddqn"), {
            "env": env, "algo": algo, "learner": "ddqn", "steps": steps,
            "eval_every": chunk, "replay_capacity": 10_000,
            "dqn": {"learning_starts": chunk // 2}})
        cfg = resolve_config(values)
        t0 = time.perf_counter()
        result = train_host(cfg)
        wall = time.perf_counter() - t0
        rates = sorted(float(r["env_steps_per_s"]) for r in result.rows[1:])
        if not rates:
            continue
        rate = {"median": rates[len(rates) // 2], "min": rates[0], "max": rates[-1],
                "windows": rates}
        common.log(f"train ddqn {algo}: {rate['median']:.0f} env steps/s "
                   f"({len(rates)} chunks of {chunk} steps after the first)")
        records.append(common.record(
            opts, f"train-ddqn-{algo}",
            {"scenario": scenario, "env": env, "algo": algo, "learner": "ddqn",
             "num_envs": cfg.num_envs, "workers": min(cfg.num_envs, os.cpu_count() or 1),
             "steps": steps,
             "chunk_steps": chunk, "batch_size": cfg.dqn["batch_size"],
             "updates_per_env_step": 1 / cfg.num_envs},
            {"env_steps_per_s": rate, "wall_s": wall,
             "first_chunk_s": float(chunk / max(result.rows[0]["env_steps_per_s"], 1e-9))}))
    return records


if __name__ == "__main__":
    main()
