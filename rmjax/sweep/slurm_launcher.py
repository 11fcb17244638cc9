"""Run whole runs as Slurm jobs through submitit, writing into a shared result store.

``--launcher slurm`` submits one job per unfinished run (:func:`run_with_slurm`) and waits for
them. The job body, :class:`rmjax.sweep.slurm_job.SlurmRun`, calls
:func:`rmjax.train.runner.run_to_dir` for its run, so a job resumes from the run's checkpoint
wherever and whenever it starts; when Slurm warns that the time limit is near (or preempts
the job), submitit's checkpointing hook requeues it and the run continues from its last chunk.
The ``[slurm]`` table (:class:`SlurmSpec`) and the ``--slurm-*`` flags give partition, time
limit, CPUs / GPUs / memory per run and extra sbatch options; flags override the table.

``RMJAX_SLURM_EXECUTOR=local`` runs the same jobs with submitit's local executor (processes on
this machine, signals and requeueing included): the tests use it. This module validates the
table without submitit; it is imported only when the launcher runs.
"""

from __future__ import annotations

import json
import os
import pathlib
import re
import shutil
import time
from typing import Any, Callable

import pydantic

from rmjax.errors import UserError
from rmjax import store

EXECUTOR_ENV = "RMJAX_SLURM_EXECUTOR"  # "local": submitit's local executor instead of sbatch
LOGS_DIR = "slurm"  # <results>/<experiment>/slurm/<run>/: submitit's files for the run's jobs
JOB_RECORD = "job.json"
# Slurm's --time formats: M, M:S, H:M:S, D-H, D-H:M, D-H:M:S.
_TIME_RE = re.compile(r"^(?:(?P<d>\d+)-)?(?P<a>\d+)(?::(?P<b>\d+))?(?::(?P<c>\d+))?$")


