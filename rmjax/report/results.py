"""Results as data: every run of an experiment directory in one tidy pandas DataFrame.

``load(exp_dir)`` reads each run directory's ``config.json`` and ``metrics.csv`` (the layout of
:mod:`rmjax.store`) and returns one row per run, seed and evaluation point, with the
columns ``run, env, algo, learner, seed, step`` first, then what the run was trained on
(``rm``: the RM files' names, or the built-ins' names; ``rm_hash``: their SHA-256;
``env_options``: the task options as JSON), then every metric. A single run directory
(``rmjax train --out DIR``) loads too, and so does an fsspec URL (``s3://bucket/prefix/exp``,
read directly from the bucket, :mod:`rmjax.storage`). Its public name is ``rmjax.results.load``.

    >>> import rmjax.results
    >>> df = rmjax.results.load("results/cpu")
    >>> df.groupby(["env", "algo", "step"]).reward_per_step.median()
"""

from __future__ import annotations

import json
import pathlib

from rmjax.errors import UserError
from rmjax.train import inputs

ID_COLUMNS = ["run", "env", "algo", "learner", "seed", "step"]
INPUT_COLUMNS = ["rm", "rm_hash", "env_options"]


def load(exp_dir: str | pathlib.Path):
    """One DataFrame of every run's metrics under ``exp_dir`` (see the module doc)."""
    import pandas as pd

    from rmjax.report.markdown import collect_runs
    from rmjax import store
    from rmjax.train.defaults import default_learner

    from rmjax import storage

    path = storage.path(exp_dir)
    if not path.is_dir():
        raise UserError(f"{path}: no such results directory")
    if (path / "config.json").is_file():  # one run directory
        record = json.loads((path / "config.json").read_text())
        runs = [(path.name, record, store.read_metrics(path))]
    else:
        runs = [(r.name, r.record, r.metrics) for r in collect_runs(path)]
    frames = []
    for name, record, metrics in runs:
        if metrics is None or metrics.empty:
            continue
        cfg = record.get("config", {})
        env = cfg.get("env", "?")
        learner = cfg.get("learner")
        if not learner:
            try:
                learner = default_learner(env)
            except UserError:
                learner = None
        df = metrics.copy()
        rm_name, rm_hash = inputs.rm_identity(record, record.get("inputs"))
        df.insert(0, "env_options", json.dumps(cfg.get("env_options") or {}, sort_keys=True))
        df.insert(0, "rm_hash", rm_hash)
        df.insert(0, "rm", rm_name)
        df.insert(0, "learner", learner)
        df.insert(0, "algo", cfg.get("algo"))
        df.insert(0, "env", env)
        df.insert(0, "run", name)
        frames.append(df)
    if not frames:
        raise UserError(f"{path}: no runs with results (expected <run>/config.json and "
                        "<run>/metrics.csv)")
    out = pd.concat(frames, ignore_index=True)
    rest = [c for c in out.columns if c not in ID_COLUMNS + INPUT_COLUMNS]
    return out[ID_COLUMNS + INPUT_COLUMNS + rest]
