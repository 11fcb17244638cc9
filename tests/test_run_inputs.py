"""A run keeps what it was trained on (rmjax.train.inputs): its RM file copied with its hash,
used from then on, a resume refused once the original changed, and results.load naming it."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

import rmjax.results
from golden_runs import CASES
from rmjax import rm as rm_lib
from rmjax.errors import UserError
from rmjax.train.runner import run_to_dir
from rmjax.train import inputs
from rmjax.train.config import merge, resolve_config
from rmjax.train.defaults import task_defaults

TINY = {"env": "office-t3", "algo": "crm", "seeds": 1, "steps": 400, "eval_points": 2,
        "eval_episodes": 1}


@pytest.fixture()
def own_rm(tmp_path, monkeypatch):
    """office_t3 as a user's own file, in a working directory of its own."""
    work = tmp_path / "work"
    (work / "rms").mkdir(parents=True)
    path = work / "rms" / "my_office.txt"
    path.write_text(rm_lib.builtin_path("office_t3").read_text())
    monkeypatch.chdir(work)
    return work, "rms/my_office.txt"


def test_run_copies_its_rm_resumes_from_it_and_refuses_a_changed_one(own_rm, tmp_path):
    work, rel = own_rm
    # the golden office-t3/crm run with the same RM from a file: the builtin run's programs
    # (default tier) come from the persistent cache
    config = resolve_config(merge(task_defaults("office-t3"),
                                  {**CASES["office-t3/crm"], "env_options": {"rm": rel}}),
                            source="test")
    run = tmp_path / "runs" / "x"
    partial = run_to_dir(config, run, stop_after_chunks=1, tensorboard=False)
    assert not partial.summary["complete"]

    manifest = json.loads((run / inputs.MANIFEST).read_text())["files"]
    assert [(e["key"], e["source"]) for e in manifest] == [("env_options.rm", rel)]
    copy = run / manifest[0]["stored"]
    assert copy.read_bytes() == (work / rel).read_bytes()
    assert manifest[0]["sha256"] == inputs.sha256(work / rel)
    stored = json.loads((run / "config.json").read_text())
    assert stored["config"]["env_options"] == {"rm": rel}  # the path as given
    assert stored["inputs"] == manifest

    # The original edited: resuming refuses, naming the file.
    original = (work / rel).read_text()
    (work / rel).write_text(original.replace("ConstantRewardFunction(1)",
                                             "ConstantRewardFunction(5)"))
    with pytest.raises(UserError, match=r"rms/my_office.txt: changed since the run"):
        run_to_dir(config, run, tensorboard=False)
    # Restored, or gone altogether: the run resumes from its own copy.
    (work / rel).unlink()
    done = run_to_dir(config, run, tensorboard=False)
    assert done.summary["complete"]

    df = rmjax.results.load(run)
    assert set(df["rm"]) == {"my_office.txt"}
    assert set(df["rm_hash"]) == {manifest[0]["sha256"]}
    assert set(df["env_options"]) == {json.dumps({"rm": rel})}
    assert list(df.columns[6:9]) == ["rm", "rm_hash", "env_options"]


def test_localize_points_at_the_copies_and_builtins_are_named(tmp_path):
    files = [{"key": "env_options.rm[1]", "source": "b.txt", "absolute": "/nowhere/b.txt",
              "stored": "inputs/0/b.txt", "sha256": "0" * 64}]
    record = {"env": "office", "env_options": {"rm": ["office_t1", "b.txt"]}}
    local = inputs.localize(record, tmp_path, files)
    assert local["env_options"]["rm"] == ["office_t1", str((tmp_path / "inputs/0/b.txt").resolve())]
    assert inputs.localize(record, tmp_path, []) is record
    name, digest = inputs.rm_identity({"config": record}, files)
    assert name == "office_t1+b.txt" and len(digest) == 64
    name, digest = inputs.rm_identity({"config": {"env": "office-t3"}}, None)
    assert (name, digest) == ("office_t3", inputs.sha256(rm_lib.builtin_path("office_t3")))


@pytest.mark.slow  # two CLI processes, each compiling the office loop
def test_eval_from_another_directory_uses_the_copy(own_rm, tmp_path):
    """`cd elsewhere && rmjax eval RUN` once the RM file is gone (it used to fail with
    'rms/...: no such file')."""
    work, rel = own_rm
    run = tmp_path / "runs" / "y"
    env = dict(os.environ, RMJAX_CPU_DEVICES="1")
    cmd = [sys.executable, "-m", "rmjax"]
    proc = subprocess.run(cmd + ["train", "office-t3", "--algo", "crm", "--steps", "400",
                                 "--set", f"env_options.rm={rel}", "--set", "eval_points=1",
                                 "--out", str(run), "--processes", "inline", "--no-progress",
                                 "--no-tensorboard"],
                          cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    (work / rel).unlink()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    proc = subprocess.run(cmd + ["eval", str(run), "--episodes", "1"], cwd=elsewhere, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
