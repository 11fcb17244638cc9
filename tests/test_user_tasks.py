"""A user's own task from the command line and experiment files (issue 13): any task takes any
RM file (``env_options.rm``), user tasks by import path (``examples/line_task.py``), the
registry entries that replace task-name rules."""

from __future__ import annotations

import json
import os
import pathlib
import re
import subprocess
import sys

import pandas as pd
import pytest

import rmjax.envs
from rmjax.envs import registry
from rmjax.errors import UserError
from rmjax.train.defaults import default_learner

from conftest import run_main

ROOT = pathlib.Path(__file__).resolve().parents[1]
LINE = "examples/line_task.py:make_task"
LINE_ABS = f"{ROOT / 'examples' / 'line_task.py'}:make_task"

# Office: reach a, one step left of the start (2, 1); a plant ends the episode.
OFFICE_A = """\
# a user's RM for the office grid: get to a
rm reach_a
props a n
states u0
initial u0
terminal goal
unmatched fall-off           # a plant (n) ends the episode
u0 -> goal : a & !n  reward 1
u0 -> u0   : !a & !n
"""
# Swimmer: quadrant C, then D; the kill zone ends it.
SWIMMER_CD = """\
rm c_then_d
props quad_c quad_d kill_zone
states go_c go_d
initial go_c
terminal done dead
go_c -> dead : kill_zone                reward -100
go_c -> go_d : quad_c & !kill_zone      reward control + 10
go_c -> go_c : !quad_c & !kill_zone     reward control
go_d -> dead : kill_zone                reward -100
go_d -> done : quad_d & !kill_zone      reward 100
go_d -> go_d : !quad_d & !kill_zone     reward control
"""


def one_line_error(capsys, *args: str) -> str:
    code, _, err = run_main(capsys, *args)
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and err.startswith("rmjax: error: "), err
    return err


def _rm(tmp_path, text: str, name: str) -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


# -- any task takes any RM file ---------------------------------------------------------------

def test_every_builtin_task_takes_an_rm_file(tmp_path):
    swim = _rm(tmp_path, SWIMMER_CD, "cd.rm")
    task = rmjax.envs.make_task("swimmer-circle", rm=swim)  # builds, compiles nothing
    assert task.rm.state_names == ("go_c", "go_d") and task.rm.feature_names == ("control",)
    assert swim in task.description
    # A round robin of a user file and a built-in, in either format.
    rr = rmjax.envs.make_task("swimmer-circle", rm=[swim, "swimmer_circle"])
    assert int(rr.rm.initial_states.shape[0]) == 2
    office = rmjax.envs.make_task("office-t3", rm=_rm(tmp_path, OFFICE_A, "a.rm"))
    assert office.rm.state_names == ("u0",) and office.rm.props == ("a", "n")
    cheetah = rmjax.envs.make_task("cheetah-rm1", rm="cheetah_t2")
    assert cheetah.rm.num_states == rmjax.envs.make_task("cheetah-rm2").rm.num_states
    # The built-ins are unchanged by the option machinery.
    default = rmjax.envs.make_task("swimmer-circle")
    assert default.rm.state_names == ("wait_b", "wait_c", "wait_d", "wait_a")


def test_rm_that_does_not_fit_the_task_is_a_one_line_error(tmp_path):
    office_rm = _rm(tmp_path, OFFICE_A, "a.rm")
    forward = _rm(tmp_path, SWIMMER_CD.replace("reward control + 10", "reward forward"), "f.rm")
    cases = [
        ("swimmer-circle", dict(rm=office_rm), "propositions ['a', 'n'] that the swimmer does "
                                                 "not label"),
        ("swimmer-circle", dict(rm=forward), "reward terms ['forward'] that the swimmer does "
                                              "not provide (it provides: control)"),
        ("office-t1", dict(rm=_rm(tmp_path, SWIMMER_CD, "s.rm")), "that the office world does "
                                                                   "not label"),
        ("office-t1", dict(rm=str(tmp_path / "missing.rm")), "missing.rm: no such file"),
        ("office", dict(rmm=1), "unknown option 'rmm' (did you mean 'rm'?) (valid options: "
                                "episode_length, gamma_rs, rm)"),
        ("cheetah-rm2", dict(rm=office_rm), "that the half-cheetah does not label"),
        ("cheetah-rm1", dict(episode_length=0), "option 'episode_length'"),
    ]
    for name, options, message in cases:
        with pytest.raises(UserError) as info:
            rmjax.envs.make_task(name, **options)
        assert message in str(info.value) and "\n" not in str(info.value), (name, info.value)


