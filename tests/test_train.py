"""The training loop: learning on office, determinism, resume, divergence, the CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from rmjax.errors import UserError
from rmjax.train.runner import run_to_dir
from rmjax.store import checkpoint
from rmjax.train.config import merge, resolve_config
from rmjax.train.defaults import task_defaults
from rmjax.train.loop import make_train
from rmjax.train.run import TrainingDiverged, seed_keys, train

from conftest import run_main


def office_config(**values):
    env = values.pop("env", "office-t3")
    return resolve_config(merge(task_defaults(env), {"env": env, **values}))


def steps_to_optimum(rows, seeds) -> float:
    """Median over seeds of the first step whose greedy policy is optimal (inf if never)."""
    df = pd.DataFrame(rows)
    firsts = []
    for seed in seeds:
        d = df[(df.seed == seed) & (df.normalized_eval_reward_per_step >= 1.0 - 1e-4)]
        firsts.append(d.step.min() if len(d) else np.inf)
    return float(np.median(firsts))


@pytest.fixture(scope="module")
def office_t3_runs():
    out = {}
    # 36k steps in chunks of 2,000: every CRM seed is optimal by 24k-26k (median 26k), no CPB
    # seed within 60k (measured 2026-12-24); SPEC 2.3's CPB takes about 67k.
    for algo in ("crm", "cpb"):
        cfg = office_config(algo=algo, seeds=10, steps=36_000, eval_points=18)
        out[algo] = train(cfg)
    return out


def test_office_t3_crm_reaches_optimum_before_cpb(office_t3_runs):
    crm, cpb = office_t3_runs["crm"], office_t3_runs["cpb"]
    seeds = range(10)
    crm_steps = steps_to_optimum(crm.rows, seeds)
    cpb_steps = steps_to_optimum(cpb.rows, seeds)
    # The median CRM greedy policy is optimal before the end of the 3.6e4 steps...
    assert crm_steps <= 32_000, crm_steps
    final = pd.DataFrame(crm.rows).query("step == step.max()")
    assert np.median(final.normalized_eval_reward_per_step) == pytest.approx(1.0, rel=1e-4)
    # ... and sooner than CPB's (SPEC 2.3: about 25k vs 67k steps; inf: not within 3.6e4).
    assert crm_steps < cpb_steps, (crm_steps, cpb_steps)
    assert crm.summary["complete"] and crm.summary["steps"] == 36_000


def test_office_metrics_are_normalised_by_the_oracle(office_t3_runs):
    from rmjax.envs.grid_oracle import office_oracle

    oracle = office_oracle("office-t3")
    for row in office_t3_runs["crm"].rows[-10:]:
        assert row["normalized_eval_reward_per_step"] == pytest.approx(
            row["eval_reward_per_step"] / oracle.optimal_reward_per_step)
        assert row["normalized_reward_per_step"] == pytest.approx(
            row["reward_per_step"] / oracle.epsilon_reward_per_step)


@pytest.fixture(scope="module")
def small_office_trainer():
    # chunks of 1,000 steps over 2 seeds: the office programs of test_api and the CLI run below
    cfg = office_config(algo="crm", seeds=2, steps=4_000, eval_points=4)
    return cfg, make_train(cfg)


def strip_time(rows):
    """Rows without wall time, NaN made comparable (NaN != NaN)."""
    return [{k: ("nan" if v != v else v) for k, v in r.items() if k != "wall_time_s"}
            for r in rows]


def test_identical_reruns(small_office_trainer):
    cfg, trainer = small_office_trainer
    a = train(cfg, trainer=trainer)
    b = train(cfg, trainer=trainer)
    assert strip_time(a.rows) == strip_time(b.rows)
    assert len(a.rows) == 2 * 4


def test_resume_equals_uninterrupted(tmp_path, small_office_trainer):
    cfg, trainer = small_office_trainer
    whole = train(cfg, trainer=trainer)
    part = train(cfg, trainer=trainer, out_dir=str(tmp_path), stop_after_chunks=1)
    assert not part.summary["complete"] and checkpoint.exists(tmp_path)
    rest = train(cfg, trainer=trainer, out_dir=str(tmp_path))
    assert rest.resumed_from_chunk == 1 and rest.summary["complete"]
    assert strip_time(rest.rows) == strip_time(whole.rows)


def test_divergence_stops_and_keeps_the_last_good_checkpoint(tmp_path, small_office_trainer):
    cfg, trainer = small_office_trainer
    # A fresh run that diverges in its first chunk stops with a clear message, writing nothing.
    bad = office_config(algo="crm", seeds=2, steps=4_000, eval_points=4,
                        qlearning={"init_value": float("inf")})
    with pytest.raises(TrainingDiverged, match=r"NaN/inf.*seed\(s\) \[0, 1\].*no checkpoint"):
        train(bad, out_dir=str(tmp_path / "fresh"))
    assert not checkpoint.exists(tmp_path / "fresh")

    # A run that diverges later keeps the checkpoint of its last good chunk. The learning rate
    # is part of the carry (scalar hyperparameters are array leaves), so poison it there.
    train(cfg, trainer=trainer, out_dir=str(tmp_path), stop_after_chunks=1)
    template = trainer.batched(2)[0](seed_keys(cfg))
    carry, progress = checkpoint.restore(tmp_path, template)
    carry = carry._replace(learner=carry.learner.replace(
        config=carry.learner.config.replace(lr=np.full(2, np.nan, np.float32))))
    checkpoint.save(tmp_path, carry, progress)
    before = (tmp_path / checkpoint.CHECKPOINT_NAME).read_bytes()
    with pytest.raises(TrainingDiverged, match="chunk 2/4.*last good checkpoint"):
        train(cfg, trainer=trainer, out_dir=str(tmp_path))
    assert (tmp_path / checkpoint.CHECKPOINT_NAME).read_bytes() == before


@pytest.mark.slow
def test_checkpoint_from_another_config_is_refused(tmp_path, small_office_trainer):
    cfg, trainer = small_office_trainer
    train(cfg, trainer=trainer, out_dir=str(tmp_path), stop_after_chunks=1)
    other = office_config(env="office-t1", algo="crm", seeds=2, steps=4_000, eval_points=4)
    with pytest.raises(UserError, match="another config"):
        train(other, out_dir=str(tmp_path))


def test_config_errors_name_the_key():
    with pytest.raises(UserError, match="unknown key 'bogus'.*valid keys: .*algo"):
        resolve_config({"env": "office-t3", "bogus": 1})
    with pytest.raises(UserError, match="key 'seeds'"):
        resolve_config({"env": "office-t3", "seeds": 0})
    with pytest.raises(UserError, match="unknown key 'qlearning.alpha'.*qlearning.lr"):
        make_train(office_config(qlearning={"alpha": 0.1}))
    with pytest.raises(UserError, match="ddpg"):
        make_train(office_config(ddpg={"actor_lr": 0.1}))


def rmjax_cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "rmjax", *args], capture_output=True,
                          text=True, timeout=300, **kw)


def test_train_cli_writes_config_metrics_summary(tmp_path):
    # Also the CLI's run over worker processes (merged with test_processes' CLI test: one run):
    # two seeds per worker in chunks of 1,000 steps, the programs of test_api's run and of
    # small_office_trainer, which the persistent cache then holds.
    out = tmp_path / "run"
    proc = rmjax_cli("train", "office-t3", "--algo", "crm", "--seeds", "3", "--steps", "2000",
                     "--processes", "2", "--out", str(out), "--set", "eval_points=2",
                     "--no-progress")
    assert proc.returncode == 0, proc.stderr
    record = json.loads((out / "config.json").read_text())
    assert record["config"]["algo"] == "crm" and record["config"]["seeds"] == 3
    assert record["versions"]["jax"] and "git_commit" in record
    assert record["learner"]["name"] == "qlearning" and record["schedule"]["num_chunks"] == 2
    metrics = pd.read_csv(out / "metrics.csv")
    for col in ("seed", "step", "episodes", "episode_return", "reward_per_step", "eval_return",
                "normalized_reward_per_step", "normalized_eval_reward_per_step"):
        assert col in metrics.columns
    assert sorted(metrics.seed.unique()) == [0, 1, 2] and metrics.step.max() == 2000
    assert len((out / "metrics.csv").read_text().splitlines()) == 1 + 3 * 2  # 3 seeds x 2
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True and summary["processes"] == 2
    # the parent writes the merged learner rows and one event directory per real seed
    learner = (out / "learner.csv").read_text().splitlines()
    assert learner[0] == "seed,step,epsilon,q_mean,td_abs_mean" and len(learner) == 1 + 3 * 2
    assert sorted(p.name for p in (out / "tb").iterdir()) == ["seed_0", "seed_1", "seed_2"]
    # stdout: each seed's final metrics, their median, then the JSON line
    lines = proc.stdout.strip().splitlines()
    assert lines[0] == "final metrics (3 seeds):" and json.loads(lines[-1])["complete"] is True
    header, seed0, seed1, seed2, median = (ln.split() for ln in lines[1:6])
    assert header[:2] == ["seed", "step"] and "reward_per_step" in header
    assert seed0[:2] == ["0", "2000"] and seed1[0] == "1" and seed2[0] == "2"
    assert median[0] == "median"
    for col in ("reward_per_step", "episodes"):
        i = header.index(col)
        assert float(median[i]) == pytest.approx(summary[col]["median"], rel=1e-3)
        last = metrics[metrics.step == 2000].sort_values("seed")[col].tolist()
        assert [float(seed0[i]), float(seed1[i]), float(seed2[i])] == pytest.approx(last,
                                                                                    rel=1e-3)


@pytest.mark.parametrize("args, message", [
    (["--set", "bogus=1"], "unknown key 'bogus'"),
    (["--set", "nokey"], "expected key=value"),
    (["--algo", "xyz"], "Invalid value for '--algo'"),
])
def test_train_cli_user_errors(tmp_path, capsys, args, message):
    # rmjax.cli.main in this process (a CLI process's own stderr: test_cli_badinput)
    code, _, err = run_main(capsys, "train", "office-t3", "--steps", "10", "--out",
                            str(tmp_path / "x"), "--no-progress", *args)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in err


def test_train_cli_unknown_env(tmp_path, capsys):
    code, _, err = run_main(capsys, "train", "no-such-env", "--out", str(tmp_path / "x"))
    assert code == 2 and "office-t3" in err
    assert len(err.strip().splitlines()) == 1


def test_run_dir_with_another_config_is_refused(tmp_path, small_office_trainer):
    cfg, _ = small_office_trainer
    run_to_dir(cfg, tmp_path, stop_after_chunks=1)
    other = office_config(algo="crm", seeds=2, steps=8_000, eval_points=4)
    with pytest.raises(UserError, match="another configuration \\(steps: 4000 there, 8000 now"):
        run_to_dir(other, tmp_path)
    # The same config resumes and completes.
    assert run_to_dir(cfg, tmp_path).summary["complete"]
