"""DDPG on the MJX swimmer through the whole loop: determinism and resume (MJX data in the
checkpoint), with tiny networks and a short schedule so it compiles once and runs fast."""

from __future__ import annotations

import numpy as np
import pytest

from rmjax.train.config import merge, resolve_config
from rmjax.train.defaults import task_defaults
from rmjax.train.loop import make_train
from rmjax.train.run import train


@pytest.fixture(scope="module")
def swimmer_trainer():
    cfg = resolve_config(merge(task_defaults("swimmer-circle"), {
        "env": "swimmer-circle", "algo": "crm", "seeds": 2, "steps": 120,
        "steps_per_iteration": 20, "updates_per_iteration": 4, "eval_points": 3,
        # No greedy evaluation: it would compile a second MJX program (the sweep tests and
        # `make sweep` cover evaluation on the swimmer).
        "eval_episodes": 0,
        "replay_capacity": 1000, "ddpg": {"hidden": [16, 16], "batch_size": 8},
    }))
    return cfg, make_train(cfg)


def strip_time(rows):
    """Rows without wall time, NaN made comparable (NaN != NaN)."""
    return [{k: ("nan" if v != v else v) for k, v in r.items() if k != "wall_time_s"}
            for r in rows]


@pytest.mark.slow
def test_swimmer_crm_resume_equals_uninterrupted(tmp_path, swimmer_trainer):
    cfg, trainer = swimmer_trainer
    whole = train(cfg, trainer=trainer)
    assert [r["step"] for r in whole.rows] == [40, 40, 80, 80, 120, 120]
    assert all(np.isnan(r["eval_return"]) for r in whole.rows)
    assert all(np.isfinite(r["episode_return"]) or r["episodes"] == 0 for r in whole.rows)
    again = train(cfg, trainer=trainer)
    assert strip_time(again.rows) == strip_time(whole.rows)

    train(cfg, trainer=trainer, out_dir=str(tmp_path), stop_after_chunks=2)
    resumed = train(cfg, trainer=trainer, out_dir=str(tmp_path))
    assert resumed.resumed_from_chunk == 2
    assert strip_time(resumed.rows) == strip_time(whole.rows)
    # The parameters after resuming are bit-identical too, not just the metrics.
    import jax

    for a, b in zip(jax.tree.leaves(whole.carry.learner.learner.actor_params),
                    jax.tree.leaves(resumed.carry.learner.learner.actor_params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
