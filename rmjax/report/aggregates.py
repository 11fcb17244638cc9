"""rliable's aggregate statistics for the report (Agarwal et al., NeurIPS 2021).

Stratified-bootstrap 95% intervals from ``rliable.library``: the IQM of final scores
(:func:`interval_estimates`), the probability of improvement
(:func:`probability_of_improvement`), performance profiles (:func:`performance_profiles`) and
the IQM at every evaluation point (:func:`iqm_over_steps`). :func:`report_sections` turns a
report's runs into the markdown and figures under ``plots/``; :func:`seeded` seeds rliable's
global generator for one computation. There is no fallback: without ``rliable.library``,
:func:`rliable_library` raises a one-line :class:`~rmjax.errors.UserError`. Details:
docs/experiments.md, "The report" and "Module notes: aggregates".
"""

from __future__ import annotations

import contextlib
import math
import pathlib
from typing import Any, Iterator

import numpy as np

from rmjax.errors import UserError
from rmjax.report import style

METHOD = "rliable stratified bootstrap"
BASELINE_ALGO = "cpb"
PROFILE_POINTS = 41


def rliable_library():
    """``(rliable.library, rliable.metrics)``; a clear UserError when they do not import."""
    try:
        from rliable import library, metrics
    except Exception as exc:  # noqa: BLE001 - ImportError, or arch's own errors at import
        raise UserError(
            f"the report's statistics need rliable, but 'rliable.library' does not import "
            f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}); "
            "install the pinned set: pip install -r requirements.lock (rliable 1.2 needs "
            "arch<8, and arch 7 needs pandas<3)") from None
    return library, metrics


@contextlib.contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Seed NumPy's global generator (rliable's bootstrap uses it); restore it after."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _matrix(scores) -> np.ndarray:
    a = np.asarray(scores, dtype=float)
    return a.reshape(len(a), -1)


# -- statistics --------------------------------------------------------------------------------

def final_values(df, metric: str) -> np.ndarray:
    """The metric at each seed's last evaluation point (NaNs dropped)."""
    if df is None or metric not in df.columns or df.empty:
        return np.array([])
    last = df.sort_values("step").groupby("seed").tail(1)
    vals = last[metric].to_numpy(dtype=float)
    return vals[np.isfinite(vals)]


def interval_estimates(score_dict: dict[str, np.ndarray], reps: int = 2000,
                       seed: int = 0) -> dict[str, tuple[float, float, float]]:
    """``{algo: (iqm, lo, hi)}`` of ``score_dict[algo]`` (``[num_runs, num_tasks]``)."""
    rly, rmetrics = rliable_library()
    scores = {k: _matrix(v) for k, v in score_dict.items()}
    with seeded(seed):
        point, ci = rly.get_interval_estimates(
            scores, lambda x: np.array([rmetrics.aggregate_iqm(x)]), reps=reps)
    return {k: (float(point[k][0]), float(ci[k][0][0]), float(ci[k][1][0])) for k in scores}


def probability_of_improvement(x, y, reps: int = 2000,
                               seed: int = 0) -> tuple[float, float, float]:
    """P(X > Y) with its CI; ``x`` ``[runs_x, tasks]``, ``y`` ``[runs_y, tasks]``."""
    rly, rmetrics = rliable_library()
    x, y = _matrix(x), _matrix(y)
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"x and y cover different numbers of tasks ({x.shape[1]}, "
                         f"{y.shape[1]})")
    with seeded(seed):
        point, ci = rly.get_interval_estimates(
            {"x,y": (x, y)}, rmetrics.probability_of_improvement, reps=reps)
    lo, hi = np.ravel(ci["x,y"])[:2]
    return float(point["x,y"]), float(lo), float(hi)


def profile_taus(score_dict: dict[str, np.ndarray], points: int = PROFILE_POINTS) -> np.ndarray:
    """Thresholds spanning every score (a little beyond, so profiles reach 1 and 0)."""
    vals = np.concatenate([_matrix(v).ravel() for v in score_dict.values()])
    vals = vals[np.isfinite(vals)]
    lo, hi = (float(vals.min()), float(vals.max())) if vals.size else (0.0, 1.0)
    pad = 0.05 * (hi - lo) if hi > lo else 0.5
    return np.linspace(lo - pad, hi + pad, points)