def test_product_wrapper_props_check_stays_one_line():
    import dataclasses

    from rmjax import rm as rm_lib
    from rmjax.envs.product import RMProductEnv

    task = rmjax.envs.make_task("office-t1")
    other = rm_lib.compile_rm(rm_lib.builtin("swimmer_circle"))
    with pytest.raises(UserError) as info:
        RMProductEnv(dataclasses.replace(task, rm=other))
    assert "labelling function does not produce" in str(info.value)
    assert "\n" not in str(info.value)


def test_user_rm_trains_on_office_from_the_cli(tmp_path, capsys):
    from rmjax.envs.grid_oracle import reference_rates

    path = _rm(tmp_path, OFFICE_A, "reach_a.rm")
    out = tmp_path / "run"
    code, stdout, err = run_main(capsys, "train", "office-t3", "--set", f"env_options.rm={path}",
                                 "--steps", "600", "--set", "eval_points=2", "--processes",
                                 "inline", "--no-progress", "--out", str(out))
    assert code == 0, err
    record = json.loads((out / "config.json").read_text())
    assert record["config"]["env_options"] == {"rm": path}
    metrics = pd.read_csv(out / "metrics.csv")
    # Normalised by the oracle of the user's RM: one step from the start reaches a.
    rates = reference_rates(rmjax.envs.make("office-t3", rm=path))
    assert rates["optimal_reward_per_step"] == 1.0
    assert metrics.normalized_eval_reward_per_step.iloc[-1] == pytest.approx(
        metrics.eval_reward_per_step.iloc[-1])
    assert metrics.episodes.iloc[-1] > 10  # short episodes: the RM ends each one at a
    # A bad file is one line naming it, before anything runs.
    bad = _rm(tmp_path, "props a\nstates u0\ninitial u0\nu0 -> u9 : a\n", "bad.rm")
    err = one_line_error(capsys, "train", "office-t3", "--set", f"env_options.rm={bad}",
                         "--out", str(tmp_path / "x"), "--no-progress")
    assert "bad.rm:4" in err


@pytest.mark.slow  # compiles a new MJX program (the swimmer with this RM)
def test_user_rm_trains_on_swimmer_from_the_cli(tmp_path, capsys):
    path = _rm(tmp_path, SWIMMER_CD, "c_then_d.rm")
    out = tmp_path / "swim"
    code, _, err = run_main(capsys, "train", "swimmer-circle", "--set", f"env_options.rm={path}",
                            "--steps", "40", "--set", "steps_per_iteration=20",
                            "--set", "updates_per_iteration=2", "--set", "eval_points=1",
                            "--set", "eval_episodes=0", "--set", "replay_capacity=100",
                            "--set", "ddpg.hidden=[8]", "--set", "ddpg.batch_size=4",
                            "--processes", "inline", "--no-progress", "--out", str(out))
    assert code == 0, err
    assert json.loads((out / "config.json").read_text())["config"]["env_options"]["rm"] == path
    metrics = pd.read_csv(out / "metrics.csv")
    assert metrics.step.max() == 40 and metrics.episode_return.notna().all() | (
        metrics.episodes == 0).all()


# -- user tasks by import path ----------------------------------------------------------------

def test_import_path_forms_load_the_example(monkeypatch):
    monkeypatch.chdir(ROOT)
    for name in (LINE, LINE_ABS, "examples.line_task:make_task"):
        env = rmjax.envs.make(name, length=5)
        assert env.task.name == "line" and env.env_observation_size == 5
        assert env.num_rm_states == 2 and env.task.rm.props == ("left", "right")
        assert default_learner(name) == "qlearning"  # declared by the function
    assert not registry.is_import_path("office-t3") and registry.is_import_path(LINE)
    assert LINE not in registry.names()


