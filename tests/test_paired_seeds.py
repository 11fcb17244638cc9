"""experiments/paired_seeds.py: two runs' seeds side by side at one step."""

import importlib.util
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("paired_seeds", ROOT / "experiments" / "paired_seeds.py")
paired_seeds = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(paired_seeds)


def _run(path: pathlib.Path, offset: float) -> pathlib.Path:
    path.mkdir()
    metrics = ["seed,step,reward_per_step,eval_reward_per_step,bonus,env_terminations"]
    learner = ["seed,step,q_mean,td_loss"]
    for seed in (0, 1):
        for step in (10, 20, 30):
            metrics.append(f"{seed},{step},{offset + seed + step / 100},0.5,{step // 10},0")
            learner.append(f"{seed},{step},{-step},{offset + step}")
    (path / "metrics.csv").write_text("\n".join(metrics) + "\n")
    (path / "learner.csv").write_text("\n".join(learner) + "\n")
    return path


def test_each_seed_at_the_last_point_not_after_the_step(tmp_path):
    a, b = _run(tmp_path / "a", 0.0), _run(tmp_path / "b", 100.0)
    lines = paired_seeds.table([a, b], ["x", "y"], step=25).splitlines()
    assert lines[0].startswith("| seed | x reward_per_step |") and "y td_loss" in lines[0]
    rows = {line.split(" | ")[0]: line.split(" | ") for line in lines[2:]}
    assert sorted(rows) == ["| 0", "| 1"]
    # seed 1 at step 20: x's reward 1.2, bonus 2, td 20; y's reward 101.2, td 120
    assert rows["| 1"][1:7] == ["1.2", "0.5", "2", "0", "-20", "20"]
    assert rows["| 1"][7] == "101.2" and rows["| 1"][12].rstrip(" |") == "120"


def test_a_directory_without_results_is_a_one_line_error(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match=r"empty/metrics.csv: no such file"):
        paired_seeds.table([tmp_path / "empty", tmp_path / "empty"], ["a", "b"], step=1)


def test_a_missing_column_names_the_file(tmp_path):
    run = _run(tmp_path / "a", 0.0)
    (run / "learner.csv").write_text("seed,step,q_mean\n0,10,1.0\n")
    with pytest.raises(SystemExit, match=r"a/learner.csv: no column\(s\) td_loss"):
        paired_seeds.table([run, run], ["a", "b"], step=10)
