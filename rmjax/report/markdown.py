"""``<results>/<experiment>/report.md`` and ``plots/`` from the stored results alone.

For every task: a table per algorithm (seeds, steps, final metric median and 25th/75th
percentiles, steps to reach the threshold, wall time, device), the training curves with the
greedy evaluation curves beside them, and for tasks whose registry entry asks for it (the
swimmer) the path of a trained policy; then the IQM comparison of the final point.
``[report] normalise = "best"`` first adds each run's reward per step over the best any run
reached on the task (:func:`add_best_normalized`). ``rmjax plot DIR`` calls
:func:`write_report` without training; a sweep calls :func:`update_report`, which leaves a
report made from the same inputs as it is (:mod:`rmjax.report.fingerprint`).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import pathlib
import tomllib
from typing import Any

import numpy as np

from rmjax import storage
from rmjax.errors import UserError
from rmjax.report import fingerprint
from rmjax.report.aggregates import final_values
from rmjax import store
from rmjax.sweep.experiment import (BEST_NORMALIZED_METRIC, DEFAULT_NORMALIZED_THRESHOLD,
                                    ReportSpec)
from rmjax.store.checkpoint import atomic_write_text

PLOTS_DIR = "plots"


def _file_slug(text: str) -> str:
    """A task name as part of a file name (an import path's '/' and ':' replaced)."""
    import re

    return re.sub(r"[^A-Za-z0-9._-]+", "-", str(text)).strip("-") or "x"


@dataclasses.dataclass
class RunData:
    name: str
    directory: pathlib.Path
    record: dict  # config.json
    summary: dict
    metrics: Any  # pandas DataFrame or None

    @property
    def config(self) -> dict:
        return self.record.get("config", {})

    @property
    def env(self) -> str:
        return self.config.get("env", "?")

    @property
    def algo(self) -> str:
        return self.config.get("algo", "?")

    @property
    def complete(self) -> bool:
        return bool(self.summary.get("complete"))


def _experiment_order(exp_dir: pathlib.Path) -> list[str]:
    try:
        from rmjax.sweep.experiment import load_experiment, parse_experiment

        if storage.is_remote(exp_dir):
            path = exp_dir / "experiment.toml"
            text = path.read_text()
            exp = parse_experiment(tomllib.loads(text), str(path), text)
        else:
            exp = load_experiment(exp_dir / "experiment.toml")
        return [r.name for r in exp.runs]
    except (UserError, OSError, tomllib.TOMLDecodeError):
        return []


def collect_runs(exp_dir: str | pathlib.Path) -> list[RunData]:
    """Every run directory under ``exp_dir`` (a path or an fsspec URL) that has a config and
    metrics."""
    exp_dir = storage.path(exp_dir)
    found = []
    for d in sorted(p for p in exp_dir.iterdir() if p.is_dir()):
        cfg = d / "config.json"
        if not cfg.is_file() or not (d / "metrics.csv").is_file():
            continue
        try:
            record = json.loads(cfg.read_text())
            metrics = store.read_metrics(d)
        except (json.JSONDecodeError, OSError, ValueError):  # a run being written: skip it
            continue
        found.append(RunData(d.name, d, record, store.read_summary(d) or {}, metrics))
    order = {n: i for i, n in enumerate(_experiment_order(exp_dir))}
    found.sort(key=lambda r: (order.get(r.name, len(order)), r.name))
    return found


def load_report_spec(exp_dir: str | pathlib.Path) -> ReportSpec:
    """The ``[report]`` table of the experiment file copied into ``exp_dir`` (defaults if none)."""
    path = storage.path(exp_dir) / "experiment.toml"
    if not path.is_file():
        return ReportSpec()
    try:
        data = tomllib.loads(path.read_text())
        return ReportSpec(**data.get("report", {}))
    except Exception as exc:  # noqa: BLE001
        raise UserError(f"{path}: cannot read [report]: {exc}".splitlines()[0]) from None


# -- statistics --------------------------------------------------------------------------------

def steps_to_threshold(df, metric: str, threshold: float) -> tuple[float, int, int]:
    """(median over seeds of the first step with metric >= threshold (inf: never), reached, n)."""
    if df is None or metric not in df.columns or df.empty:
        return math.inf, 0, 0
    firsts = []
    for _, g in df.sort_values("step").groupby("seed"):
        hit = g.loc[g[metric].to_numpy(dtype=float) >= threshold, "step"]
        firsts.append(float(hit.iloc[0]) if len(hit) else math.inf)
    arr = np.array(firsts)
    return float(np.median(arr)), int(np.isfinite(arr).sum()), len(arr)


def _fmt(x: float | None, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{digits}g}"


def _fmt_steps(x: float) -> str:
    if not math.isfinite(x):
        return "never"
    return f"{int(x):,}"


def _fmt_time(s: float | None) -> str:
    if s is None or not math.isfinite(s):
        return "-"
    if s < 120:
        return f"{s:.1f} s"
    if s < 7200:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.2f} h"


