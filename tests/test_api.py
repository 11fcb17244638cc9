"""``rmjax.run``: the Python call resolves as ``rmjax train`` does and gives its metrics."""

from __future__ import annotations

import json

import pandas as pd
import pytest

import rmjax
from rmjax import store

from conftest import run_main


def test_run_gives_the_clis_config_and_metrics(tmp_path, capsys):

    res = rmjax.run("office-t3", algo="crm", seeds=2, steps=2000, eval_points=2,
                    qlearning={"epsilon": 0.2})
    # The task's defaults (the README's old resolve_config call skipped them: stats window 10
    # and 20 evaluation points against the CLI's 100 and 50 on office-t3).
    assert res.config.stats_window == 100 and res.config.eval_points == 2
    assert res.out is None and res.summary["complete"]
    assert set(res.curve["seed"]) == {0, 1} and sorted(set(res.curve["step"])) == [1000, 2000]

    cli = tmp_path / "cli"
    # `rmjax train` through its entry point in this process (a CLI process would spend ~3 s
    # importing; the CLI's own process: test_train.py)
    code, _, err = run_main(capsys, "train", "office-t3", "--algo", "crm", "--seeds", "2",
                            "--steps", "2000", "--set", "eval_points=2", "--set",
                            "qlearning.epsilon=0.2", "--processes", "inline", "--no-progress",
                            "--no-tensorboard", "--out", str(cli))
    assert code == 0, err[-2000:]
    stored = json.loads((cli / "config.json").read_text())["config"]
    assert stored == res.config.model_dump(mode="json")
    theirs = store.read_metrics(cli).drop(columns=["wall_time_s"], errors="ignore")
    ours = res.curve[theirs.columns]
    pd.testing.assert_frame_equal(ours.reset_index(drop=True), theirs.reset_index(drop=True),
                                  check_dtype=False)
