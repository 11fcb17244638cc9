"""``rmjax sweep FILE`` (run an experiment) and ``rmjax plot DIR`` (report from stored results)."""

from __future__ import annotations

import contextlib
import math

import click

from rmjax.cli import cli
from rmjax.cli.layout import layout_options, resolve_processes
from rmjax.cli.outdir import output_errors, prepare_output_dir


def _fmt(x) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.4g}"


def _final_table(result, console) -> None:
    from rich.table import Table

    table = Table(title=f"experiment {result.experiment.name} -> {result.directory}")
    # Nothing is cut off ("…"): a narrow terminal folds cells over lines, and the run names
    # (what --only takes) keep one line each as long as the other columns leave room.
    longest = max((len(o.name) for o in result.outcomes), default=3)
    for col in ("run", "status", "seeds", "steps", "final median", "metric", "time"):
        table.add_column(col, justify="left" if col in ("run", "status", "metric") else "right",
                         overflow="fold",
                         min_width=min(longest, max(20, console.width - 80)) if col == "run"
                         else None)
    spec = result.experiment.report
    for o in result.outcomes:
        run = result.experiment.run(o.name)
        metric = spec.metric_for(run.config.env)
        s = o.summary or {}
        value = s.get(metric, {}).get("median") if isinstance(s.get(metric), dict) else None
        status = o.status if o.error is None else f"failed: {o.error}"
        table.add_row(o.name, status, str(run.config.seeds), f"{s.get('steps', 0):,}",
                      _fmt(value), metric.replace("normalized_", "norm. ").replace(
                          "reward_per_step", "reward/step"), f"{o.seconds:.1f} s")
    console.print(table)


@cli.command("sweep")
@click.argument("experiment_file", type=click.Path(dir_okay=False))
@click.option("--results", "results", type=click.Path(file_okay=False), default=None,
              help="result store root, a directory or an fsspec URL (s3://bucket/prefix); runs "
                   "go to RESULTS/<experiment>/<run> [default: the file's [sweep] results, "
                   "else results]")
@click.option("--only", multiple=True, metavar="RUN",
              help="run only the runs matching this name or shell pattern (repeatable)")
@click.option("--launcher", type=click.Choice(["local", "ray", "slurm"]), default="local",
              show_default=True,
              help="run here, one run after another, as Ray tasks, or as Slurm jobs")
@click.option("--address", default="local", show_default=True,
              help="Ray: 'local' starts a local Ray instance, else a cluster address")
@click.option("--ray-cpus-per-run", type=float, default=1.0, show_default=True,
              help="Ray: CPUs reserved by each run's task")
@click.option("--slurm-partition", metavar="NAME", help="Slurm: partition ([slurm] partition)")
@click.option("--slurm-time", metavar="TIME",
              help="Slurm: time limit of each job, minutes or H:M:S / D-H:M ([slurm] time)")
@click.option("--slurm-cpus-per-run", type=int, metavar="N",
              help="Slurm: CPUs of each run's job ([slurm] cpus_per_run)")
@click.option("--slurm-gpus-per-run", type=int, metavar="N",
              help="Slurm: GPUs of each run's job ([slurm] gpus_per_run)")
@click.option("--slurm-mem-gb", type=float, metavar="GB",
              help="Slurm: memory of each run's job ([slurm] mem_gb)")
@click.option("--slurm-sbatch", multiple=True, metavar="KEY=VALUE",
              help="Slurm: an extra sbatch option, e.g. account=lab (repeatable; [slurm] sbatch)")
@click.option("--slurm-max-requeues", type=int, metavar="N",
              help="Slurm: requeues of a job that reaches its time limit ([slurm] max_requeues)")
@click.option("--slurm-logs", metavar="DIR",
              help="Slurm: directory for submitit's job files and logs ([slurm] logs)")
@layout_options
@click.option("--no-progress", is_flag=True, help="no progress bars")
@click.option("--no-report", is_flag=True, help="do not write report.md and plots at the end")
@click.option("--list", "list_runs", is_flag=True, help="list the runs and their state; train nothing")
@click.option("--no-tensorboard", is_flag=True,
              help="no TensorBoard event files in the runs' tb/ (local launcher)")