def _learner_spec(cfg: dict):
    """The learner a stored run used (its ``learner``, else its task's default), or None."""
    from rmjax.agents import registry

    name = cfg.get("learner")
    try:
        if not name:
            from rmjax.train.defaults import default_learner

            name = default_learner(cfg.get("env", ""))
        return registry.get(name)
    except Exception:  # noqa: BLE001 - a report must not fail on a task it cannot look up
        return None


def _replay_desc(run: RunData) -> str:
    cfg = run.config
    spec = _learner_spec(cfg)
    if spec is not None and spec.driver == "online":  # tabular Q-learning: no replay
        return "tabular"
    if spec is not None and spec.driver == "on-policy":  # PPO: a rollout per iteration
        return "on-policy"
    scaled = cfg.get("scale_with_rm_states", True) and cfg.get("algo") in ("crm", "crm-rs")
    return f"{cfg.get('replay_mode', '?')}" + (", x U (original)" if scaled else "")


def run_row(run: RunData, metric: str, threshold: float | None) -> dict[str, Any]:
    vals = final_values(run.metrics, metric)
    if vals.size:
        q25, q50, q75 = np.percentile(vals, [25, 50, 75])
    else:
        q25 = q50 = q75 = math.nan
    steps = int(run.metrics["step"].max()) if run.metrics is not None and len(run.metrics) else 0
    seeds = int(run.metrics["seed"].nunique()) if run.metrics is not None and len(run.metrics) \
        else run.config.get("seeds", 0)
    row = {"algo": run.algo, "run": run.name, "seeds": seeds, "steps": steps,
           "target_steps": run.config.get("steps"), "complete": run.complete,
           "median": float(q50), "q25": float(q25), "q75": float(q75),
           "wall_time_s": run.summary.get("wall_time_s"), "device": run.record.get("device", "?"),
           "replay": _replay_desc(run)}
    if threshold is not None:
        med, reached, n = steps_to_threshold(run.metrics, metric, threshold)
        row.update(threshold_steps=med, reached=reached, reached_of=n)
    return row


# -- normalise = "best" ------------------------------------------------------------------------

def _task_columns(df, prefix: str) -> list[str]:
    """``<prefix><k>`` for k = 0, 1, ... as far as the metrics have them (round robins)."""
    cols = []
    while df is not None and f"{prefix}{len(cols)}" in df.columns:
        cols.append(f"{prefix}{len(cols)}")
    return cols


def best_rates(env_runs: list[RunData]) -> np.ndarray:
    """Per task of ``env_runs``' task (one entry for a single task): the best reward per step
    that any episode of any of these runs reached (the running maximum the runs record,
    ``best_reward_per_step`` or ``best_reward_per_step_t<k>``), NaN where none ended."""
    per_run = []
    for r in env_runs:
        cols = _task_columns(r.metrics, "best_reward_per_step_t") or (
            ["best_reward_per_step"] if r.metrics is not None
            and "best_reward_per_step" in r.metrics.columns else [])
        if not cols:
            raise UserError(f"{r.directory}: metrics.csv has no best_reward_per_step columns "
                            "(recorded before normalise = 'best' existed): rerun it, or set "
                            "[report] normalise = \"none\"")
        per_run.append(r.metrics[cols].to_numpy(dtype=float))
    sizes = {a.shape[1] for a in per_run}
    if len(sizes) > 1:
        raise UserError(f"{env_runs[0].env}: its runs record different numbers of tasks "
                        f"({sorted(sizes)}): normalise = 'best' needs the same tasks in all")
    stacked = np.concatenate(per_run, axis=0)
    seen = np.isfinite(stacked).any(axis=0)
    return np.where(seen, np.where(np.isfinite(stacked), stacked, -np.inf).max(axis=0), np.nan)