def performance_profiles(score_dict: dict[str, np.ndarray], taus: np.ndarray,
                         reps: int = 2000, seed: int = 0
                         ) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``{algo: (fraction of runs > tau, lo, hi)}`` over ``taus`` (rliable's run-score
    distribution, pooled over tasks)."""
    rly, _ = rliable_library()
    scores = {k: _matrix(v) for k, v in score_dict.items()}
    with seeded(seed):
        profiles, cis = rly.create_performance_profile(scores, np.asarray(taus), reps=reps)
    return {k: (np.asarray(profiles[k], float), np.asarray(cis[k][0], float),
                np.asarray(cis[k][1], float)) for k in scores}


def iqm_per_step(scores: np.ndarray) -> np.ndarray:
    """IQM over runs and tasks at every step of ``scores`` ``[runs, tasks, steps]``:
    rliable's ``aggregate_iqm`` (scipy's ``trim_mean(x, 0.25)``: the mean of the sorted
    values ``[n // 4 : n - n // 4]``) of each ``scores[..., t]``, vectorised over steps."""
    s = np.asarray(scores, dtype=float)
    s = np.sort(s.reshape(-1, s.shape[-1]), axis=0)
    cut = int(0.25 * s.shape[0])
    return s[cut:s.shape[0] - cut].mean(axis=0)


def iqm_over_steps(score_dict: dict[str, np.ndarray], reps: int = 2000, seed: int = 0
                   ) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``{algo: (iqm, lo, hi)}`` per step of ``score_dict[algo]`` (``[runs, tasks, steps]``)."""
    rly, _ = rliable_library()
    scores = {k: np.asarray(v, dtype=float) for k, v in score_dict.items()}
    with seeded(seed):
        point, ci = rly.get_interval_estimates(scores, iqm_per_step, reps=reps)
    return {k: (np.asarray(point[k]), np.asarray(ci[k][0]), np.asarray(ci[k][1]))
            for k in scores}


# -- from stored runs ----------------------------------------------------------------------------

def step_matrix(df, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, values [seeds, steps])`` at the evaluation points every seed has reached."""
    if df is None or metric not in df.columns or df.empty:
        return np.zeros(0), np.zeros((0, 0))
    table = df.pivot_table(index="step", columns="seed", values=metric, aggfunc="last",
                           dropna=False)
    vals = table.to_numpy(dtype=float)
    keep = np.isfinite(vals).all(axis=1)
    return table.index.to_numpy()[keep], vals[keep].T


def _stack_tasks(per_task: list[np.ndarray]) -> np.ndarray:
    """``[runs, tasks]`` from per-task score vectors (truncated to the fewest runs)."""
    n = min(v.size for v in per_task)
    return np.stack([v[:n] for v in per_task], axis=1)


# -- figures -------------------------------------------------------------------------------------

def plot_probability_of_improvement(rows: list[dict], path) -> pathlib.Path:
    """One bar (P and its CI) per ``{"task", "x", "y", "p", "lo", "hi"}``."""
    plt = style.pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 0.6 + 0.45 * max(2, len(rows))), dpi=110)
    for i, r in enumerate(rows):
        color = style.color(r["x"], i)
        ax.barh(i, r["hi"] - r["lo"], left=r["lo"], height=0.6, color=color, alpha=0.35)
        ax.plot([r["p"], r["p"]], [i - 0.3, i + 0.3], color=color, lw=2.5)
    ax.set_yticks(range(len(rows)), [f"{r['task']}: {r['x']} > {r['y']}" for r in rows],
                  fontsize=8)
    ax.axvline(0.5, color="0.4", ls="--", lw=1)
    ax.set_xlim(-0.02, 1.02)
    ax.invert_yaxis()
    ax.set_xlabel("P(X > Y)")
    ax.set_title("probability of improvement (95% CIs)", fontsize=9)
    ax.grid(axis="x", alpha=0.3)
    return style.save(fig, path)


def plot_curves(panels: list[dict], path, *, xlabel: str, ylabel: str, ylim=None,
                logy: bool = False) -> pathlib.Path:
    """Panels ``{"title", "x": {algo: x} or array, "curves": {algo: (y, lo, hi)}}``."""
    plt = style.pyplot()
    n = max(1, len(panels))
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.4), dpi=110, squeeze=False)
    for ax, panel in zip(axes[0], panels):
        for i, (algo, (y, lo, hi)) in enumerate(panel["curves"].items()):
            x = panel["x"][algo] if isinstance(panel["x"], dict) else panel["x"]
            color = style.color(algo.split(" ")[0], i)
            ax.plot(x, y, color=color, lw=1.8, label=algo)
            ax.fill_between(x, lo, hi, color=color, alpha=0.2, lw=0)
        ax.set_title(panel["title"], fontsize=9)
        ax.set_xlabel(panel.get("xlabel", xlabel), fontsize=8)
        ax.set_ylabel(panel.get("ylabel", ylabel), fontsize=8)
        if ylim is not None:
            ax.set_ylim(*ylim)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="best")
    return style.save(fig, path)


