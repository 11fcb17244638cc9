"""``rmjax train ENV --algo ... --seeds N --steps S --out DIR [--set key=value ...]``.

``ENV`` is a registered task (``rmjax env list``) or a user task's import path,
``package.module:function`` or ``path/to/file.py:function`` (see docs/tasks.md).
"""

from __future__ import annotations

import json
import math
import pathlib
import re

import click
import numpy as np

from rmjax.cli import cli
from rmjax.train.compile_cache import enable_compilation_cache
from rmjax.cli.layout import layout_options, resolve_processes
from rmjax.cli.outdir import output_errors, prepare_output_dir
from rmjax.cli.precision import slow_bfloat16_warning
from rmjax.agents import registry as learner_registry
from rmjax.train.config import ALGOS, parse_set_options


class LearnerChoice(click.Choice):
    """The registered learner names when the command runs (a learner registered after this
    module was imported, by a plugin or a test, is a valid ``--learner``)."""

    def __init__(self):
        super().__init__(())

    @property
    def choices(self):
        return learner_registry.names()

    @choices.setter
    def choices(self, value):
        pass  # click.Choice sets it; the registry is the list


@cli.command("train")
@click.argument("env")
@click.option("--algo", type=click.Choice(ALGOS), default=None,
              help="[default: crm; cpb for the learners CRM does not combine with: on-policy "
                   "(ppo, a2c) and hierarchical (hrm)]")
@click.option("--learner", type=LearnerChoice(), default=None,
              help="learner (default: the task's own, e.g. ddpg for swimmer-circle)")
@click.option("--seeds", type=click.IntRange(min=1), default=1, show_default=True)
@click.option("--steps", type=click.IntRange(min=1), default=None,
              help="environment steps per seed (default: the task's default)")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None,
              help="output directory (default results/train/<env>-<algo>)")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="override a config key, e.g. --set ddpg.actor_lr=1e-3 (repeatable)")
@layout_options
@click.option("--no-progress", is_flag=True, help="no progress bar")
@click.option("--no-tensorboard", is_flag=True,
              help="no TensorBoard event files (DIR/tb/); learner.csv is written anyway")
def train_command(env, algo, learner, seeds, steps, out_dir, overrides, processes, watchdog,
                  no_progress, no_tensorboard):
    """Train ALGO on ENV for several seeds in parallel; write config, metrics and summary.

    ENV: a registered task (rmjax env list) or a user task's import path,
    package.module:function or path/to/file.py:function."""
    import rmjax.envs
    from rmjax.train.drivers import check_algorithm
    from rmjax.train.runner import run_to_dir
    from rmjax.train.defaults import resolve_like_cli

    from rmjax.envs import registry

    enable_compilation_cache()
    registry.check(env)  # an unknown name or a bad import path: a clear error
    # The same resolution as rmjax.run: the task's defaults, then these, then --set.
    config = resolve_like_cli(env, algo=algo, learner=learner, seeds=seeds, steps=steps,
                              overrides=parse_set_options(overrides))
    algo = config.algo  # crm, or cpb for a learner CRM does not fit
    check_algorithm(config)  # e.g. --algo crm with HRM: refused before --out is created
    rmjax.envs.make_task(env, **config.env_options)  # bad options / RM files: a clear error
    warning = slow_bfloat16_warning([config])
    if warning:
        click.echo(warning, err=True)
    suffix = f"-{config.learner}" if config.learner else ""
    slug = re.sub(r"[^A-Za-z0-9._-]+", "-", env).strip("-")  # an import path: no '/', ':'
    out = pathlib.Path(out_dir or f"results/train/{slug}-{algo}{suffix}")
    option = "--out" if out_dir else "the output directory"
    prepare_output_dir(out, option)  # a path under a file, read-only, a full disk: now

    layout = {"processes": resolve_processes(processes), "watchdog_s": watchdog,
              "tensorboard": not no_tensorboard}
    with output_errors(out, option):
        if no_progress:
            result = run_to_dir(config, out, **layout)
        else:
            from rmjax.cli.progress import training_progress

            with training_progress(f"{env} {algo} x{seeds}", config.steps) as progress_fn:
                result = run_to_dir(config, out, progress_fn, **layout)
    text = final_metrics_text(result.rows)
    if text:
        click.echo(text)
    click.echo(json.dumps({"out": str(out), **{k: result.summary[k] for k in
                                             ("steps", "complete") if k in result.summary}}))


# Columns of the final table, in this order where the run has them (metrics.csv's first ones).
FINAL_COLUMNS = ("episodes", "episode_return", "reward_per_step", "eval_return",
                 "eval_reward_per_step", "normalized_reward_per_step",
                 "normalized_eval_reward_per_step")
MAX_SEED_ROWS = 20  # more seeds: the median and quartiles only


def _number(x) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def final_metrics_text(rows: list[dict]) -> str:
    """Each seed's metrics at its last point, then their median (and quartiles), as aligned
    text; ``""`` without rows."""
    last: dict = {}
    for r in rows:
        if r["seed"] not in last or r["step"] >= last[r["seed"]]["step"]:
            last[r["seed"]] = r
    if not last:
        return ""
    cols = [c for c in FINAL_COLUMNS if any(_number(r.get(c)) is not None for r in last.values())]
    table = [["seed", "step", *cols]]
    seeds = sorted(last)
    if len(seeds) <= MAX_SEED_ROWS:
        table += [[str(s), str(last[s]["step"]),
                   *(_fmt(_number(last[s].get(c))) for c in cols)] for s in seeds]
    if len(seeds) > 1:
        for name, q in (("q25", 25), ("median", 50), ("q75", 75)):
            if name != "median" and len(seeds) <= MAX_SEED_ROWS:
                continue
            cells = []
            for c in cols:
                vals = [v for v in (_number(last[s].get(c)) for s in seeds) if v is not None]
                cells.append(_fmt(float(np.percentile(vals, q))) if vals else "-")
            table.append([name, str(max(last[s]["step"] for s in seeds)), *cells])
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
    lines = ["  ".join(cell.rjust(w) if i else cell.ljust(w)
                       for i, (cell, w) in enumerate(zip(row, widths))).rstrip()
             for row in table]
    return f"final metrics ({len(seeds)} seed{'s' if len(seeds) > 1 else ''}):\n" \
        + "\n".join(lines)


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.4g}"
