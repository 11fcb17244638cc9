"""Experiment files: validation messages and grid expansion (no training)."""

from __future__ import annotations

import pathlib

import pytest

from rmjax.errors import UserError
from rmjax.sweep.experiment import expand_grid, load_experiment

ROOT = pathlib.Path(__file__).resolve().parents[1]

BASE = """
name = "t"
[defaults]
seeds = 2
steps = 2000
[[grid]]
env = "office-t3"
algo = ["cpb", "crm"]
"""


def _write(tmp_path, text: str) -> pathlib.Path:
    path = tmp_path / "exp.toml"
    path.write_text(text)
    return path


def _error(tmp_path, text: str) -> str:
    path = _write(tmp_path, text)
    with pytest.raises(UserError) as info:
        load_experiment(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert str(path) in msg
    return msg


@pytest.mark.parametrize("name", sorted(p.stem for p in (ROOT / "experiments").glob("*.toml")))
def test_shipped_experiments_load(name):
    exp = load_experiment(ROOT / "experiments" / f"{name}.toml")
    assert exp.name == name
    assert exp.runs and len({r.name for r in exp.runs}) == len(exp.runs)


def test_shipped_protocols():
    swim = load_experiment(ROOT / "experiments" / "swimmer_circle.toml")
    assert [r.name for r in swim.runs] == ["swimmer-circle__cpb", "swimmer-circle__crm"]
    assert all(r.config.seeds == 5 and r.config.steps == 3_000_000 for r in swim.runs)
    office = load_experiment(ROOT / "experiments" / "office.toml")
    assert len(office.runs) == 8
    assert all(r.config.seeds == 60 and r.config.steps == 100_000 for r in office.runs)
    rr = office.run("office__crm").config
    assert rr.stats_window == 400 and office.run("office-t3__crm").config.stats_window == 100
    cheetah = load_experiment(ROOT / "experiments" / "cheetah_rm.toml")
    assert {r.config.algo for r in cheetah.runs} == {"cpb", "crm", "rs"}
    assert all(r.config.seeds == 20 for r in cheetah.runs)
    # the original's export: the cheetah's curves average the last 100 episodes, whatever
    # the learner (the continuous learners' own default, the swimmer's, is 10)
    assert {r.config.stats_window for r in cheetah.runs} == {100}
    from rmjax.train.defaults import task_defaults
    for learner in ("ddpg", "td3", "sac", "hrm", None):
        assert task_defaults("cheetah-rm2", learner)["stats_window"] == 100, learner
    assert {r.config.stats_window for r in swim.runs} == {10}
    cpu = load_experiment(ROOT / "experiments" / "cpu.toml")
    assert {r.name for r in office.runs} <= {r.name for r in cpu.runs}
    assert cpu.report.metric_for("office") == "normalized_reward_per_step"
    assert cpu.report.metric_for("swimmer-circle") == "reward_per_step"
    assert cpu.report.threshold_for("office-t3") == 0.9


def test_grid_expansion_and_names(tmp_path):
    exp = load_experiment(_write(tmp_path, """
name = "g"
[defaults]
steps = 1000
ddpg = { hidden = [64, 64] }
[[grid]]
env = ["office-t3", "office-t1"]
algo = ["cpb", "crm"]
qlearning.lr = [0.5, 0.1]
seeds = 3
[[grid]]
env = "swimmer-circle"
algo = "crm"
ddpg.actor_lr = 0.001
tag = "fast"
"""))
    names = [r.name for r in exp.runs]
    assert len(names) == 2 * 2 * 2 + 1
    assert names[0] == "office-t3__cpb__qlearning.lr=0.5"
    assert "office-t1__crm__qlearning.lr=0.1" in names
    assert names[-1] == "swimmer-circle__crm__fast"
    swim = exp.runs[-1].config
    # [defaults] merged under the grid point, lists there not expanded
    assert swim.ddpg["hidden"] == [64, 64] and swim.ddpg["actor_lr"] == 0.001
    assert swim.steps == 1000 and swim.steps_per_iteration == 100  # task defaults underneath
    lr = exp.run("office-t1__crm__qlearning.lr=0.1").config
    assert lr.qlearning == {"lr": 0.1} and lr.seeds == 3 and lr.eval_points == 50
    assert exp.select(["office-t1__*"]) == [r for r in exp.runs if r.name.startswith("office-t1")]


def test_expand_grid_product():
    points = expand_grid({"env": "e", "algo": ["a", "b"], "ddpg": {"tau": [1, 2, 3]}})
    assert len(points) == 6
    assert points[0] == ({"env": "e", "algo": "a", "ddpg": {"tau": 1}}, ["ddpg.tau=1"])


def test_unknown_top_level_key(tmp_path):
    msg = _error(tmp_path, "grids = 3\n" + BASE)
    assert "unknown key 'grids'" in msg and "valid keys: defaults, description, grid" in msg


def test_unknown_key_in_grid(tmp_path):
    msg = _error(tmp_path, BASE.replace('algo = ["cpb", "crm"]', 'algo = ["cpb"]\nstep = 5'))
    assert "[[grid]] #1: unknown key 'step'" in msg and "steps" in msg and "seeds" in msg


def test_unknown_key_in_defaults(tmp_path):
    msg = _error(tmp_path, BASE.replace("seeds = 2", "seedz = 2"))
    assert "[defaults]: unknown key 'seedz'" in msg and "valid keys:" in msg


def test_unknown_learner_key(tmp_path):
    msg = _error(tmp_path, BASE.replace("steps = 2000", "steps = 2000\nddpg.bad = 1"))
    assert "unknown key 'ddpg.bad'" in msg and "actor_lr" in msg and "critic_lr" in msg
    msg = _error(tmp_path, BASE + "qlearning.alpha = [0.1, 0.2]\n")
    assert "[[grid]] #1: unknown key 'qlearning.alpha'" in msg and "epsilon" in msg


def test_learner_table_for_the_wrong_learner(tmp_path):
    msg = _error(tmp_path, BASE + "ddpg.tau = 0.1\n")
    assert "'ddpg' is set but env 'office-t3' uses qlearning" in msg
    # from [defaults] it only applies to the runs whose learner it names
    exp = load_experiment(_write(tmp_path, BASE.replace("steps = 2000", "ddpg.tau = 0.1")))
    assert all(r.config.ddpg == {} for r in exp.runs)


def test_wrong_type(tmp_path):
    msg = _error(tmp_path, BASE.replace("steps = 2000", 'steps = "many"'))
    assert "key 'steps'" in msg and "integer" in msg and "'many'" in msg
    msg = _error(tmp_path, BASE.replace('algo = ["cpb", "crm"]', 'algo = ["cpb", "dqn"]'))
    assert "key 'algo'" in msg and "'dqn'" in msg


def test_bad_report_and_env(tmp_path):
    msg = _error(tmp_path, BASE + "[report]\nmetrc = 'x'\n")
    from rmjax.sweep.experiment import ReportSpec

    assert "[report]: unknown key 'metrc'" in msg
    assert f"(valid keys: {', '.join(sorted(ReportSpec.model_fields))})" in msg
    assert "metric, " in msg and "swimmer_path, threshold" in msg
    assert "normalise" in msg and "reference" in msg and "window" in msg
    msg = _error(tmp_path, BASE + "[report]\nthreshold = 'high'\n")
    assert "[report]: key 'threshold'" in msg
    msg = _error(tmp_path, BASE.replace('env = "office-t3"', 'env = "office-t9"'))
    assert "unknown env 'office-t9'" in msg and "office-t3" in msg


def test_structure_errors(tmp_path):
    assert "missing [[grid]]" in _error(tmp_path, 'name = "x"\n[defaults]\nseeds = 1\n')
    assert "missing required key 'env'" in _error(tmp_path, '[[grid]]\nalgo = "crm"\n')
    assert "empty list" in _error(tmp_path, '[[grid]]\nenv = "office-t3"\nalgo = []\n')
    dup = '[[grid]]\nenv = "office-t3"\n[[grid]]\nenv = "office-t3"\nseeds = 3\n'
    assert "also produced by [[grid]] #1" in _error(tmp_path, dup)
    assert "not a valid directory name" in _error(tmp_path, BASE.replace('name = "t"', 'name = "a/b"'))
    msg = _error(tmp_path, "name = \n")
    assert msg.startswith(f"{tmp_path / 'exp.toml'}:1:")  # TOML syntax error with position


def test_cli_error_is_one_line(tmp_path, capsys):
    from rmjax.cli import main

    path = _write(tmp_path, BASE + "[report]\nmetrc = 'x'\n")
    with pytest.raises(SystemExit) as info:
        main(["sweep", str(path), "--results", str(tmp_path / "r")])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rmjax: error: ") and "\n" not in err and "metrc" in err
    assert not (tmp_path / "r").exists()


def test_cli_list(tmp_path, capsys):
    from rmjax.cli import main

    with pytest.raises(SystemExit) as info:
        main(["sweep", str(_write(tmp_path, BASE)), "--results", str(tmp_path), "--list"])
    assert info.value.code == 0
    out = capsys.readouterr().out.splitlines()
    assert out == ["office-t3__cpb\tnew\t2 seeds x 2,000 steps",
                   "office-t3__crm\tnew\t2 seeds x 2,000 steps"]


def test_algo_defaults_to_crm_or_cpb_by_learner(tmp_path):
    from rmjax.train.defaults import default_algo

    # CRM does not combine with on-policy (PPO) or hierarchical (HRM) learners: cpb for them.
    assert default_algo("swimmer-circle") == "crm"  # its own learner, ddpg
    assert default_algo("swimmer-circle", "ppo") == "cpb"
    assert default_algo("office-t3", "hrm") == "cpb"
    assert default_algo("office-t3", "qlearning") == "crm"
    exp = load_experiment(_write(tmp_path, """
name = "d"
[[grid]]
env = "office-t3"
learner = ["qlearning", "hrm"]
"""))
    assert {r.config.learner: r.config.algo for r in exp.runs} == {"qlearning": "crm",
                                                                   "hrm": "cpb"}