# -- the report's sections -----------------------------------------------------------------------

def _fmt(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.3g}"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return (["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
            + ["| " + " | ".join(r) + " |" for r in rows])


def baseline_label(labelled: list[tuple[str, str]], chosen: str | None = None) -> str | None:
    """The label of a task's baseline run among ``(label, algo)`` pairs: its one CPB run, or,
    when several runs use CPB (plain DDQN beside HRM or shaping, which run as ``--algo cpb``
    too), the one plain run among them: the label with the fewest ``__`` variant parts
    (``cpb`` beside ``cpb__hrm``). None when there is no CPB run or no single plainest one.
    ``chosen`` (the ``[report] baseline`` key) wins where the task has a run of that label."""
    if chosen is not None and any(lab == chosen for lab, _ in labelled):
        return chosen
    base = [lab for lab, algo in labelled if algo == BASELINE_ALGO]
    if len(base) <= 1:
        return base[0] if base else None
    parts = [lab.count("__") for lab in base]
    plainest = [lab for lab, n in zip(base, parts) if n == min(parts)]
    return plainest[0] if len(plainest) == 1 else None


def _pairs(curves: list[tuple[str, str, Any]], chosen: str | None = None
           ) -> list[tuple[str, str]]:
    """(X label, baseline label): every other run against the task's baseline run."""
    baseline = baseline_label([(lab, algo) for lab, algo, _ in curves], chosen)
    if baseline is None:
        return []
    order = {"crm": 0, "crm-rs": 1, "rs": 2}
    others = [(lab, algo) for lab, algo, _ in curves if lab != baseline]
    others.sort(key=lambda la: order.get(la[1], len(order)))
    return [(lab, baseline) for lab, _ in others]


