"""Learner tables validated when the config is resolved: types from each learner's config
defaults, ranges from ``LEARNER_RANGES``, for every registered learner (in-process; the CLI
cases are in test_cli_badinput.py)."""

from __future__ import annotations

import dataclasses
import sys
import types

import pytest

from rmjax.agents import registry
from rmjax.agents.base import LearnerSpec
from rmjax.errors import UserError
from rmjax.sweep.experiment import load_experiment
from rmjax.train import config as C
from rmjax.train.config import check_learner_values, merge, resolve_config
from rmjax.train.defaults import task_defaults


def _defaults(config_cls) -> dict:
    return {f.name: f.default for f in dataclasses.fields(config_cls)
            if f.default is not dataclasses.MISSING}


def _error(table: str, values: dict) -> str:
    with pytest.raises(UserError) as info:
        check_learner_values(table, values, "src")
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith("src: key '")
    return msg


@pytest.mark.parametrize("name", registry.names())
def test_every_learner_defaults_pass_and_wrong_types_fail(name):
    spec = registry.get(name)
    defaults = _defaults(spec.config_cls)
    check_learner_values(spec.table, {**defaults, **spec.option_defaults}, "src")
    wrong = {bool: "yes", int: 1.5, float: "fast", str: 3, tuple: 7}
    checked = 0
    for key, default in defaults.items():
        kind = next((k for k in wrong if isinstance(default, k)), None)
        if kind is None:
            continue
        msg = _error(spec.table, {key: wrong[kind]})
        assert f"key '{spec.table}.{key}'" in msg and repr(wrong[kind]) in msg
        checked += 1
    assert checked >= 3


def test_ranges_of_the_issue():
    for values, want in (({"lr": -1}, "> 0"), ({"lr": 0}, "> 0"), ({"epsilon": 1.5}, "[0, 1]"),
                         ({"epsilon": -0.1}, "[0, 1]"), ({"gamma": 0}, "(0, 1]"),
                         ({"gamma": 1.01}, "(0, 1]"), ({"lr": float("nan")}, "> 0")):
        msg = _error("qlearning", values)
        assert f"'qlearning.{next(iter(values))}'" in msg and want in msg
    check_learner_values("qlearning", {"lr": 1, "epsilon": 0, "gamma": 1.0}, "src")
    assert "an integer >= 1" in _error("dqn", {"batch_size": 0})
    assert "an integer >= 1" in _error("dqn", {"batch_size": 8.0})
    assert "layer widths" in _error("ddpg", {"hidden": [64, 0]})
    assert "an integer >= 1" in _error("hrm", {"buffer_size": "big"})  # an extra key
    check_learner_values("dqn", {"grad_norm_clip": None, "head_hidden": []}, "src")
    check_learner_values("ddpg", {"return_min": float("-inf"), "noise": "normal_0.1"}, "src")


def test_resolve_config_names_source_table_and_key():
    with pytest.raises(UserError, match=r"^--set: key 'qlearning.lr': expected a number > 0, "
                                        r"got 'abc'$"):
        resolve_config({"env": "office-t3", "qlearning": {"lr": "abc"}}, source="--set")
    values = merge(task_defaults("swimmer-circle"), {"env": "swimmer-circle"})
    with pytest.raises(UserError, match="key 'ddpg.tau'"):
        resolve_config(merge(values, {"ddpg": {"tau": 0}}))