def add_best_normalized(env_runs: list[RunData]) -> np.ndarray:
    """Add :data:`BEST_NORMALIZED_METRIC` to every run's metrics: each episode's reward per
    step over its task's best (:func:`best_rates`), averaged over the run's window, as the
    original's ``export_results.py`` does for the water world. A round robin sums the
    per-task shares of the window's mean (``reward_per_step_share_t<k>``) over each task's
    best; a single task divides ``reward_per_step``. A task whose best is not positive
    makes the column NaN. Returns the best rates."""
    best = best_rates(env_runs)
    scale = np.where(best > 0, best, np.nan)
    for r in env_runs:
        shares = _task_columns(r.metrics, "reward_per_step_share_t")
        if shares:
            values = (r.metrics[shares].to_numpy(dtype=float) / scale).sum(axis=1)
            if not np.isfinite(scale).all():
                values = np.full(len(r.metrics), np.nan)
        else:
            values = r.metrics["reward_per_step"].to_numpy(dtype=float) / scale[0]
        r.metrics[BEST_NORMALIZED_METRIC] = values
    return best


def _windows(env_runs: list[RunData]) -> str:
    found = sorted({r.config.get("stats_window") for r in env_runs} - {None})
    return ", ".join(f"{w:,}" for w in found) or "?"


# -- the report --------------------------------------------------------------------------------

def run_labels(env: str, env_runs: list[RunData]) -> list[str]:
    """Each run's label in the plots and comparisons of task ``env``: its algo where that is
    unique among the task's runs, else its name without the task (``cpb__abstract-mdp``), so
    that the same variant has the same label on every task (the cross-task aggregates)."""
    prefix = f"{env}__"
    return [r.algo if sum(x.algo == r.algo for x in env_runs) == 1
            else (r.name[len(prefix):] if r.name.startswith(prefix) else r.name)
            for r in env_runs]


def baseline_as_label(baseline: str | None, stat_tasks: list[tuple]) -> str | None:
    """The ``[report] baseline`` key as a run label: a label as it is, a full run name
    (``<env>__<label>``, as ``rmjax sweep --list`` prints it) as its label."""
    if baseline is None:
        return None
    for env, _, curves in stat_tasks:
        for lab, _, _ in curves:
            if baseline in (lab, f"{env}__{lab}"):
                return lab
    return baseline


GREEDY_COUNTERPART = {"reward_per_step": "eval_reward_per_step",
                      "normalized_reward_per_step": "normalized_eval_reward_per_step",
                      "episode_return": "eval_return"}


def greedy_metric(metric: str, frames) -> str | None:
    """The greedy-evaluation column that matches the training ``metric`` (``eval_*``), when
    one of ``frames`` (metrics DataFrames) has a value in it; None otherwise (the metric is
    already a greedy one, has no greedy counterpart, or the runs did not evaluate)."""
    col = GREEDY_COUNTERPART.get(metric)
    if col is None:
        return None
    for df in frames:
        if df is not None and col in df.columns and df[col].notna().any():
            return col
    return None


def _markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _swimmer_rollout_plot(run: RunData, metric: str, path: pathlib.Path) -> str | None:
    from rmjax.report import plots

    vals = run.metrics.sort_values("step").groupby("seed").tail(1) \
        if run.metrics is not None and metric in run.metrics.columns else None
    seeds = sorted(run.metrics["seed"].unique()) if run.metrics is not None else [0]
    best = 0
    if vals is not None and len(vals):
        v = vals.set_index("seed")[metric].astype(float).fillna(-math.inf)
        best = seeds.index(v.idxmax()) if v.idxmax() in seeds else 0
    rollout = plots.rollout_greedy(run.directory, seed_index=best)
    plots.swimmer_path(rollout, path, title=f"{run.name}, seed {seeds[best]} (best final "
                                            f"{metric.replace('_', ' ')})")
    return None


def first_event_rows(run: RunData, event: str, label: str | None = None) -> list[list[str]]:
    """Per seed of ``run``: the first step at which the cumulative count ``event`` (e.g. the
    swimmer's ``laps``) is at least 1, the count at the last point, and the last greedy
    evaluation's reward per step, each row led by ``label`` (default: the run's algo). Empty
    when the metrics have no such column."""
    df = run.metrics
    if df is None or event not in df.columns or df.empty:
        return []
    out = []
    for seed, g in df.sort_values("step").groupby("seed"):
        hit = g[g[event] >= 1]
        first = f"{int(hit['step'].iloc[0]):,}" if len(hit) else "never"
        ev = g["eval_reward_per_step"].iloc[-1] if "eval_reward_per_step" in g else math.nan
        out.append([label or run.algo, str(seed), first, f"{g[event].iloc[-1]:,.0f}",
                    _fmt(ev)])
    return out


