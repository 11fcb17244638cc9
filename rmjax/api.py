"""The Python face of ``rmjax train``: :func:`run` resolves a config exactly as the CLI does
and returns the learning curve as a DataFrame.

    >>> import rmjax
    >>> res = rmjax.run("office-t3", algo="crm", seeds=10, steps=100_000)
    >>> res.curve.groupby("step").normalized_reward_per_step.median()

Settings are the config's keys as keyword arguments (``eval_points=20``, ``ddpg={"actor_lr":
1e-3}``, ``env_options={"rm": "my.txt"}``), applied over the task's defaults as ``--set`` is.
The run goes into ``out`` (a result-store directory that ``rmjax eval``, ``rmjax plot`` and
:func:`rmjax.results.load` read), or a temporary directory that is removed afterwards.
"""

from __future__ import annotations

import dataclasses
import pathlib
import tempfile
from typing import Any


@dataclasses.dataclass
class RunResult:
    """What :func:`run` returns: the resolved config, the final-point summary over seeds, the
    learning curve (one row per seed and evaluation point, as :func:`rmjax.results.load`),
    and the run directory (``None`` once a temporary one is gone)."""

    config: Any
    summary: dict
    curve: Any
    out: pathlib.Path | None


def run(env: str, *, algo: str | None = None, learner: str | None = None, seeds: int = 1,
        steps: int | None = None, out: str | pathlib.Path | None = None,
        processes: int | None = None, progress_fn=None, **settings) -> RunResult:
    """Train ``env`` as ``rmjax train ENV --algo ALGO --learner L --seeds N --steps S --set
    KEY=VALUE ... [--out OUT]`` would (the same defaults, the same metrics for the same
    settings) and return a :class:`RunResult`. ``processes``: worker processes for the
    seeds (``None``: this process, as ``--processes inline``)."""
    from rmjax.envs import make_task, registry
    from rmjax.report.results import load
    from rmjax.train.runner import run_to_dir
    from rmjax.train.defaults import resolve_like_cli

    registry.check(env)
    config = resolve_like_cli(env, algo=algo, learner=learner, seeds=seeds, steps=steps,
                              overrides=settings, source="rmjax.run")
    make_task(config.env, **config.env_options)  # bad options / RM files: a clear error now

    def go(directory: pathlib.Path) -> RunResult:
        result = run_to_dir(config, directory, progress_fn, processes=processes,
                            tensorboard=out is not None)
        return RunResult(config, result.summary, load(directory), directory)

    if out is not None:
        return go(pathlib.Path(out))
    with tempfile.TemporaryDirectory(prefix="rmjax-run-") as tmp:
        res = go(pathlib.Path(tmp) / "run")
    res.out = None
    return res