def test_experiment_file_names_file_table_and_key(tmp_path):
    path = tmp_path / "exp.toml"
    cases = (
        ('[defaults]\nqlearning.epsilon = 1.5\n[[grid]]\nenv = "office-t3"\n',
         "[defaults]: key 'qlearning.epsilon': expected a number in [0, 1], got 1.5"),
        ('[[grid]]\nenv = "office-t3"\nqlearning.lr = "fast"\n',
         "[[grid]] #1: key 'qlearning.lr': expected a number > 0, got 'fast'"),
        ('[[grid]]\nenv = "office-t3"\n[[grid]]\nenv = "office-t3"\ntag = "g"\n'
         'qlearning.gamma = [0.9, 0]\n',
         "[[grid]] #2: key 'qlearning.gamma': expected a number in (0, 1], got 0"),
        ('[[grid]]\nenv = "swimmer-circle"\nddpg.hidden = [64, 64]\n',
         "write [[64, 64]] for one list"),
    )
    for text, want in cases:
        path.write_text(text)
        with pytest.raises(UserError) as info:
            load_experiment(path)
        assert str(info.value) == f"{path}: {want}" or (
            str(info.value).startswith(f"{path}: ") and want in str(info.value))
    path.write_text('[[grid]]\nenv = "office-t3"\nqlearning.lr = [0.1, 0.5]\n')
    assert [r.config.qlearning["lr"] for r in load_experiment(path).runs] == [0.1, 0.5]


def test_a_new_learner_is_validated_without_its_own_code(monkeypatch):
    """A learner added to the registry gets its table checked from its config's defaults."""

    @dataclasses.dataclass(frozen=True)
    class ToyConfig:
        lr: float = 7e-4
        rollout_length: int = 5
        normalize: bool = True
        value_coef: float = 0.5

    module = types.ModuleType("toy_learner_for_tests")
    module.LEARNER = LearnerSpec(name="toy", table="toy", config_cls=ToyConfig, build=None,
                                 action_spaces=("discrete",), driver="on-policy")
    monkeypatch.setitem(sys.modules, module.__name__, module)
    monkeypatch.setitem(registry._LEARNERS, "toy", (module.__name__, {}))
    check_learner_values("toy", {"lr": 1e-3, "rollout_length": 8, "normalize": False}, "src")
    assert "key 'toy.lr': expected a number > 0, got -0.1" in _error("toy", {"lr": -0.1})
    assert "expected an integer, got 2.5" in _error("toy", {"rollout_length": 2.5})
    assert "expected true or false" in _error("toy", {"normalize": 1})
    assert "expected a number >= 0" in _error("toy", {"value_coef": -1})
    assert C.learner_range("value_coef") is not None


def test_the_learners_own_checks_run_at_resolution():
    """Choices that only the learner knows (activation names, losses) fail when the config
    is resolved too, not when the run starts."""
    swim = merge(task_defaults("swimmer-circle"), {"env": "swimmer-circle"})
    with pytest.raises(UserError, match=r"^--set: ddpg: activation must be one of .*'rellu'"):
        resolve_config(merge(swim, {"ddpg": {"activation": "rellu"}}), source="--set")
    water = merge(task_defaults("water-m1"), {"env": "water-m1"})
    with pytest.raises(UserError, match=r"^f: dqn: loss must be one of"):
        resolve_config(merge(water, {"dqn": {"loss": "l1"}}), source="f")
    resolve_config(merge(water, {"dqn": {"hidden": [8], "head_hidden": [4]}}))


def test_cross_field_checks_wait_for_the_whole_table(tmp_path):
    """[defaults] and [[grid]] each hold part of a run's table: a check across fields (PPO:
    no observation normaliser with a conv torso) applies to the merged table only."""
    from rmjax.agents import ppo

    torso = {"kind": "nature", "frame_shape": [8, 8, 1], "convs": [[4, 2, 1]], "dense": 8}
    with pytest.raises(ValueError, match="normalize_obs must be false"):
        ppo.PPOConfig(torso=torso)
    path = tmp_path / "exp.toml"
    path.write_text('[defaults]\nlearner = "ppo"\nppo.torso = { kind = "nature", frame_shape '
                    '= [8, 8, 1], convs = [[4, 2, 1]], dense = 8 }\n[[grid]]\n'
                    'env = "water-single-m1"\nppo.normalize_obs = false\n')
    run, = load_experiment(path).runs
    assert run.config.ppo["normalize_obs"] is False
    path.write_text(path.read_text().replace("ppo.normalize_obs = false", "seeds = 1"))
    with pytest.raises(UserError, match=r"\[\[grid\]\] #1 \(water-single-m1, .*ppo: "
                                        r"normalize_obs must be false"):
        load_experiment(path)