def event_rate_row(run: RunData, events: list[str]) -> list[str] | None:
    """Per episode, pooled over ``run``'s seeds: each cumulative ``events`` column over the
    last interval between metric points and over the whole run, with the episodes and their
    mean length in the last interval (steps / episodes); ``–`` for an event the run did not
    record. ``None`` without any of them."""
    df = run.metrics
    if df is None or df.empty or "episodes" not in df.columns:
        return None
    cols = [e for e in events if e in df.columns]
    if not cols:
        return None
    last, before, total = {}, {}, {}
    for _, g in df.sort_values("step").groupby("seed"):
        end = g.iloc[-1]
        prev = g.iloc[-2] if len(g) > 1 else None
        for k in ["episodes", "step", *cols]:
            start = 0.0 if prev is None else float(prev[k])
            last[k] = last.get(k, 0.0) + float(end[k]) - start
            total[k] = total.get(k, 0.0) + float(end[k])
        before["from"] = min(before.get("from", math.inf), 0 if prev is None else prev["step"])
    n_last, n_all = last["episodes"], total["episodes"]

    def per(d, k, n):
        return d[k] / n if n > 0 else math.nan

    cells = [run.algo, f"`{run.name}`",
             f"{int(before['from']):,}-{int(df['step'].max()):,}", f"{n_last:,.0f}",
             _fmt(per(last, "step", n_last), 3)]
    cells += [_fmt(per(last, k, n_last), 3) if k in cols else "–" for k in events]
    cells += [f"{n_all:,.0f}"] + [_fmt(per(total, k, n_all), 3) if k in cols else "–"
                                  for k in events]
    return cells


MIN_SEEDS_FOR_INTERVALS = 5  # below it the report says its intervals mean little


def fewer_seeds_than(runs, n: int) -> list[tuple[str, int]]:
    """``(run name, seeds)`` of the runs with results from fewer than ``n`` seeds."""
    out = []
    for r in runs:
        if r.metrics is not None and not r.metrics.empty and "seed" in r.metrics:
            k = int(r.metrics["seed"].nunique())
            if k < n:
                out.append((r.name, k))
    return out


