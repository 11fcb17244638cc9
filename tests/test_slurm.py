"""The Slurm launcher: the [slurm] table and --slurm-* flags, the sbatch script submitit writes
from them, and a sweep through submitit's local executor with one job signalled as at its
time limit, requeued and resumed from the run's checkpoint."""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest

from rmjax.cli import main
from rmjax.errors import UserError
from rmjax import store
from rmjax.sweep import slurm_launcher
from rmjax.sweep.experiment import load_experiment, parse_experiment
from rmjax.train import processes as seed_processes

from conftest import ROOT

GRID = {"defaults": {"steps": 10}, "grid": [{"env": "office-t1", "algo": "cpb"}]}


def _spec(table):
    return parse_experiment({**GRID, "slurm": table}, "exp.toml").slurm


@pytest.mark.parametrize("value, minutes", [
    (90, 90), ("90", 90), ("5:30", 6), ("2:00:00", 120), ("1-0", 1440), ("1-12:30", 2190),
    ("0-0:0:1", 1)])
def test_time_formats(value, minutes):
    assert _spec({"time": value}).time == minutes


@pytest.mark.parametrize("table, want", [
    ({"partitoin": "gpu"}, "exp.toml: [slurm]: unknown key 'partitoin' (valid keys: "),
    ({"time": "2h"}, "exp.toml: [slurm]: key 'time': must be minutes or a Slurm time"),
    ({"time": 0}, "exp.toml: [slurm]: key 'time': must be at least one minute (got 0)"),
    ({"time": 1.5}, "exp.toml: [slurm]: key 'time': must be minutes (a whole number)"),
    ({"cpus_per_run": 0}, "exp.toml: [slurm]: key 'cpus_per_run': Input should be greater "
                          "than or equal to 1 (got 0)"),
    ({"gpus_per_run": "one"}, "exp.toml: [slurm]: key 'gpus_per_run': Input should be a "
                              "valid integer"),
    ({"sbatch": {"time": "1:00:00"}}, "key 'sbatch': option 'time' is set by rmjax"),
    ({"sbatch": {"cpus_per_task": 2}}, "key 'sbatch': option 'cpus_per_task' is set by rmjax"),
    ({"sbatch": {"exclusive": False}}, "key 'sbatch': option 'exclusive' = false: leave the "
                                       "option out instead"),
    ({"sbatch": {"--account": "lab"}}, "key 'sbatch': option '--account' is not an sbatch "
                                       "option name"),
    ({"setup": "module load cuda"}, "exp.toml: [slurm]: key 'setup': Input should be a valid "
                                    "list"),
    ("gpu", "exp.toml: 'slurm' must be a table ([slurm])"),
])
def test_bad_slurm_table_is_one_line(table, want):
    with pytest.raises(UserError) as info:
        _spec(table)
    assert want in str(info.value) and "\n" not in str(info.value), str(info.value)


def test_flags_override_the_table_and_name_themselves():
    spec = _spec({"partition": "cpu", "time": 30, "sbatch": {"account": "lab", "qos": "low"}})
    over = slurm_launcher.with_overrides(spec, {
        "partition": "gpu", "time": "1:00:00", "cpus_per_run": None, "sbatch": {"qos": "high"}})
    assert (over.partition, over.time, over.cpus_per_run) == ("gpu", 60, 1)
    assert over.sbatch == {"account": "lab", "qos": "high"}
    with pytest.raises(UserError, match=r"^--slurm-time: must be minutes or a Slurm time"):
        slurm_launcher.with_overrides(spec, {"time": "soon"})
    with pytest.raises(UserError, match=r"^--slurm-sbatch 'account': expected KEY=VALUE"):
        slurm_launcher.parse_sbatch_options(["account"])