def test_import_path_defaults_and_report_metric(tmp_path, monkeypatch):
    from rmjax.sweep.experiment import ReportSpec
    from rmjax.train.defaults import task_defaults

    monkeypatch.chdir(ROOT)
    d = task_defaults(LINE)
    assert d["learner"] == "qlearning" and d["steps"] == 20_000 and d["stats_window"] == 20
    assert task_defaults(LINE, "dqn")["dqn"] and "learner" not in task_defaults(LINE, "dqn")
    # A function declaring nothing: the learner follows the action space; attributes are
    # checked.
    (tmp_path / "plain_task.py").write_text(
        "import sys\n"
        f"sys.path.insert(0, {str(ROOT / 'examples')!r})\n"
        "import line_task\n"
        "def make_task(**kw):\n    return line_task.make_task(**kw)\n"
        "def make_meta(**kw):\n    return line_task.make_task(**kw)\n"
        "make_meta.report_metric = 'episode_return'\n"
        "make_meta.learner_defaults = {'qlearning': {'lr': 0.5}}\n"
        "def bad_meta(**kw):\n    return line_task.make_task(**kw)\n"
        "bad_meta.run_defaults = 3\n"
        "def not_a_task():\n    return 42\n"
        "VALUE = 1\n")
    monkeypatch.chdir(tmp_path)
    assert default_learner("plain_task.py:make_task") == "qlearning"
    assert task_defaults("plain_task.py:make_meta")["qlearning"] == {"lr": 0.5}
    assert ReportSpec().metric_for("plain_task.py:make_meta") == "episode_return"
    assert ReportSpec().metric_for("plain_task.py:make_task") == "reward_per_step"
    assert ReportSpec().metric_for("office") == "normalized_reward_per_step"
    assert ReportSpec().metric_for("gone.py:make_task") == "reward_per_step"  # report: no error
    cases = {
        "plain_task.py:bad_meta": "attribute 'run_defaults' of the task function must be a dict",
        "plain_task.py:not_a_task": "returned int, expected a rmjax.envs.Task",
        "plain_task.py:VALUE": "'VALUE' is not a function",
        "plain_task.py:nope": "has no attribute 'nope'",
        "no_such_file.py:make_task": "no_such_file.py: environment 'no_such_file.py:make_task': "
                                     "no such task file",
        "no_such_module:make_task": "cannot import module 'no_such_module'",
        "plain_task.py:": "expected an import path",
    }
    for name, message in cases.items():
        with pytest.raises(UserError) as info:
            rmjax.envs.make_task(name)
        assert message in str(info.value) and "\n" not in str(info.value), (name, info.value)
    (tmp_path / "broken_task.py").write_text("def make_task(:\n")
    (tmp_path / "raising_task.py").write_text("import no_such_dependency_xyz\n")
    with pytest.raises(UserError, match=r"broken_task.py:1:\d+: syntax error"):
        rmjax.envs.make_task("broken_task.py:make_task")
    with pytest.raises(UserError, match="ModuleNotFoundError: No module named "
                                        "'no_such_dependency_xyz'"):
        rmjax.envs.make_task("raising_task:make_task")