def report_sections(tasks: list[tuple[str, str, list[tuple[str, str, Any]]]], *, reps: int,
                    plot_dir: pathlib.Path, plots_prefix: str = "plots",
                    seed: int = 0, baseline: str | None = None) -> list[str]:
    """Markdown for the probability of improvement, performance profiles and IQM curves.

    ``tasks``: ``(env, metric, [(label, algo, metrics DataFrame), ...])`` per task, as the
    report's tables show them. Tasks that share a normalised metric are also aggregated.
    ``baseline``: the label every run is compared with (:func:`baseline_label`).
    """
    finals = []  # (env, metric, {label: final values}, {label: algo})
    for env, metric, curves in tasks:
        scores = {lab: final_values(df, metric) for lab, _, df in curves}
        scores = {k: v for k, v in scores.items() if v.size}
        if scores:
            finals.append((env, metric, scores, {lab: algo for lab, algo, _ in curves}))
    if not finals:
        return []
    out: list[str] = []

    # Probability of improvement: every algorithm over CPB, per task, then over tasks.
    poi_rows = []
    for env, metric, curves in tasks:
        scores = next((s for e, _, s, _ in finals if e == env), {})
        for x, y in _pairs(curves, baseline):
            if x in scores and y in scores:
                p, lo, hi = probability_of_improvement(scores[x][:, None], scores[y][:, None],
                                                       reps=reps, seed=seed)
                poi_rows.append({"task": env, "x": x, "y": y, "p": p, "lo": lo, "hi": hi,
                                 "n": f"{scores[x].size} vs {scores[y].size}"})
    groups = _normalised_groups(finals)
    for metric, items in groups.items():
        common = set.intersection(*[set(s) for _, _, s, _ in items])
        labels = [lab for lab in items[0][2] if lab in common]
        base = baseline_label([(lab, items[0][3].get(lab)) for lab in labels], baseline)
        if base is None:
            continue
        ys = [base]
        for x in [lab for lab in labels if lab != ys[0]]:
            X = _stack_tasks([s[x] for _, _, s, _ in items])
            Y = _stack_tasks([s[ys[0]] for _, _, s, _ in items])
            p, lo, hi = probability_of_improvement(X, Y, reps=reps, seed=seed)
            poi_rows.append({"task": _group_title(items), "x": x, "y": ys[0], "p": p, "lo": lo,
                             "hi": hi, "n": f"{X.shape[0]} vs {Y.shape[0]} x {X.shape[1]}"})
    if poi_rows:
        poi_path = plot_probability_of_improvement(poi_rows, plot_dir / "prob_improvement.png")
        out += ["## Probability of improvement", "",
                "P(X > Y): the probability that a run of X ends with a higher final metric "
                "than a run of Y on the same task (averaged over tasks for an aggregate), "
                f"with 95% confidence intervals ({METHOD}, the two algorithms resampled "
                f"independently, {reps} resamples). Above 0.5 with the whole interval: X is "
                "better.", ""]
        out += _table(["task", "X", "Y", "P(X > Y)", "95% CI", "runs"],
                      [[r["task"], r["x"], r["y"], _fmt(r["p"]),
                        f"[{_fmt(r['lo'])}, {_fmt(r['hi'])}]", r["n"]] for r in poi_rows])
        out += ["", f"![probability of improvement]({plots_prefix}/{poi_path.name})", ""]

    # Performance profiles of the final scores.
    profile_panels = []
    for env, metric, scores, _ in finals:
        taus = profile_taus(scores)
        profile_panels.append({"title": env, "ylabel": "fraction of runs > tau",
                               "x": taus, "xlabel": metric,
                               "curves": performance_profiles(scores, taus, reps, seed)})
    for metric, items in groups.items():
        common = set.intersection(*[set(s) for _, _, s, _ in items])
        agg = {lab: _stack_tasks([s[lab] for _, _, s, _ in items])
               for lab in items[0][2] if lab in common}
        if agg:
            taus = profile_taus(agg)
            profile_panels.append({"title": _group_title(items), "x": taus, "xlabel": metric,
                                   "curves": performance_profiles(agg, taus, reps, seed)})
    prof_path = plot_curves(profile_panels, plot_dir / "performance_profiles.png",
                            xlabel="final metric tau", ylabel="fraction of runs > tau",
                            ylim=(-0.02, 1.02))
    out += ["## Performance profiles", "",
            "The fraction of runs whose final metric exceeds tau, for every tau (runs pooled "
            f"over tasks in an aggregate), with 95% confidence bands ({METHOD}, {reps} "
            "resamples). A profile above another everywhere dominates it.", "",
            f"![performance profiles]({plots_prefix}/{prof_path.name})", ""]

    # IQM over evaluation points.
    iqm_panels = []
    for env, metric, curves in tasks:
        mats = {lab: step_matrix(df, metric) for lab, _, df in curves}
        mats = {k: v for k, v in mats.items() if v[0].size and v[1].size}
        if not mats:
            continue
        est = iqm_over_steps({k: v[1][:, None, :] for k, v in mats.items()}, reps, seed)
        iqm_panels.append({"title": env, "ylabel": f"IQM {metric.replace('_', ' ')}",
                           "x": {k: v[0] for k, v in mats.items()}, "curves": est})
    for metric, items in groups.items():
        envs = [e for e, *_ in items]
        per_env = {e: {lab: step_matrix(df, metric) for lab, _, df in c}
                   for e, _, c in tasks if e in envs}
        common = set.intersection(*[set(m) for m in per_env.values()])
        agg_x, agg = {}, {}
        for lab in [lab for lab in items[0][2] if lab in common]:
            steps = sorted(set.intersection(*[set(per_env[e][lab][0].tolist()) for e in envs]))
            if len(steps) < 2:
                continue
            cols = []
            for e in envs:
                st, vals = per_env[e][lab]
                cols.append(vals[:, np.searchsorted(st, steps)])
            n = min(c.shape[0] for c in cols)
            agg[lab] = np.stack([c[:n] for c in cols], axis=1)
            agg_x[lab] = np.asarray(steps)
        if agg:
            iqm_panels.append({"title": _group_title(items), "ylabel": f"IQM {metric.replace('_', ' ')}",
                               "x": agg_x, "curves": iqm_over_steps(agg, reps, seed)})
    if iqm_panels:
        iqm_path = plot_curves(iqm_panels, plot_dir / "iqm_over_steps.png",
                               xlabel="environment steps", ylabel="IQM")
        out += ["## IQM over training", "",
                "The interquartile mean over seeds (and tasks, in an aggregate) at every "
                "evaluation point that all seeds reached, with pointwise 95% confidence bands "
                f"({METHOD}, {reps} resamples).", "",
                f"![IQM over training]({plots_prefix}/{iqm_path.name})", ""]
    return out


def _normalised_groups(finals) -> dict[str, list]:
    groups: dict[str, list] = {}
    for item in finals:
        if item[1].startswith("normalized"):
            groups.setdefault(item[1], []).append(item)
    return {m: items for m, items in groups.items() if len(items) > 1}


def _group_title(items) -> str:
    return "all of " + ", ".join(e for e, *_ in items)
