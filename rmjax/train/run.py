"""The host loop: run the jitted chunks, evaluate, record metrics, checkpoint, resume.

``train(config, ...)`` is the library entry point. It never prints: progress goes to an
optional ``progress_fn(dict)`` (the CLI draws a progress bar from it). With ``out_dir`` it
checkpoints after every chunk and resumes from the last checkpoint when one exists.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from rmjax.envs.grid_oracle import reference_rates
from rmjax.errors import UserError
from rmjax.store import checkpoint
from rmjax.train.config import TrainConfig
from rmjax.train.loop import Trainer, make_train


class TrainingDiverged(UserError):
    """NaN or inf in the learner's parameters; the last good checkpoint is kept."""


@dataclasses.dataclass
class TrainResult:
    config: TrainConfig
    rows: list[dict]  # one per seed and evaluation point
    summary: dict
    carry: Any
    resumed_from_chunk: int
    # one per seed and chunk: the learner's diagnostics (learner_rows_for_chunk)
    learner_rows: list[dict] = dataclasses.field(default_factory=list)


def seed_keys(config: TrainConfig) -> jax.Array:
    return jnp.stack([jax.random.PRNGKey(config.seed + i) for i in range(config.seeds)])


# Per-task parts of a round robin's reward per step (f32[seeds, tasks]), from the loop's
# summary and evaluation: read by the normalisation; the training ones are also written as
# one column per task (TASK_COLUMNS), for the report's normalise = "best".
PARTS_KEYS = ("reward_per_step_parts", "eval_reward_per_step_parts",
              "best_reward_per_step_parts")
# parts key -> the column of task k (rmjax.report.markdown reads them back)
TASK_COLUMNS = {"reward_per_step_parts": "reward_per_step_share_t{}",
                "best_reward_per_step_parts": "best_reward_per_step_t{}"}


def normalized_metrics(row: dict, parts: dict, reference: dict) -> dict:
    """``normalized_reward_per_step`` (training, by the epsilon-greedy optimum, SPEC 2.3 b)
    and ``normalized_eval_reward_per_step`` (greedy, by the greedy optimum, a) of one metric
    row. For a round robin, ``parts`` holds each task's share of the row's mean reward per
    step (:data:`PARTS_KEYS`): every episode is divided by its own task's optimum and then
    averaged, as the original code's export does (``export_results.py``: episode ``i``'s
    reward per step over ``optimal_rewards[i % n]``). A single task divides the mean."""
    out = {}
    for metric, ref in (("reward_per_step", "epsilon_reward_per_step"),
                        ("eval_reward_per_step", "optimal_reward_per_step")):
        shares = parts.get(f"{metric}_parts")
        if shares is not None:
            value = float(np.sum(np.asarray(shares, np.float64)
                                 / np.asarray(reference[f"task_{ref}"], np.float64)))
        else:
            value = row[metric] / reference[ref]
        out[f"normalized_{metric}"] = value
    return out


def _rows_for_chunk(config, steps, summary, evals, elapsed, reference) -> list[dict]:
    rows = []
    summary = dict(jax.device_get(summary))
    evals = dict(jax.device_get(evals))
    parts = {k: d.pop(k) for d in (summary, evals) for k in list(d) if k in PARTS_KEYS}
    for i in range(config.seeds):
        row = {"seed": config.seed + i, "step": int(steps)}
        for k, v in summary.items():
            if k == "learner_finite":
                continue
            val = np.asarray(v[i]).item()
            row[k] = int(val) if isinstance(val, (bool, np.bool_)) else val
        for k, v in evals.items():
            row[k] = float(np.asarray(v[i]))
        if reference is not None:
            row.update(normalized_metrics(row, {k: v[i] for k, v in parts.items()},
                                          reference))
        for key, column in TASK_COLUMNS.items():
            if key in parts:
                row.update({column.format(t): float(x)
                            for t, x in enumerate(np.asarray(parts[key][i]))})
        row["wall_time_s"] = elapsed
        rows.append(row)
    return rows


def learner_rows_for_chunk(config, steps, diagnostics) -> list[dict]:
    """``{seed, step, <diagnostic>...}`` per seed from a chunk's learner diagnostics
    (:func:`rmjax.train.drivers.chunk_diagnostics`; NaN: no update in the chunk)."""
    diagnostics = jax.device_get(diagnostics)
    return [{"seed": config.seed + i, "step": int(steps),
             **{k: float(np.asarray(v[i])) for k, v in sorted(diagnostics.items())}}
            for i in range(config.seeds)]