def test_import_path_from_cli_and_toml(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    code, out, err = run_main(capsys, "env", "show", LINE)
    assert code == 0 and "LineEnv" in out and "go_right" in out
    # A tiny training run: the sweep's crm run below exactly, so that run's programs come
    # from the persistent cache.
    run = tmp_path / "line"
    code, out, err = run_main(capsys, "train", LINE, "--algo", "crm", "--steps", "300",
                              "--seeds", "1", "--set", "eval_points=1", "--processes",
                              "inline", "--no-progress", "--out", str(run))
    assert code == 0, err
    record = json.loads((run / "config.json").read_text())
    assert record["config"]["env"] == LINE and record["learner"]["name"] == "qlearning"
    assert pd.read_csv(run / "metrics.csv").step.max() == 300
    # An experiment file: listed, run, reported.
    exp = tmp_path / "line.toml"
    exp.write_text(f'name = "line"\n[defaults]\nseeds = 1\nsteps = 300\neval_points = 1\n'
                   f'[[grid]]\nenv = "{LINE}"\nalgo = ["cpb", "crm"]\n'
                   '[report]\nbootstrap_reps = 10\n')
    results = tmp_path / "results"
    code, out, err = run_main(capsys, "sweep", str(exp), "--results", str(results), "--list")
    assert code == 0, err
    names = ["examples-line_task.py-make_task__cpb", "examples-line_task.py-make_task__crm"]
    assert [line.split()[0] for line in out.strip().splitlines()] == names
    code, out, err = run_main(capsys, "sweep", str(exp), "--results", str(results),
                              "--processes", "inline", "--no-progress")
    assert code == 0, err
    swept = json.loads((results / "line" / "examples-line_task.py-make_task__crm"
                        / "config.json").read_text())
    assert swept["config"] == record["config"]  # the same run as the one above
    report = (results / "line" / "report.md").read_text()
    assert f"## {LINE}" in report and "tabular" in report
    assert (results / "line" / "plots" / "curves_examples-line_task.py-make_task.png").is_file()
    # A bad import path in a file is one line naming the file and table.
    exp.write_text(exp.read_text().replace(LINE, "examples/no_task.py:make_task"))
    err = one_line_error(capsys, "sweep", str(exp), "--list")
    assert "[[grid]] #1: key 'env'" in err and "no such task file" in err


def test_import_path_through_the_console_script(tmp_path):
    """The ``rmjax`` script (no current directory on sys.path): the module form still loads."""
    script = pathlib.Path(sys.executable).with_name("rmjax")
    if not script.is_file():
        pytest.skip("no rmjax console script next to the interpreter")
    proc = subprocess.run([str(script), "env", "show", "examples.line_task:make_task"],
                          capture_output=True, text=True, cwd=ROOT, timeout=300,
                          env=dict(os.environ, RMJAX_CPU_DEVICES="1"))
    assert proc.returncode == 0, proc.stderr
    assert "LineEnv" in proc.stdout


def test_ray_task_body_resolves_relative_paths_against_the_driver(tmp_path, monkeypatch):
    from rmjax.sweep.ray_launcher import _train_run
    from rmjax.train.config import merge, resolve_config
    from rmjax.train.defaults import task_defaults

    ray = pytest.importorskip("ray")
    # The task body asks Ray for its node id only to record it; without a Ray worker here
    # that call would start a local Ray instance (~20 s). The real launcher: test_sweep.py.
    monkeypatch.setattr(ray, "get_runtime_context",
                        lambda: type("Context", (), {"get_node_id": lambda self: "n" * 56})())
    monkeypatch.chdir(ROOT)
    cfg = resolve_config(merge(task_defaults(LINE), {"env": LINE, "seeds": 1, "steps": 200,
                                                     "eval_points": 1}))
    monkeypatch.chdir(tmp_path)  # a worker elsewhere: the relative path is not found here
    monkeypatch.setattr(registry, "_SEARCH_DIRS", [])
    monkeypatch.setattr(registry, "_IMPORTED", {})
    with pytest.raises(UserError, match="no such task file"):
        rmjax.envs.make_task(LINE)
    out = _train_run(cfg.model_dump(mode="json"), str(tmp_path / "run"), {}, str(ROOT))
    assert out["trained"] and out["summary"]["complete"] and out["summary"]["steps"] == 200


# -- the registry carries what task-name rules decided ------------------------------------------

def test_registry_entries_carry_task_settings():
    from rmjax.train.defaults import task_defaults

    assert task_defaults("office")["stats_window"] == 400
    assert task_defaults("office-t3")["stats_window"] == 100
    ddpg = task_defaults("cheetah-rm2")["ddpg"]
    assert ddpg["batch_size"] == 100 and ddpg["normalize_obs"] is False
    assert "batch_size" not in task_defaults("swimmer-circle")["ddpg"]
    assert "ddpg" not in task_defaults("cheetah-rm1", "td3")
    assert registry.entry("swimmer-circle").report_plots == ("swimmer_path",)
    assert registry.entry("office-t2").builtin_rms == ("office_t2",)
    # register() takes the same settings.
    from test_product_wrapper import make_toy

    registry.register("toy-entry", lambda: make_toy(6).task, overwrite=True,
                      default_learner="td3", run_defaults={"stats_window": 7},
                      learner_defaults={"td3": {"tau": 0.5}}, report_metric="episode_return")
    try:
        d = task_defaults("toy-entry")
        assert d["stats_window"] == 7 and d["td3"]["tau"] == 0.5 and "learner" not in d
        assert registry.report_metric("toy-entry") == "episode_return"
    finally:
        registry._FACTORIES.pop("toy-entry", None)


def test_no_task_name_rules_in_the_code():
    families = "office|cheetah|swimmer|craft|water|doom|host"
    rule = re.compile(rf"""(startswith\(\s*["']({families})|[=!]=\s*["']({families})[-"'])""")
    hits = []
    for path in (ROOT / "rmjax").rglob("*.py"):
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if rule.search(line):
                hits.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not hits, "\n".join(hits)