def test_sbatch_script_from_the_table(tmp_path):
    """submitit's own sbatch writer, given what the launcher passes to a Slurm executor."""
    from submitit.slurm.slurm import SlurmExecutor, _convert_mem, _make_sbatch_string

    spec = _spec({"partition": "gpu", "time": "1:30:00", "cpus_per_run": 4, "gpus_per_run": 1,
                  "mem_gb": 16, "sbatch": {"account": "lab", "exclusive": True},
                  "setup": ["module load cuda"], "signal_delay_s": 300})
    params = spec.submitit_parameters("exp/run")
    generic = SlurmExecutor._equivalence_dict()
    sbatch = {generic.get(k, k.removeprefix("slurm_")): v for k, v in params.items()
              if not k.startswith("local_")}
    sbatch["mem"] = _convert_mem(sbatch["mem"])
    text = _make_sbatch_string(command="python -m submitit.core._submit x", folder=tmp_path,
                               **sbatch)
    for line in ("--partition=gpu", "--time=90", "--cpus-per-task=4", "--gpus-per-node=1",
                 "--mem=16GB", "--account=lab", "--exclusive", "--signal=USR2@300",
                 "--job-name=exp/run", "--nodes=1", "--ntasks-per-node=1"):
        assert f"#SBATCH {line}\n" in text, (line, text)
    assert "\nmodule load cuda\n" in text


def test_cli_errors(capsys, tmp_path, monkeypatch):
    exp = tmp_path / "e.toml"
    exp.write_text('[defaults]\nsteps = 10\n[[grid]]\nenv = "office-t1"\n[slurm]\ntime = 5\n')

    def run(*args):
        with pytest.raises(SystemExit) as info:
            main(["sweep", str(exp), "--results", str(tmp_path / "r"), *args])
        return info.value.code, capsys.readouterr().err

    code, err = run("--slurm-partition", "gpu")
    assert code == 2 and err == ("rmjax: error: --slurm-partition applies to --launcher slurm "
                                 "only (got --launcher local)\n")
    code, err = run("--launcher", "slurm", "--slurm-time", "1:xx")
    assert code == 2 and err.startswith("rmjax: error: --slurm-time: must be minutes or a "
                                        "Slurm time") and err.count("\n") == 1
    monkeypatch.setenv("PATH", str(tmp_path))  # no sbatch here
    monkeypatch.delenv(slurm_launcher.EXECUTOR_ENV, raising=False)
    code, err = run("--launcher", "slurm")
    assert code == 2 and err.startswith("rmjax: error: --launcher slurm: sbatch is not on PATH")
    assert err.count("\n") == 1


FAILING_TASK = """
import os
import sys

sys.path.insert(0, {examples!r})
from line_task import make_task as _line


def make_task(**options):
    if os.environ.get("SUBMITIT_EXECUTOR"):  # set in every submitit job
        raise RuntimeError("this node has no line")
    return _line(**options)
"""


def test_a_failing_job_is_reported_in_one_line(tmp_path, monkeypatch):
    """A run whose job raises is 'failed' with the job's error and its log; nothing compiles."""
    from rmjax.sweep.sweep import run_sweep

    task = tmp_path / "fail_task.py"
    task.write_text(FAILING_TASK.format(examples=str(ROOT / "examples")))
    exp = tmp_path / "e.toml"
    exp.write_text(f'name = "f"\n[defaults]\nsteps = 10\n[[grid]]\nenv = "{task}:make_task"\n'
                   'algo = "crm"\n[slurm]\ntime = 5\n')
    monkeypatch.setenv(slurm_launcher.EXECUTOR_ENV, "local")
    result = run_sweep(load_experiment(exp), tmp_path / "r", launcher="slurm",
                       write_report=False)
    [outcome] = result.outcomes
    logs = tmp_path / "r" / "f" / "slurm" / outcome.name
    job_id = json.loads((logs / slurm_launcher.JOB_RECORD).read_text())["job_id"]
    assert outcome.status == "failed"
    assert outcome.error == (f"RuntimeError: this node has no line (job {job_id}; log: "
                             f"{logs / f'{job_id}_0_log.err'})"), outcome.error
    assert "this node has no line" in (logs / f"{job_id}_0_log.err").read_text()
    # Its job is over: a second call would submit a new one rather than wait for it.
    assert slurm_launcher.earlier_job(logs, "local") is None


# Three office runs of many short chunks; __a and __b are the same configuration, so __b is
# the uninterrupted twin of __a, which is signalled mid-way.
SWEEP = """
name = "slurm"
[defaults]
seeds = 1
steps = 3_000
eval_points = 30
stats_window = 10
[[grid]]
env = "office-t1"
algo = "cpb"
[[grid]]
env = "office-t1"
algo = "crm"
tag = "a"
[[grid]]
env = "office-t1"
algo = "crm"
tag = "b"
[slurm]
time = 10          # minutes: submitit takes any USR2 for the time limit when time <= 10
max_requeues = 1
"""