def train(config: TrainConfig, keys: jax.Array | None = None, *,
          out_dir: str | None = None,
          progress_fn: Callable[[dict], None] | None = None,
          trainer: Trainer | None = None,
          stop_after_chunks: int | None = None) -> TrainResult:
    """Train ``config.seeds`` seeds in parallel; see the module docstring.

    ``stop_after_chunks`` ends the call early (as if killed) after that many chunks in this
    call; the checkpoint lets a later call resume.
    """
    trainer = trainer or make_train(config)
    keys = seed_keys(config) if keys is None else keys
    num_seeds = keys.shape[0]
    init, chunk, evaluate, summarize, sharding = trainer.batched(num_seeds)
    schedule = trainer.schedule
    reference = reference_rates(trainer.env)

    carry = init(jax.device_put(keys, sharding))
    rows: list[dict] = []
    learner_rows: list[dict] = []
    start_chunk = 0
    elapsed_before = 0.0
    if out_dir is not None and checkpoint.exists(out_dir):
        host_carry, progress = checkpoint.restore(out_dir, carry)
        # each leaf on the fresh carry's own sharding: the chunk program compiled for a fresh
        # start then serves the resumed run too (the seed axis's NamedSharding is a different
        # jit cache key on one device, so resuming used to compile every program again)
        carry = jax.tree.map(lambda h, c: jax.device_put(h, c.sharding), host_carry, carry)
        rows = progress["rows"]
        learner_rows = progress.get("learner_rows", [])  # none in older checkpoints
        start_chunk = progress["chunks_done"]
        elapsed_before = progress.get("wall_time_s", 0.0)

    t0 = time.perf_counter()
    chunks_this_call = 0
    for c in range(start_chunk, schedule.num_chunks):
        if stop_after_chunks is not None and chunks_this_call >= stop_after_chunks:
            break
        carry, diagnostics = chunk(carry)
        if config.eval_episodes > 0:
            eval_keys = jax.vmap(lambda k: jax.random.fold_in(k, c))(keys)
            evals = evaluate(carry, jax.device_put(eval_keys, sharding))
        else:  # no evaluation (saves compiling and running the greedy episodes)
            evals = {k: np.full(num_seeds, np.nan) for k in
                     ("eval_return", "eval_reward_per_step", "eval_length")}
        summary = summarize(carry)
        finite = np.asarray(jax.device_get(summary["learner_finite"]))
        if not finite.all():
            bad = [config.seed + int(i) for i in np.flatnonzero(~finite)]
            if out_dir is not None and checkpoint.exists(out_dir):
                kept = f"the last good checkpoint in {out_dir} was kept"
            else:
                kept = "no checkpoint had been written yet"
            raise TrainingDiverged(
                f"training diverged: NaN/inf in the learner parameters of seed(s) {bad} during "
                f"chunk {c + 1}/{schedule.num_chunks}; {kept}")
        steps = (c + 1) * schedule.steps_per_chunk
        elapsed = elapsed_before + time.perf_counter() - t0
        new_rows = _rows_for_chunk(config, steps, summary, evals, elapsed, reference)
        rows.extend(new_rows)
        new_learner_rows = learner_rows_for_chunk(config, steps, diagnostics)
        learner_rows.extend(new_learner_rows)
        chunks_this_call += 1
        if out_dir is not None:
            checkpoint.save(out_dir, carry, {"rows": rows, "chunks_done": c + 1,
                                             "wall_time_s": elapsed,
                                             "learner_rows": learner_rows})
        if progress_fn is not None:
            progress_fn({"rows_so_far": rows, "config": config,
                         "chunk": c + 1, "num_chunks": schedule.num_chunks, "step": steps,
                         "total_steps": schedule.total_steps, "elapsed_s": elapsed,
                         "rows": new_rows, "learner_rows_so_far": learner_rows,
                         "learner_rows": new_learner_rows})
    summary = summarize_rows(rows, config)
    summary["chunks_done"] = start_chunk + chunks_this_call
    summary["num_chunks"] = schedule.num_chunks
    summary["complete"] = summary["chunks_done"] == schedule.num_chunks
    return TrainResult(config, rows, summary, carry, start_chunk, learner_rows)


def summarize_rows(rows: list[dict], config: TrainConfig) -> dict:
    """Final-point statistics over seeds (median and quartiles of the last row per seed)."""
    if not rows:
        return {"complete": False}
    last_step = max(r["step"] for r in rows)
    last = [r for r in rows if r["step"] == last_step]
    out: dict[str, Any] = {"env": config.env, "algo": config.algo, "seeds": config.seeds,
                           "steps": last_step, "wall_time_s": max(r["wall_time_s"] for r in rows)}
    keys = [k for k in last[0] if k not in ("seed", "step", "wall_time_s")]
    for k in keys:
        vals = np.array([r[k] for r in last], dtype=float)
        vals = vals[np.isfinite(vals)]
        if vals.size == 0:
            continue
        q25, q50, q75 = np.percentile(vals, [25, 50, 75])
        out[k] = {"median": float(q50), "q25": float(q25), "q75": float(q75),
                  "mean": float(vals.mean())}
    return out
