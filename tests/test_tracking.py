"""Tracking (issue 13): the learner's diagnostics per chunk in ``learner.csv`` and TensorBoard
event files of every run, through resume; configs shared with other tests where a compiled
program exists (the golden office and swimmer runs, test_dqn's water run)."""

from __future__ import annotations

import csv
import math

import jax.numpy as jnp
import numpy as np
import pytest

from golden_runs import CASES
from rmjax import store
from rmjax.train.runner import run_to_dir
from rmjax.store.tracking import read_events, read_scalars, seed_dir
from rmjax.train.config import merge, resolve_config
from rmjax.train.defaults import task_defaults
from rmjax.train.drivers import chunk_diagnostics
from test_dqn import water_config

# the golden office-t3/crm run (default tier), so its compiled programs come from the
# persistent cache
OFFICE = CASES["office-t3/crm"]


def office_config(**values):
    return resolve_config(merge(task_defaults("office-t3"), {**OFFICE, **values}))


def read_learner_csv(run_dir):
    with open(run_dir / "learner.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def cell(value: str) -> float:
    return float(value) if value != "" else math.nan


def check_events_match(run_dir, learner_rows, metric_rows, seeds):
    """Every seed's event files hold each learner and metric value once per step."""
    for seed in seeds:
        scalars = read_scalars(seed_dir(run_dir, seed))
        mine = [r for r in learner_rows if int(r["seed"]) == seed]
        for name in mine[0]:
            if name in ("seed", "step"):
                continue
            want = [(int(r["step"]), cell(r[name])) for r in mine if r[name] != ""]
            got = scalars[f"learner/{name}"]
            assert [s for s, _ in got] == [s for s, _ in want], name
            np.testing.assert_allclose([v for _, v in got], [v for _, v in want], rtol=1e-6)
        for name in ("reward_per_step", "episodes"):  # NaN (no episode yet) is left out
            want = [(r["step"], r[name]) for r in metric_rows
                    if r["seed"] == seed and r[name] == r[name]]
            got = scalars.get(f"metrics/{name}", [])
            assert [s for s, _ in got] == [s for s, _ in want], name
            np.testing.assert_allclose([v for _, v in got], [v for _, v in want], rtol=1e-6)
        assert "metrics/wall_time_s" not in scalars


def test_office_run_writes_learner_csv_and_events(tmp_path):
    run = tmp_path / "run"
    result = run_to_dir(office_config(), run)
    rows = read_learner_csv(run)
    assert list(rows[0]) == ["seed", "step", "epsilon", "q_mean", "td_abs_mean"]
    assert [(int(r["seed"]), int(r["step"])) for r in rows] == [
        (s, t) for t in (1000, 2000, 3000) for s in (0, 1)]
    assert all(math.isfinite(cell(r[k])) for r in rows for k in r)
    assert [float(r["epsilon"]) for r in rows] == pytest.approx([0.1] * len(rows))
    # Optimistic init 2.0: Q values fall as the agent learns what the office pays.
    q = [float(r["q_mean"]) for r in rows if r["seed"] == "0"]
    assert q[0] < 2.0 and q[-1] < q[0]
    assert result.learner_rows == [{k: float(v) if k not in ("seed", "step") else int(v)
                                    for k, v in r.items()} for r in rows]
    # metrics.csv keeps its columns (golden runs check the values)
    assert "q_mean" not in (run / "metrics.csv").read_text().splitlines()[0]
    check_events_match(run, rows, result.rows, seeds=(0, 1))
    check_tensorboards_own_reader(run, seeds=(0, 1))


def check_tensorboards_own_reader(run_dir, seeds):
    """TensorBoard's own event reader (the `tb` extra) sees our tags, steps and values."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    for seed in seeds:
        ours = read_scalars(seed_dir(run_dir, seed))
        acc = EventAccumulator(str(seed_dir(run_dir, seed)), size_guidance={"scalars": 0})
        acc.Reload()
        assert sorted(acc.Tags()["scalars"]) == sorted(ours)
        for tag, points in ours.items():
            events = acc.Scalars(tag)
            assert [e.step for e in events] == [s for s, _ in points], tag
            np.testing.assert_allclose([e.value for e in events], [v for _, v in points],
                                       rtol=1e-6)


def test_resume_neither_duplicates_nor_loses_rows(tmp_path):
    whole = run_to_dir(office_config(), tmp_path / "whole", tensorboard=False)
    assert not (tmp_path / "whole" / "tb").exists()
    run = tmp_path / "run"
    first = run_to_dir(office_config(), run, stop_after_chunks=1)
    assert [int(r["step"]) for r in read_learner_csv(run)] == [1000, 1000]
    rest = run_to_dir(office_config(), run)
    assert rest.resumed_from_chunk == 1 and first.learner_rows == rest.learner_rows[:2]
    assert rest.learner_rows == whole.learner_rows
    assert (run / "learner.csv").read_text() == (tmp_path / "whole" / "learner.csv").read_text()
    # Two sessions, two files per seed; the second starts with a purge at the first step and
    # rewrites the history, so TensorBoard shows each point once.
    files = sorted(seed_dir(run, 0).glob("events.out.tfevents.*"))
    assert len(files) == 2
    purges = [e.step for e in read_events(files[1]) if e.HasField("session_log")]
    assert purges == [1000]
    check_events_match(run, read_learner_csv(run), rest.rows, seeds=(0, 1))


def test_chunk_diagnostics_skip_iterations_without_updates():
    metrics = {"loss": jnp.array([jnp.nan, jnp.nan, 1.0, 3.0]),
               "none_yet": jnp.full((4,), jnp.nan)}
    out = chunk_diagnostics(metrics, {"epsilon": jnp.float32(0.5), "loss": 7.0})
    assert float(out["none_yet"]) != float(out["none_yet"])  # NaN: no update in the chunk
    assert float(out["loss"]) == 7.0  # a state value wins a name clash
    assert float(chunk_diagnostics(metrics, {})["loss"]) == 2.0  # mean of the updates only
    assert out["epsilon"].shape == () and out["epsilon"].dtype == jnp.float32


def test_learner_csv_leaves_missing_and_nan_cells_empty():
    text = store.learner_csv([{"seed": 0, "step": 10, "loss": math.nan, "epsilon": 0.5},
                              {"seed": 0, "step": 20, "loss": 1.5}])
    assert text.splitlines() == ["seed,step,epsilon,loss", "0,10,0.5,", "0,20,,1.5"]


@pytest.mark.slow  # heavy compile; `make test-slow`
def test_ddpg_diagnostics_of_the_golden_swimmer_run(tmp_path):
    # swimmer/crm of golden_runs (adaptive parameter noise): its compiled program is reused.
    cfg = resolve_config(merge(task_defaults("swimmer-circle"), CASES["swimmer/crm"]))
    result = run_to_dir(cfg, tmp_path / "run")
    rows = read_learner_csv(tmp_path / "run")
    assert list(rows[0]) == ["seed", "step", "actor_loss", "critic_loss", "param_noise_stddev",
                             "q_mean", "target_mean", "td_loss"]
    assert len(rows) == 2 * 3 and all(math.isfinite(cell(r[k])) for r in rows for k in r)
    # critic loss = TD loss + the L2 penalty
    assert all(float(r["critic_loss"]) >= float(r["td_loss"]) for r in rows)
    assert all(float(r["param_noise_stddev"]) > 0 for r in rows)
    check_events_match(tmp_path / "run", rows, result.rows, seeds=(0, 1))


@pytest.mark.slow
def test_dqn_diagnostics_with_prioritized_replay(tmp_path):
    # test_dqn's prioritized ddqn water run (learning starts at 20 of 40 steps per chunk)
    cfg = water_config("ddqn", replay_mode="rows", dueling=True, prioritized=True,
                       head_hidden=[4])
    run_to_dir(cfg, tmp_path / "run", tensorboard=False)
    rows = read_learner_csv(tmp_path / "run")
    assert list(rows[0]) == ["seed", "step", "epsilon", "loss", "priority_max", "priority_mean",
                             "priority_min", "priority_std", "q_mean", "target_mean",
                             "td_abs_mean"]
    assert all(math.isfinite(cell(r[k])) for r in rows for k in r)
    # linear to 0.01 over the first 10% of the steps, so at 0.01 from the first chunk's end
    assert [float(r["epsilon"]) for r in rows] == pytest.approx([0.01] * len(rows))
    for r in rows:
        assert 0 < float(r["priority_min"]) <= float(r["priority_mean"]) \
            <= float(r["priority_max"])
        assert float(r["priority_std"]) >= 0
