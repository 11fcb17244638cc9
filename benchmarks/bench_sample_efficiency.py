"""Sample efficiency, CPB against CRM: environment steps until a learning milestone.

Runs ``rmjax.train.run.train(config)`` and reads its rows (one per seed and evaluation point):

- swimmer-circle (DDPG): steps to the first lap (the ``laps`` count becomes positive) and to a
  running reward per step >= ``SWIMMER_THRESHOLD`` (``reward_per_step``, the mean over the last
  ``stats_window`` training episodes; one lap per 1000-step episode is about 1.0). Rows every
  200 steps. The greedy evaluation episode is skipped (it is not needed for these metrics and
  would cost a 1000-step episode per row); the chunk is the one ``bench_training`` times,
  so its compiled program is shared through the persistent cache. The budget is short
  (the paper's CRM runs first succeed around 100k steps, hours on a CPU): a milestone not
  reached is reported as censored at the budget.
- office-t3 (tabular Q-learning): steps until the greedy policy is optimal
  (``normalized_eval_reward_per_step >= 1``), evaluated every 1000 steps, 100k steps.

Per algorithm: the median over seeds (censored seeds count as never; the median is ``null``
when half or more never got there), the seeds that got there, and the final row's values.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import statistics
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402

ALGOS = ("cpb", "crm")
SWIMMER_THRESHOLD = 1.0  # running reward per step
SWIMMER_CHUNK_ITERATIONS = 2  # = bench_training's timed chunk (shared compiled program)
OFFICE_EVERY = 1000  # steps between greedy evaluations
OPTIMAL = 1.0 - 1e-6


def plan(opts: common.Options) -> dict:
    return {"swimmer_seeds": 1, "swimmer_steps": opts.pick(2_000, 12_000),
            "office_seeds": opts.pick(3, 10), "office_steps": 100_000}


def first_step(rows: list[dict], seed: int, condition) -> int | None:
    for row in sorted((r for r in rows if r["seed"] == seed), key=lambda r: r["step"]):
        if condition(row):
            return int(row["step"])
    return None


def censored_median(values: list[int | None]) -> float | None:
    """Median with ``None`` (never reached) as +inf; ``None`` if that median is infinite."""
    med = statistics.median([math.inf if v is None else v for v in values])
    return None if math.isinf(med) else float(med)


def milestones(rows: list[dict], seeds: list[int], conditions: dict) -> dict:
    out = {}
    for name, cond in conditions.items():
        per_seed = [first_step(rows, s, cond) for s in seeds]
        out[name] = {"median_steps": censored_median(per_seed), "per_seed": per_seed,
                     "reached": sum(v is not None for v in per_seed), "seeds": len(seeds)}
    return out


def final_values(rows: list[dict], keys: tuple[str, ...]) -> dict:
    last = max(r["step"] for r in rows)
    out = {}
    for k in keys:
        vals = [r[k] for r in rows if r["step"] == last and k in r and r[k] == r[k]]
        out[k] = statistics.median(vals) if vals else None
    return out


def without_evaluation(trainer):
    """The trainer with a no-op greedy evaluation (and its own jit cache)."""
    fields = {f.name for f in dataclasses.fields(trainer) if f.init}
    fresh = {"_batched": {}} if "_batched" in fields else {}
    return dataclasses.replace(trainer, evaluate=lambda carry, key: {}, **fresh)


def swimmer(opts: common.Options, algo: str, p: dict) -> dict:
    from rmjax.train.loop import make_train
    from rmjax.train.run import train

    chunks = max(1, p["swimmer_steps"] // (100 * SWIMMER_CHUNK_ITERATIONS))
    config = common.train_config("swimmer-circle", algo, p["swimmer_seeds"],
                                 iterations=SWIMMER_CHUNK_ITERATIONS * chunks)
    config = config.model_copy(update={"eval_points": chunks})
    trainer = without_evaluation(make_train(config))
    with common.Stopwatch() as t:
        result = train(config, trainer=trainer)
    seeds = sorted({r["seed"] for r in result.rows})
    m = milestones(result.rows, seeds, {
        "first_lap": lambda r: r.get("laps", 0) > 0,
        f"reward_per_step>={SWIMMER_THRESHOLD:g}":
            lambda r: r["reward_per_step"] >= SWIMMER_THRESHOLD,
    })
    m["final"] = final_values(result.rows, ("laps", "reward_per_step", "episodes", "killed"))
    m["wall_time_s"] = t.seconds
    params = {"env": "swimmer-circle", "algo": algo, "seeds": len(seeds),
              "steps": result.rows[-1]["step"], "row_every_steps": trainer.schedule.steps_per_chunk,
              "threshold_reward_per_step": SWIMMER_THRESHOLD, "evaluation": "skipped"}
    common.log(f"sample efficiency swimmer {algo}: first lap {m['first_lap']['median_steps']}, "
               f"final laps {m['final']['laps']} ({t.seconds:.0f} s)")
    return common.record(opts, f"swimmer-circle/{algo}", params, m)


def office(opts: common.Options, algo: str, p: dict) -> dict:
    from rmjax.train.run import train

    steps = p["office_steps"]
    config = common.train_config("office-t3", algo, p["office_seeds"], iterations=steps)
    config = config.model_copy(update={"eval_points": steps // OFFICE_EVERY})
    with common.Stopwatch() as t:
        result = train(config)
    seeds = sorted({r["seed"] for r in result.rows})
    m = milestones(result.rows, seeds, {
        "optimal_greedy": lambda r: r["normalized_eval_reward_per_step"] >= OPTIMAL,
        "normalized_reward_per_step>=0.9": lambda r: r["normalized_reward_per_step"] >= 0.9,
    })
    m["final"] = final_values(result.rows, ("normalized_eval_reward_per_step",
                                            "normalized_reward_per_step"))
    m["wall_time_s"] = t.seconds
    params = {"env": "office-t3", "algo": algo, "seeds": len(seeds), "steps": steps,
              "row_every_steps": OFFICE_EVERY}
    common.log(f"sample efficiency office-t3 {algo}: optimal at "
               f"{m['optimal_greedy']['median_steps']} ({t.seconds:.0f} s)")
    return common.record(opts, f"office-t3/{algo}", params, m)


def main(argv=None) -> None:
    started = time.perf_counter()
    opts = common.parse_args("sample_efficiency", __doc__, argv=argv)
    common.configure(devices=opts.devices, cache_dir=opts.cache_dir)
    p = plan(opts)
    records = [office(opts, a, p) for a in ALGOS] + [swimmer(opts, a, p) for a in ALGOS]
    common.finish(opts, records, started, notes={
        "censored": "median_steps null = half or more seeds never reached it within the budget",
        **{k: v for k, v in p.items()}})


if __name__ == "__main__":
    main()