def write_report(exp_dir: str | pathlib.Path, spec: ReportSpec | None = None, *,
                 swimmer_path: bool | None = None, location: str | None = None) -> pathlib.Path:
    """Write ``plots/*.png`` and ``report.md`` under ``exp_dir`` from its stored runs.

    ``exp_dir`` may be an fsspec URL (:func:`_write_remote_report`); ``location`` is the
    name the report gives its results (default ``exp_dir``)."""
    from rmjax.envs import registry
    from rmjax.report import plots, reference

    if storage.is_remote(exp_dir):
        return _write_remote_report(storage.path(exp_dir), spec, swimmer_path)
    exp_dir = pathlib.Path(exp_dir)
    if not exp_dir.is_dir():
        raise UserError(f"{exp_dir}: no such results directory")
    spec = spec or load_report_spec(exp_dir)
    runs = collect_runs(exp_dir)
    if not runs:
        raise UserError(f"{exp_dir}: no runs with results (expected <run>/config.json and "
                        "<run>/metrics.csv)")
    do_path = spec.swimmer_path if swimmer_path is None else swimmer_path
    inputs = fingerprint.inputs_fingerprint(exp_dir, spec, _report_options(do_path, location))
    plot_dir = exp_dir / PLOTS_DIR
    plot_dir.mkdir(exist_ok=True)

    name = exp_dir.name
    description = ""
    exp_file = exp_dir / "experiment.toml"
    if exp_file.is_file():
        try:
            data = tomllib.loads(exp_file.read_text())
            name = data.get("name", name)
            description = data.get("description", "")
        except tomllib.TOMLDecodeError:
            pass

    envs = list(dict.fromkeys(r.env for r in runs))
    out = [f"# Experiment `{name}`", ""]
    if description:
        out += [description.strip(), ""]
    devices = sorted({r.record.get("device", "?") for r in runs})
    commits = sorted({str(r.record.get("git_commit")) for r in runs})
    any_threshold = any(spec.threshold_for(env) is not None for env in envs)
    out += [f"Generated {datetime.datetime.now().isoformat(timespec='seconds')} from "
            f"`{location or exp_dir}` ({len(runs)} runs; device: {', '.join(devices)}; "
            f"git commit: {', '.join(c[:12] for c in commits)}).", "",
            "Each run trains all its seeds in one vmapped call; runs execute one after the "
            "other (or as Ray tasks). Final values are each seed's metric at its last "
            "evaluation point" + (
                "; *steps to threshold* is the median over seeds of the first evaluation "
                "point whose metric reaches the threshold (*never* when the median seed does "
                "not reach it; a normalised metric's threshold is "
                f"{DEFAULT_NORMALIZED_THRESHOLD:g} unless `[report] threshold` sets one)"
                if any_threshold else "") + ". *Greedy* curves show the greedy policy's "
            "evaluation episodes at each evaluation point (`eval_*` columns), beside the "
            "training curves (the exploring policy's episodes).", ""]

    comparison_panels = []
    by_metric: dict[str, list[tuple[str, dict[str, np.ndarray]]]] = {}
    notes = []
    for env in envs:
        env_runs = [r for r in runs if r.env == env]
        metric = spec.metric_for(env)
        threshold = spec.threshold_for(env)
        out += [f"## {env}", "", f"Metric: `{metric}`" +
                (f"; threshold {threshold:g}." if threshold is not None else ".")]
        if "eval" not in metric and _windows(env_runs) != "?":
            out += [f"Each point averages the last {_windows(env_runs)} training episodes "
                    "(`stats_window`)."]
        out += [""]
        window = spec.window_for(env)
        if window is not None and any(r.config.get("stats_window") != window for r in env_runs):
            notes.append(f"{env}: `[report] window = {window}` but some runs were trained "
                         f"with another `stats_window` ({_windows(env_runs)}); rerun them")
        if spec.normalise == "best":
            best = add_best_normalized(env_runs)
            out += ["Normalised by the best: each episode's reward per step divided by the "
                    "best reward per step any episode of any run below reached on its task "
                    "(as the original's `export_results.py` for the water world): "
                    + ", ".join(_fmt(b) for b in best) + ".", ""]
            if not (best > 0).all():
                notes.append(f"{env}: no episode of any run reached a positive reward per "
                             "step on some task, so its normalised curve is undefined (NaN)")
        header = ["algo", "run", "seeds", "steps", f"final median", "q25", "q75"]
        if threshold is not None:
            header += [f"steps to {threshold:g}", "seeds reaching"]
        header += ["wall time", "device", "replay"]
        rows = []
        for r in env_runs:
            row = run_row(r, metric, threshold)
            steps = f"{row['steps']:,}" + ("" if row["complete"] else
                                          f" of {row['target_steps']:,} (incomplete)")
            cells = [row["algo"], f"`{row['run']}`", str(row["seeds"]), steps,
                     _fmt(row["median"]), _fmt(row["q25"]), _fmt(row["q75"])]
            if threshold is not None:
                cells += [_fmt_steps(row["threshold_steps"]),
                          f"{row['reached']}/{row['reached_of']}"]
            cells += [_fmt_time(row["wall_time_s"]), row["device"], row["replay"]]
            rows.append(cells)
        out += [_markdown_table(header, rows), ""]

        curve_path = plot_dir / f"curves_{_file_slug(env)}.png"
        labels = run_labels(env, env_runs)
        overlay = reference.task_overlay(spec.reference, env, env_runs, labels, metric,
                                         steps=spec.reference_steps)
        plots.learning_curves([(lab, r.metrics) for lab, r in zip(labels, env_runs)], metric,
                              curve_path, title=f"{env}: {metric.replace('_', ' ')} (training)",
                              threshold=threshold, reference=overlay and overlay.bands)
        images = [f"![learning curves for {env}]({PLOTS_DIR}/{curve_path.name})"]
        greedy = greedy_metric(metric, [r.metrics for r in env_runs])
        if greedy is not None:
            # The reference overlay stays on the training figure: the original's curves are
            # training curves.
            greedy_path = plot_dir / f"greedy_curves_{_file_slug(env)}.png"
            plots.learning_curves([(lab, r.metrics) for lab, r in zip(labels, env_runs)],
                                  greedy, greedy_path,
                                  title=f"{env}: {greedy.replace('_', ' ')} (greedy)",
                                  threshold=threshold)
            images.append(f"![greedy evaluation curves for {env}]"
                          f"({PLOTS_DIR}/{greedy_path.name})")
        out += [" ".join(images), ""]
        if overlay is not None:
            out += overlay.lines
            notes += overlay.notes

        cols = [e for e in spec.events
                if any(r.metrics is not None and e in r.metrics.columns for r in env_runs)]
        ev_rows = [row for r in env_runs if (row := event_rate_row(r, cols)) is not None]
        if ev_rows:
            out += ["Per episode: each event counted over an interval's steps, divided by "
                    "the episodes that ended in it (all seeds pooled), over the last interval "
                    "between metric points and over the whole run. Length: environment steps "
                    "per episode.", "",
                    _markdown_table(["algo", "run", "last interval (steps)", "episodes",
                                     "length", *[f"{e} / ep." for e in cols],
                                     "episodes (run)", *[f"{e} / ep. (run)" for e in cols]],
                                    ev_rows), ""]

        lap_rows = [row for r, lab in zip(env_runs, run_labels(env, env_runs))
                    for row in first_event_rows(r, "laps", lab)]
        if lap_rows:
            out += ["Laps per seed (the RM's completed cycles; *first* is the first evaluation "
                    "point at which the seed had completed one):", "",
                    _markdown_table(["algo", "seed", "first lap at step", "laps by the end",
                                     "final greedy reward per step"], lap_rows), ""]

        if "swimmer_path" in registry.entry_or_default(env).report_plots and do_path:
            for r in env_runs:
                p = plot_dir / f"path_{r.name}.png"
                try:
                    _swimmer_rollout_plot(r, metric, p)
                except Exception as exc:  # noqa: BLE001 - a plot must not lose the report
                    notes.append(f"swimmer path for `{r.name}` skipped: "
                                 f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
                    continue
                out += [f"![head path, {r.name}]({PLOTS_DIR}/{p.name})", ""]

        scores = {lab: final_values(r.metrics, metric) for lab, r in zip(labels, env_runs)}
        scores = {k: v for k, v in scores.items() if v.size}
        if scores:
            by_metric.setdefault(metric, []).append((env, scores))

    # IQM comparison at the final point.
    method = None
    iqm_rows = []
    for metric, items in by_metric.items():
        for env, scores in items:
            est, method = plots.interval_estimates({k: v[:, None] for k, v in scores.items()},
                                                   reps=spec.bootstrap_reps)
            comparison_panels.append({"title": env, "metric": metric, "estimates": est})
            iqm_rows += [[env, algo, _fmt(m), f"[{_fmt(lo)}, {_fmt(hi)}]", str(scores[algo].size)]
                         for algo, (m, lo, hi) in est.items()]
        # Aggregate over tasks that share a (normalised) metric, as rliable's stratified bootstrap.
        if len(items) > 1 and metric.startswith("normalized"):
            common = set.intersection(*[set(s) for _, s in items])
            agg = {}
            for algo in sorted(common, key=lambda a: list(items[0][1]).index(a)):
                cols = [s[algo] for _, s in items]
                n = min(c.size for c in cols)
                agg[algo] = np.stack([c[:n] for c in cols], axis=1)
            if agg:
                est, method = plots.interval_estimates(agg, reps=spec.bootstrap_reps)
                title = "all of " + ", ".join(e for e, _ in items)
                comparison_panels.append({"title": title, "metric": metric, "estimates": est})
                iqm_rows += [[title, algo, _fmt(m), f"[{_fmt(lo)}, {_fmt(hi)}]",
                              str(agg[algo].size)] for algo, (m, lo, hi) in est.items()]
    if comparison_panels:
        cmp_path = plots.final_comparison(comparison_panels, plot_dir / "final_iqm.png")
        out += ["## Final-point comparison", "",
                f"Interquartile mean over seeds of each task's metric at the final point, with "
                f"95% confidence intervals ({method}, {spec.bootstrap_reps} resamples).", "",
                _markdown_table(["task", "algo", "IQM", "95% CI", "scores"], iqm_rows), "",
                f"![final-point IQM]({PLOTS_DIR}/{cmp_path.name})", ""]
        few = fewer_seeds_than(runs, MIN_SEEDS_FOR_INTERVALS)
        if few:
            out += [f"**Fewer than {MIN_SEEDS_FOR_INTERVALS} seeds** in "
                    + ", ".join(f"`{name}` ({n})" for name, n in few)
                    + ": bootstrap intervals and probabilities over so few seeds say little; "
                    "read them as a description of these seeds, not as a test.", ""]
    # rliable's aggregates: probability of improvement over CPB, performance profiles, IQM
    # over training (rmjax.report.aggregates), labelled as in the tables above.
    from rmjax.report import aggregates

    stat_tasks = []
    for env in envs:
        env_runs = [r for r in runs if r.env == env]
        labels = run_labels(env, env_runs)
        stat_tasks.append((env, spec.metric_for(env),
                           [(lab, r.algo, r.metrics) for lab, r in zip(labels, env_runs)]))
    baseline = baseline_as_label(spec.baseline, stat_tasks)
    out += aggregates.report_sections(stat_tasks, reps=spec.bootstrap_reps, plot_dir=plot_dir,
                                      plots_prefix=PLOTS_DIR, baseline=baseline)
    all_labels = sorted({lab for _, _, curves in stat_tasks for lab, _, _ in curves})
    if baseline is not None and baseline not in all_labels:
        notes.append(f"`[report] baseline = \"{spec.baseline}\"` names no run (labels: "
                     f"{', '.join(all_labels)}); the probability of improvement used each "
                     "task's CPB run instead")
    if notes:
        out += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    path = exp_dir / "report.md"
    atomic_write_text(path, "\n".join(out))
    fingerprint.write(exp_dir, inputs, path, plot_dir)
    return path


def _report_options(swimmer_path: bool, location: str | None) -> dict:
    return {"swimmer_path": bool(swimmer_path), "location": location}


def report_is_current(exp_dir: str | pathlib.Path, spec: ReportSpec | None = None, *,
                      swimmer_path: bool | None = None) -> bool:
    """Whether ``exp_dir``'s report was made from exactly its present inputs (runs, settings,
    rmjax source; :mod:`rmjax.report.fingerprint`) and all its files are still there. Always
    False for a remote ``exp_dir``."""
    if storage.is_remote(exp_dir):
        return False
    exp_dir = pathlib.Path(exp_dir)
    if not exp_dir.is_dir():
        return False
    spec = spec or load_report_spec(exp_dir)
    do_path = spec.swimmer_path if swimmer_path is None else swimmer_path
    inputs = fingerprint.inputs_fingerprint(exp_dir, spec, _report_options(do_path, None))
    return fingerprint.is_current(exp_dir, inputs)


def update_report(exp_dir: str | pathlib.Path, spec: ReportSpec | None = None, *,
                  swimmer_path: bool | None = None) -> tuple[pathlib.Path, bool]:
    """``(report path, written)``: :func:`write_report` unless the report is current
    (:func:`report_is_current`), as a rerun of a finished, unchanged sweep finds it."""
    if report_is_current(exp_dir, spec, swimmer_path=swimmer_path):
        return storage.path(exp_dir) / "report.md", False
    return write_report(exp_dir, spec, swimmer_path=swimmer_path), True


def _write_remote_report(exp_dir, spec: ReportSpec | None, swimmer_path: bool | None):
    """The report of a remote experiment: its files downloaded into a temporary directory
    (without TensorBoard events; checkpoints only for a swimmer rollout), the report made
    there, then ``plots/`` and ``report.md`` (last) uploaded."""
    import tempfile

    if not exp_dir.is_dir():
        raise UserError(f"{exp_dir}: no such results directory")
    spec = spec or load_report_spec(exp_dir)
    do_path = spec.swimmer_path if swimmer_path is None else swimmer_path

    def wanted(rel: str) -> bool:
        parts = rel.split("/")
        if "tb" in parts[1:2] or parts[0] in (PLOTS_DIR, "report.md"):
            return False
        return do_path or not any(p.startswith("checkpoint.") for p in parts)

    with tempfile.TemporaryDirectory(prefix="rmjax-report-") as tmp:
        local = pathlib.Path(tmp) / exp_dir.name
        storage.download(exp_dir, local, keep=wanted)
        write_report(local, spec, swimmer_path=do_path, location=str(exp_dir))
        plots_out = {f"{PLOTS_DIR}/{p.name}": p.read_bytes()
                     for p in sorted((local / PLOTS_DIR).glob("*")) if p.is_file()}
        storage.upload(plots_out, exp_dir)
        storage.upload({"report.md": (local / "report.md").read_bytes()}, exp_dir)
    return exp_dir / "report.md"
