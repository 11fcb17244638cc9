"""A learner is one file plus one registry line: a copy of Q-learning under a new name and
config table (``myq``), written to a temporary module and registered with one
``registry.register`` call, trains from the CLI with its own table (``--set myq.lr=...``),
and an unknown key of that table is a one-line error naming it."""

from __future__ import annotations

import csv
import json
import pathlib

import pytest

from rmjax.agents import registry
from rmjax.cli import main

ROOT = pathlib.Path(__file__).resolve().parents[1]
TRAIN = ["train", "office-t1", "--steps", "300", "--set", "eval_points=2",
         "--processes", "inline", "--no-progress", "--no-tensorboard"]


@pytest.fixture
def myq(tmp_path, monkeypatch):
    """``myq``: rmjax/agents/qlearning.py copied under a new name and table."""
    source = (ROOT / "rmjax/agents/qlearning.py").read_text()
    assert source.count('"qlearning"') >= 3  # its name, its table, its record's key
    (tmp_path / "myq_learner.py").write_text(source.replace('"qlearning"', '"myq"'))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(registry, "_LEARNERS", dict(registry._LEARNERS))
    registry.register("myq", "myq_learner")  # the one line
    return "myq"


def _train(capsys, out, *args):
    with pytest.raises(SystemExit) as exc:
        main([*TRAIN, "--out", str(out), *args])
    captured = capsys.readouterr()
    return exc.value.code, captured.err


def _metrics(run_dir):
    with open(run_dir / "metrics.csv") as f:
        return [{k: v for k, v in row.items() if "time" not in k and "per_s" not in k}
                for row in csv.DictReader(f)]


def test_a_registered_copy_of_qlearning_trains_from_the_cli(myq, tmp_path, capsys):
    code, err = _train(capsys, tmp_path / "myq", "--learner", myq, "--set", "myq.lr=0.3")
    assert code == 0, err
    record = json.loads((tmp_path / "myq" / "config.json").read_text())
    assert record["config"]["learner"] == "myq" and record["config"]["myq"] == {"lr": 0.3}
    assert record["config"]["qlearning"] == {}
    assert len(_metrics(tmp_path / "myq")) == 2
    with open(tmp_path / "myq" / "learner.csv") as f:  # its own diagnostics, tracked
        assert "q_mean" in next(csv.reader(f))


@pytest.mark.slow
def test_the_copy_gives_qlearnings_numbers(myq, tmp_path, capsys):
    """The same learner under another name: the same metrics as Q-learning with that lr."""
    for name in (myq, "qlearning"):
        code, err = _train(capsys, tmp_path / name, "--learner", name,
                           "--set", f"{name}.lr=0.3")
        assert code == 0, err
    mine, theirs = _metrics(tmp_path / myq), _metrics(tmp_path / "qlearning")
    assert len(mine) == 2 and mine == theirs


def test_an_unknown_key_of_its_table_is_one_line(myq, tmp_path, capsys):
    code, err = _train(capsys, tmp_path / "bad", "--learner", myq, "--set", "myq.bogus=1")
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "unknown key 'myq.bogus'" in err and "myq.lr" in err, err


def test_its_table_without_it_registered_is_an_unknown_key():
    from rmjax.errors import UserError
    from rmjax.train.config import resolve_config

    with pytest.raises(UserError, match=r"^--set: unknown key 'myq' \(valid keys: .*qlearning"):
        resolve_config({"env": "office-t1", "myq": {"lr": 0.5}}, source="--set")


def test_default_for_action_space():
    assert registry.default_for("discrete") == "qlearning"
    assert registry.default_for("continuous") == "ddpg"


def test_an_installed_package_registers_through_an_entry_point(myq, tmp_path, monkeypatch):
    """An ``rmjax.learners`` entry point (what a package's metadata declares) is a
    registry line too: ``name = module``."""
    dist = tmp_path / "myq_plugin-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: myq-plugin\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[rmjax.learners]\nmyq2 = myq_learner\n")
    monkeypatch.setattr(registry, "_plugins_read", False)
    assert "myq2" in registry.names()
    spec = registry.get("myq2")
    assert spec.name == "myq2" and spec.table == "myq" and spec.export is not None