def parse_time(value: Any) -> int:
    """Slurm's ``--time`` (whole minutes, or ``"H:M:S"``, ``"D-H:M"`` ...) in whole minutes."""
    if isinstance(value, bool) or not isinstance(value, (int, str)):
        raise ValueError("must be minutes (a whole number) or a Slurm time such as "
                         "'2:00:00' or '1-12:00'")
    if isinstance(value, int):
        minutes = value
    else:
        m = _TIME_RE.match(value.strip())
        if not m:
            raise ValueError("must be minutes or a Slurm time: M, M:S, H:M:S, D-H, D-H:M or "
                             "D-H:M:S")
        d, a, b, c = (int(m.group(k)) if m.group(k) is not None else None for k in "dabc")
        if d is None:  # M, M:S or H:M:S
            seconds = a * 60 + (b or 0) if c is None else (a * 60 + b) * 60 + c
        else:  # D-H, D-H:M, D-H:M:S
            seconds = ((d * 24 + a) * 60 + (b or 0)) * 60 + (c or 0)
        minutes = -(-seconds // 60)
    if minutes < 1:
        raise ValueError("must be at least one minute")
    return minutes


# sbatch options the launcher writes itself (submitit writes '_' as '-').
_SET_BY_RMJAX = {"time", "partition", "cpus-per-task", "output", "error", "signal", "array"}


class SlurmSpec(pydantic.BaseModel):
    """The ``[slurm]`` table: resources of each run's job (flags ``--slurm-*`` override)."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True)

    partition: str | None = pydantic.Field(None, description="Slurm partition (default: the "
                                           "cluster's)")
    time: int = pydantic.Field(60, description="time limit of each job: minutes or a Slurm time "
                               "('4:00:00', '1-00:00'); a job that reaches it is requeued and "
                               "resumes from its checkpoint")
    cpus_per_run: int = pydantic.Field(1, ge=1, description="CPUs of each run's job")
    gpus_per_run: int = pydantic.Field(0, ge=0, description="GPUs of each run's job")
    mem_gb: float | None = pydantic.Field(None, gt=0, description="memory of each run's job, GB")
    sbatch: dict[str, str | int | bool] = pydantic.Field(
        default_factory=dict, description="extra sbatch options, e.g. {account = \"lab\", qos = "
        "\"high\"} (written as #SBATCH --account=lab ...)")
    setup: list[str] = pydantic.Field(default_factory=list, description="shell lines the job "
                                      "runs first (module load ..., source venv/bin/activate)")
    max_requeues: int = pydantic.Field(3, ge=0, description="how many times a job that reaches "
                                       "its time limit is requeued (preemptions do not count)")
    signal_delay_s: int = pydantic.Field(120, ge=1, description="seconds before the time limit "
                                         "at which Slurm warns the job (it then requeues itself; "
                                         "the chunk in progress is redone)")
    logs: str | None = pydantic.Field(None, description="directory for submitit's job files and "
                                      "logs (default: <results>/<experiment>/slurm)")

    @pydantic.field_validator("time", mode="before")
    @classmethod
    def _time(cls, v):
        return parse_time(v)

    @pydantic.field_validator("sbatch")
    @classmethod
    def _sbatch(cls, v):
        for key, value in v.items():
            if not re.match(r"^[a-z][a-z0-9_-]*$", key):
                raise ValueError(f"option {key!r} is not an sbatch option name (without '--')")
            if key.replace("_", "-") in _SET_BY_RMJAX:
                raise ValueError(f"option {key!r} is set by rmjax (use the [slurm] key or flag "
                                 "for it, when there is one)")
            if value is False:
                raise ValueError(f"option {key!r} = false: leave the option out instead")
        return v

    def submitit_parameters(self, name: str) -> dict[str, Any]:
        """``AutoExecutor.update_parameters`` keywords for one run's job."""
        params: dict[str, Any] = {
            "name": name, "timeout_min": self.time, "cpus_per_task": self.cpus_per_run,
            "nodes": 1, "tasks_per_node": 1, "gpus_per_node": self.gpus_per_run,
            "slurm_signal_delay_s": self.signal_delay_s,
        }
        if self.mem_gb is not None:
            params["mem_gb"] = self.mem_gb
        if self.partition:
            params["slurm_partition"] = self.partition
        if self.sbatch:
            params["slurm_additional_parameters"] = dict(self.sbatch)
        if self.setup:
            params["slurm_setup"] = params["local_setup"] = list(self.setup)
        return params


def _spec_error(exc: pydantic.ValidationError, where: str, flags: dict[str, str]) -> UserError:
    err = exc.errors()[0]
    key = str(err["loc"][0]) if err["loc"] else "<root>"
    if err["type"] == "extra_forbidden":
        valid = ", ".join(sorted(SlurmSpec.model_fields))
        return UserError(f"{where}: unknown key '{key}' (valid keys: {valid})")
    msg = err["msg"].removeprefix("Value error, ")
    name = flags.get(key, f"{where}: key '{key}'")
    return UserError(f"{name}: {msg} (got {err.get('input')!r})")


def parse_spec(table: Any, where: str) -> SlurmSpec:
    """Validate a ``[slurm]`` table; every problem is a one-line UserError naming the key."""
    if not isinstance(table, dict):
        raise UserError(f"{where}: 'slurm' must be a table ([slurm])")
    try:
        return SlurmSpec(**table)
    except pydantic.ValidationError as exc:
        raise _spec_error(exc, f"{where}: [slurm]", {}) from None


# The flag that sets each key (for error messages of overridden values).
FLAGS = {"partition": "--slurm-partition", "time": "--slurm-time",
         "cpus_per_run": "--slurm-cpus-per-run", "gpus_per_run": "--slurm-gpus-per-run",
         "mem_gb": "--slurm-mem-gb", "sbatch": "--slurm-sbatch",
         "max_requeues": "--slurm-max-requeues", "logs": "--slurm-logs"}


def with_overrides(spec: SlurmSpec, overrides: dict[str, Any]) -> SlurmSpec:
    """``spec`` with the keys given on the command line (None: not given) replaced;
    ``sbatch`` options merge over the table's."""
    given = {k: v for k, v in overrides.items() if v is not None and v != {}}
    if "sbatch" in given:
        given["sbatch"] = {**spec.sbatch, **given["sbatch"]}
    try:
        return SlurmSpec(**{**spec.model_dump(), **given})
    except pydantic.ValidationError as exc:
        raise _spec_error(exc, "[slurm]", {k: FLAGS[k] for k in given if k in FLAGS}) from None


def parse_sbatch_options(items) -> dict[str, str]:
    """``--slurm-sbatch KEY=VALUE`` (repeatable) as a dict."""
    out = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UserError(f"--slurm-sbatch {item!r}: expected KEY=VALUE (e.g. account=lab)")
        out[key.strip().removeprefix("--")] = value
    return out


def _cluster() -> str:
    """``"slurm"`` (sbatch must be here) or ``"local"`` (:data:`EXECUTOR_ENV`)."""
    try:
        import submitit  # noqa: F401
    except ImportError:
        raise UserError("--launcher slurm needs submitit: pip install 'rmjax[slurm]'") from None
    cluster = os.environ.get(EXECUTOR_ENV, "slurm")
    if cluster not in ("slurm", "local"):
        raise UserError(f"{EXECUTOR_ENV}={cluster!r}: expected 'slurm' or 'local'")
    missing = [c for c in ("sbatch", "srun") if shutil.which(c) is None]
    if cluster == "slurm" and missing:
        raise UserError(f"--launcher slurm: {missing[0]} is not on PATH (run rmjax sweep on a "
                        f"login node of the cluster; {EXECUTOR_ENV}=local runs the jobs here)")
    return cluster


def _executor(folder: pathlib.Path, spec: SlurmSpec, cluster: str, name: str):
    import submitit

    executor = submitit.AutoExecutor(folder=folder, cluster=cluster,
                                     slurm_max_num_timeout=spec.max_requeues,
                                     local_max_num_timeout=spec.max_requeues)
    executor.update_parameters(**spec.submitit_parameters(name))
    return executor


def logs_dir(exp_dir, spec: SlurmSpec) -> pathlib.Path:
    """Where submitit keeps the jobs' files: a file system the login and compute nodes share
    (results on object storage need ``logs``: submitit writes plain files)."""
    from rmjax import storage

    if spec.logs:
        return pathlib.Path(spec.logs) / exp_dir.name
    if storage.is_remote(exp_dir):
        raise UserError(f"--launcher slurm with results at {exp_dir}: set [slurm] logs (or "
                        "--slurm-logs) to a directory the compute nodes share; submitit's job "
                        "files cannot go to object storage")
    return exp_dir / LOGS_DIR


class _EarlierLocalJob:
    """A local-executor job submitted by an earlier driver (its controller's pid is its id):
    running while that process lives; then its result is read from its folder."""

    def __init__(self, folder: pathlib.Path, job_id: str):
        from submitit.local.local import LocalJob

        self._job, self.job_id = LocalJob(folder=folder, job_id=job_id), job_id
        self.paths = self._job.paths

    def done(self) -> bool:
        pid = int(self.job_id)
        proc = pathlib.Path(f"/proc/{pid}")
        if not pathlib.Path("/proc/self").is_dir():  # no procfs: is the pid in use at all
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                return True
            except PermissionError:
                pass
            return False
        try:
            state = (proc / "stat").read_text().rsplit(")", 1)[1].split()[0]
            cmdline = (proc / "cmdline").read_bytes()
        except (OSError, IndexError):
            return True
        return state == "Z" or b"submitit" not in cmdline  # a zombie, or the pid was reused

    def exception(self):
        return self._job.exception()

    def result(self):
        return self._job.result()


def earlier_job(folder: pathlib.Path, cluster: str):
    """The job an earlier ``rmjax sweep`` submitted for this run, if it is still queued or
    running (a second job would train the same run at the same time); else None."""
    try:
        record = json.loads((folder / JOB_RECORD).read_text())
        job_id = str(record["job_id"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if record.get("cluster") != cluster:
        return None
    if cluster == "local":
        job = _EarlierLocalJob(folder, job_id)
        return None if job.done() else job
    import submitit

    job = submitit.SlurmJob(folder=folder, job_id=job_id)
    # sacct's answer now; UNKNOWN (sacct no longer knows the job) counts as over here.
    state = (job.watcher.get_state(job_id, mode="force") or "UNKNOWN").upper().split()[0]
    live = state in _LIVE_SLURM_STATES and not job.paths.result_pickle.exists()
    return job if live else None


_LIVE_SLURM_STATES = {"PENDING", "RUNNING", "REQUEUED", "REQUEUE_HOLD", "REQUEUE_FED",
                      "CONFIGURING", "COMPLETING", "RESIZING", "SUSPENDED", "PREEMPTED",
                      "READY", "SIGNALING", "STAGE_OUT"}


def run_with_slurm(runs, exp_dir: pathlib.Path, spec: SlurmSpec, *, states: dict,
                   records: dict, progress: Callable, on_outcome: Callable,
                   poll_s: float = 1.0) -> None:
    """Submit one job per run, then wait, reporting each run as its job ends (``run_sweep``).

    A run whose job from an earlier call (its driver was killed, say) is still queued or
    running is not submitted again: this call waits for that job instead."""
    import contextlib

    from rmjax.sweep.launch import RunOutcome, poll_progress
    from rmjax.sweep.slurm_job import SlurmRun
    from rmjax.store.checkpoint import atomic_write_text

    if not runs:  # every run is finished: no cluster needed to report them
        return
    cluster = _cluster()
    logs = logs_dir(exp_dir, spec)
    pending = {}
    with contextlib.ExitStack() as stack:
        bars = {}
        for run in runs:
            run_dir, folder = exp_dir / run.name, logs / run.name
            run_dir.mkdir(parents=True, exist_ok=True)
            job = earlier_job(folder, cluster)
            if job is None:
                executor = _executor(folder, spec, cluster, f"{exp_dir.name}/{run.name}")
                extra = {**records[run.name], "launcher": "slurm", "slurm_cluster": cluster}
                job = executor.submit(SlurmRun(run.config.model_dump(mode="json"),
                                               str(run_dir), extra, str(pathlib.Path.cwd())))
                atomic_write_text(folder / JOB_RECORD, json.dumps(
                    {"job_id": job.job_id, "cluster": cluster, "submitted": time.time()}))
            pending[run.name] = (run, job, time.perf_counter())
            bars[run.name] = stack.enter_context(progress(run))
        seen: dict = {}
        while pending:
            for name, (run, job, t0) in list(pending.items()):
                poll_progress(run, exp_dir / name, bars.get(name), seen)
                if not job.done():
                    continue
                del pending[name]
                status = "resumed" if states.get(name) == "partial" else "done"
                exc = job.exception()
                if exc is not None:
                    on_outcome(RunOutcome(name, "failed", store.read_summary(exp_dir / name),
                                          time.perf_counter() - t0, _job_error(exc, job)))
                    continue
                poll_progress(run, exp_dir / name, bars.get(name), seen)
                on_outcome(RunOutcome(name, status, job.result(), time.perf_counter() - t0))
            if pending:
                time.sleep(poll_s)


def _job_error(exc: BaseException, job) -> str:
    """One line: the job's own exception (its last traceback line), and where its log is."""
    text = str(exc)
    lines = [ln.strip() for ln in text.split("----------------------")[1].splitlines()
             if ln.strip()] if text.count("----------------------") >= 2 else \
        [ln.strip() for ln in text.splitlines() if ln.strip()]
    last = lines[-1] if lines else type(exc).__name__
    return f"{last} (job {job.job_id}; log: {job.paths.stderr})"