def sweep_command(experiment_file, results, only, launcher, address, ray_cpus_per_run,
                  slurm_partition, slurm_time, slurm_cpus_per_run, slurm_gpus_per_run,
                  slurm_mem_gb, slurm_sbatch, slurm_max_requeues, slurm_logs, processes, watchdog,
                  no_progress, no_report, list_runs, no_tensorboard):
    """Run every run of EXPERIMENT_FILE (TOML) into the result store, then write the report.

    Finished runs are skipped and unfinished ones resume from their checkpoint, so an
    interrupted sweep continues where it stopped when run again.
    """
    from rich.console import Console

    from rmjax.train.compile_cache import enable_compilation_cache
    from rmjax.cli.precision import slow_bfloat16_warning
    from rmjax.errors import UserError
    from rmjax.sweep.experiment import load_experiment
    from rmjax.sweep.slurm_launcher import FLAGS, parse_sbatch_options
    from rmjax.sweep.sweep import check_existing, experiment_dir, run_sweep

    experiment = load_experiment(experiment_file)
    slurm_options = {"partition": slurm_partition, "time": slurm_time,
                     "cpus_per_run": slurm_cpus_per_run, "gpus_per_run": slurm_gpus_per_run,
                     "mem_gb": slurm_mem_gb, "sbatch": parse_sbatch_options(slurm_sbatch),
                     "max_requeues": slurm_max_requeues, "logs": slurm_logs}
    given = [FLAGS[k] for k, v in slurm_options.items() if v not in (None, {})]
    if given and launcher != "slurm":
        raise UserError(f"{given[0]} applies to --launcher slurm only (got --launcher {launcher})")
    results = results or experiment.results or "results"
    console = Console(stderr=True)
    if list_runs:
        exp_dir = experiment_dir(experiment, results)
        for run in experiment.select(only):
            state = check_existing(run, exp_dir / run.name)
            c = run.config
            click.echo(f"{run.name}\t{state}\t{c.seeds} seeds x {c.steps:,} steps")
        return
    prepare_output_dir(results, "--results")  # a path under a file, read-only, a full disk
    enable_compilation_cache()
    warning = slow_bfloat16_warning([run.config for run in experiment.select(only)])
    if warning:
        console.print(warning, markup=False, highlight=False)

    def progress(run):
        if no_progress:
            return contextlib.nullcontext(None)
        from rmjax.cli.progress import training_progress

        return training_progress(f"{run.name} x{run.config.seeds}", run.config.steps)

    def on_outcome(o):
        if o.status == "skipped":
            console.print(f"[dim]{o.name}: already complete, skipped[/dim]")
        elif o.status == "failed":
            console.print(f"[red]{o.name}: failed: {o.error}[/red]")

    with output_errors(results, "--results"):
        result = run_sweep(experiment, results, only=only, progress=progress,
                           on_outcome=on_outcome,
                           launcher=None if launcher == "local" else launcher, address=address,
                           ray_options={"cpus_per_run": ray_cpus_per_run},
                           slurm_options=slurm_options,
                           write_report=not no_report, processes=resolve_processes(processes),
                           watchdog_s=watchdog, tensorboard=not no_tensorboard)
    _final_table(result, console)
    if not no_report:
        click.echo(f"report: {result.directory / 'report.md'}" + (
            "" if result.report_written else " (up to date: these results made it)"))
    if result.failed:
        raise SystemExit(1)


@cli.command("plot")
@click.argument("results_dir", type=click.Path(file_okay=False))
@click.option("--no-swimmer-path", is_flag=True,
              help="skip the swimmer rollout (it loads the checkpoint and compiles the env)")
def plot_command(results_dir, no_swimmer_path):
    """Regenerate RESULTS_DIR/report.md and RESULTS_DIR/plots/ from stored results."""
    from rmjax import storage
    from rmjax.report.markdown import write_report

    path = storage.path(results_dir)
    if not no_swimmer_path:
        from rmjax.train.compile_cache import enable_compilation_cache

        enable_compilation_cache()
    with output_errors(path, "RESULTS_DIR"):
        report = write_report(path, swimmer_path=False if no_swimmer_path else None)
    click.echo(f"report: {report}")