def _job_pid(logs: pathlib.Path) -> int | None:
    """The job's own process (the local executor's controller runs it as its child)."""
    import psutil

    record = logs / slurm_launcher.JOB_RECORD
    if not record.is_file():
        return None
    try:
        children = psutil.Process(int(json.loads(record.read_text())["job_id"])).children()
    except (psutil.Error, ValueError):
        return None
    return children[0].pid if children else None


def _sweep(exp_file, results, log):
    env = {**os.environ, slurm_launcher.EXECUTOR_ENV: "local"}
    # Output to a file: the jobs' controllers inherit it and outlive a killed driver.
    return subprocess.Popen([sys.executable, "-m", "rmjax", "sweep", str(exp_file), "--results",
                             str(results), "--launcher", "slurm", "--no-progress", "--no-report"],
                            env=env, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)


@pytest.mark.slow  # three JAX processes compiling at once
def test_sweep_through_local_executor_with_a_requeued_job(tmp_path):
    """One job is signalled as Slurm does before its time limit, then the driver is killed;
    a second driver waits for the three jobs it finds running rather than submitting again."""
    exp_file = tmp_path / "slurm.toml"
    exp_file.write_text(SWEEP)
    results = tmp_path / "results"
    exp_dir = results / "slurm"
    logs = exp_dir / "slurm"
    target = exp_dir / "office-t1__crm__a"
    names = [r.name for r in load_experiment(exp_file).runs]
    out1, out2 = open(tmp_path / "driver1.txt", "w+"), open(tmp_path / "driver2.txt", "w+")
    first = _sweep(exp_file, results, out1)
    second = None
    try:
        deadline = time.monotonic() + 500
        pid = None
        while time.monotonic() < deadline and first.poll() is None and pid is None:
            summary = store.read_summary(target) or {}
            if seed_processes.has_checkpoint(target) and summary.get("chunks_done", 0) >= 2 \
                    and not summary.get("complete"):
                pid = _job_pid(logs / target.name)
            time.sleep(0.05)
        assert pid is not None, "never caught the run mid-way:\n" + open(out1.name).read()
        # What Slurm sends at --signal=USR2@<delay> before the time limit (submitit's
        # LocalJob._interrupt() signals the local controller, which does not survive it).
        os.kill(pid, signal.SIGUSR2)
        first.kill()
        first.wait(timeout=30)
        jobs = {n: json.loads((logs / n / slurm_launcher.JOB_RECORD).read_text())["job_id"]
                for n in names}
        second = _sweep(exp_file, results, out2)
        second.wait(timeout=600)
    finally:
        for p in (first, second):
            if p is not None and p.poll() is None:
                p.kill()
    out = open(out2.name).read()
    assert second.returncode == 0, out[-3000:]

    # One job per run, the same ones: the second driver waited for the jobs it found.
    for n in names:
        assert len(list((logs / n).glob("*_submitted.pkl"))) == 1, n
        assert json.loads((logs / n / slurm_launcher.JOB_RECORD).read_text())["job_id"] == jobs[n]
        assert store.is_complete(exp_dir / n), n

    # submitit took the signal for the time limit, checkpointed and requeued the job, which
    # resumed from the run's checkpoint mid-way.
    log = next((logs / target.name).glob("*_0_log.out")).read_text()
    assert "this job is timed-out" in log and "(0 remaining timeouts)" in log, log
    assert "rmjax: requeueing" in log, log
    resumed = [int(line.split("trained from chunk ")[1].split()[0])
               for line in log.splitlines() if "trained from chunk" in line]
    assert len(resumed) == 1 and 2 <= resumed[0] < 30, log
    record = json.loads((target / "config.json").read_text())
    assert record["launcher"] == "slurm" and record["slurm_requeues"] == 1
    assert record["slurm_cluster"] == "local"
    twin = exp_dir / "office-t1__crm__b"
    assert json.loads((twin / "config.json").read_text())["slurm_requeues"] == 0

    def metrics(d):
        return pd.read_csv(d / "metrics.csv").drop(columns=["wall_time_s"])

    pd.testing.assert_frame_equal(metrics(target), metrics(twin))
    assert len(metrics(target)) == 30
