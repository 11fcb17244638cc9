"""Figures from stored results (matplotlib, Agg backend, PNG files).

- :func:`learning_curves`: the metric (running average of reward per step, normalised for
  office; or its greedy evaluation counterpart) against environment steps; mean over seeds
  with the 25th-75th percentile band, one line per algorithm, one figure per task; with
  ``[report] reference``, the published results' median and 25th-75th band beside each
  (:mod:`rmjax.report.reference`).
- :func:`final_comparison`: IQM of the final-point metric with stratified-bootstrap 95%
  confidence intervals (rliable), one panel per task (plus an aggregate over tasks sharing a
  normalised metric), each panel's limits holding every interval. The probability of
  improvement, performance profiles and IQM curves over training are in
  :mod:`rmjax.report.aggregates`.
- :func:`swimmer_path`: the head's path of a trained swimmer policy (one greedy episode from
  the run's checkpoint) over the quadrant map and the kill zone.
"""

from __future__ import annotations

import pathlib
from typing import Any

import numpy as np

from rmjax.report import style

def curve_stats(df, metric: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """steps, mean, q25, q75 over seeds of ``metric`` (NaN where no seed has a value yet)."""
    table = df.pivot_table(index="step", columns="seed", values=metric, aggfunc="last",
                           dropna=False)
    vals = table.to_numpy(dtype=float)
    steps = table.index.to_numpy()
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            mean = np.nanmean(vals, axis=1)
            q25, q75 = np.nanpercentile(vals, [25, 75], axis=1)
    return steps, mean, q25, q75


def learning_curves(curves: list[tuple[str, Any]], metric: str, path: str | pathlib.Path, *,
                    title: str, threshold: float | None = None,
                    reference: list | None = None) -> pathlib.Path:
    """``curves``: ``(label, metrics DataFrame)`` per line (label = algorithm or run name).
    ``reference``: :class:`rmjax.report.reference.Band` s, each drawn as a dashed median
    with a hatched 25-75 band in the colour of the curve labelled ``band.like``."""
    plt = style.pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    colors = {}
    for i, (label, df) in enumerate(curves):
        colors[label] = color = style.color(label.split(" ")[0], i)
        if df is None or metric not in df.columns or df.empty:
            continue
        steps, mean, q25, q75 = curve_stats(df, metric)
        nseeds = df["seed"].nunique()
        ax.plot(steps, mean, color=color, lw=1.8, label=f"{label} ({nseeds} seeds)")
        ax.fill_between(steps, q25, q75, color=color, alpha=0.2, lw=0)
    for band in reference or []:
        color = colors.get(band.like, "0.3")
        ax.plot(band.steps, band.q50, color=color, lw=1.2, ls="--", label=band.label)
        ax.fill_between(band.steps, band.q25, band.q75, color=color, alpha=0.08, lw=0)
        ax.fill_between(band.steps, band.q25, band.q75, facecolor="none", edgecolor=color,
                        hatch="///", alpha=0.5, lw=0)
    if threshold is not None:
        ax.axhline(threshold, color="0.4", ls="--", lw=1, label=f"threshold {threshold:g}")
    ax.set_xlabel("environment steps")
    ax.set_ylabel(metric.replace("_", " "))
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")
    return style.save(fig, path)


# -- IQM and stratified bootstrap ----------------------------------------------------------------

def iqm(scores: np.ndarray) -> float:
    from scipy.stats import trim_mean

    return float(trim_mean(np.asarray(scores, dtype=float), 0.25, axis=None))


def interval_estimates(score_dict: dict[str, np.ndarray], reps: int = 2000,
                       seed: int = 0) -> tuple[dict[str, tuple[float, float, float]], str]:
    """IQM with stratified-bootstrap 95% CIs per algorithm: ``{algo: (iqm, lo, hi)}``.

    ``score_dict[algo]`` is ``[num_runs, num_tasks]``. Computed by ``rliable.library``
    (:func:`rmjax.report.aggregates.interval_estimates`; a clear error, no fallback, when it
    does not import). Returns the estimates and the name of the method used.
    """
    from rmjax.report import aggregates

    return aggregates.interval_estimates(score_dict, reps, seed), aggregates.METHOD


def comparison_xlim(estimates, pad: float = 0.08) -> tuple[float, float]:
    """x limits that hold every ``(iqm, lo, hi)`` with ``pad`` of the span either side. Set
    by hand because a bar's left end is a sticky edge that margins do not pass, which cut
    the lowest algorithm off at the left."""
    vals = np.array([v for e in estimates for v in e], dtype=float)
    vals = vals[np.isfinite(vals)]
    if not vals.size:
        return 0.0, 1.0
    lo, hi = float(vals.min()), float(vals.max())
    span = hi - lo if hi > lo else max(abs(hi), 1.0) * 0.1
    return lo - pad * span, hi + pad * span


def final_comparison(panels: list[dict], path: str | pathlib.Path) -> pathlib.Path:
    """One panel per entry ``{"title", "metric", "estimates": {algo: (iqm, lo, hi)}}``."""
    return style.save(final_comparison_figure(panels), path)


def final_comparison_figure(panels: list[dict]):
    """The figure :func:`final_comparison` saves."""
    from matplotlib.ticker import MaxNLocator

    plt = style.pyplot()
    n = max(1, len(panels))
    fig, axes = plt.subplots(1, n, figsize=(3.6 * n, 0.5 + 0.55 * max(
        [len(p["estimates"]) for p in panels] + [2])), dpi=110, squeeze=False)
    for ax, panel in zip(axes[0], panels):
        algos = list(panel["estimates"])
        for i, algo in enumerate(algos):
            m, lo, hi = panel["estimates"][algo]
            color = style.color(algo, i)
            ax.barh(i, hi - lo, left=lo, height=0.6, color=color, alpha=0.35)
            ax.plot([m, m], [i - 0.3, i + 0.3], color=color, lw=2.5)
        ax.set_yticks(range(len(algos)), algos)
        ax.set_xlim(*comparison_xlim(panel["estimates"].values()))
        # long tick labels (-0.00019) must not run into each other
        ax.xaxis.set_major_locator(MaxNLocator(nbins=4))
        ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
        ax.invert_yaxis()
        ax.set_title(panel["title"], fontsize=9)
        ax.set_xlabel(f"IQM {panel['metric'].replace('_', ' ')}", fontsize=8)
        ax.grid(axis="x", alpha=0.3)
    return fig


# -- swimmer: the head's path of a trained policy ----------------------------------------------

def rollout_greedy(run_dir: str | pathlib.Path, seed_index: int = 0, key: int = 0,
                   config=None) -> dict[str, np.ndarray]:
    """Load the run's checkpoint and roll out one greedy episode of seed ``seed_index``.

    Returns ``obs_env`` (the environment observations from the reset through the episode's
    last step, ``[T + 1, obs]``), ``rm_state`` (``[T + 1]``), ``reward`` and ``done``
    (``[T]``), where T is the episode's length, and ``events`` (the task's event counts per
    step, e.g. the swimmer's ``laps`` and ``killed``, each ``[T]``).
    """
    from rmjax.train.greedy import greedy_episode, load_policy

    ep = greedy_episode(load_policy(run_dir, seed_index, config), key=key)
    return {k: ep[k] for k in ("obs_env", "rm_state", "reward", "done", "events")}


def swimmer_arena(ax, lim: float) -> None:
    """The swimmer task's map on ``ax`` (axes ``[-lim, lim]``): the quadrant lines, the
    letters A..D and the kill zone's disc (:mod:`rmjax.envs.swimmer`)."""
    from matplotlib.patches import Circle

    from rmjax.envs.swimmer import KILL_RADIUS, QUADRANTS

    ax.axhline(0, color="0.5", lw=0.8)
    ax.axvline(0, color="0.5", lw=0.8)
    for label, (qx, qy) in QUADRANTS.items():
        ax.text(qx * lim * 0.85, qy * lim * 0.85, label, fontsize=16, color="0.5",
                ha="center", va="center")
    ax.add_patch(Circle((0, 0), KILL_RADIUS, color="tab:red", alpha=0.3, lw=0))


def swimmer_path(rollout: dict[str, np.ndarray], path: str | pathlib.Path, *,
                 title: str) -> pathlib.Path:
    """Head path (obs_env[..., 8:10]) over the quadrant map A..D and the kill zone E, with the
    steps where the task's events counted a lap or the kill zone (:mod:`rmjax.envs.swimmer`)."""
    from matplotlib.collections import LineCollection

    plt = style.pyplot()
    xy = np.asarray(rollout["obs_env"])[:, 8:10]
    reward = np.asarray(rollout["reward"])
    lim = max(1.5, float(np.abs(xy).max()) * 1.1)
    fig, ax = plt.subplots(figsize=(5.0, 5.0), dpi=110)
    swimmer_arena(ax, lim)
    ax.text(0, 0, "E", color="tab:red", ha="center", va="center", fontsize=12)
    if len(xy) > 1:
        segs = np.stack([xy[:-1], xy[1:]], axis=1)
        lc = LineCollection(segs, cmap="viridis", lw=1.5)
        lc.set_array(np.arange(len(segs)))
        ax.add_collection(lc)
        fig.colorbar(lc, ax=ax, fraction=0.046, pad=0.04, label="step")
    ax.plot(*xy[0], "ko", ms=5, label="start")
    events = rollout.get("events", {})
    laps = np.flatnonzero(np.asarray(events.get("laps", np.zeros(len(reward)))) > 0)
    if laps.size:
        ax.plot(xy[laps + 1, 0], xy[laps + 1, 1], "*", color="gold", mec="k", ms=11,
                label=f"lap ({laps.size})")
    kills = np.flatnonzero(np.asarray(events.get("killed", np.zeros(len(reward)))) > 0)
    if kills.size:
        ax.plot(xy[kills + 1, 0], xy[kills + 1, 1], "x", color="tab:red", ms=10, mew=2,
                label="kill zone")
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("head x")
    ax.set_ylabel("head y")
    ax.set_title(f"{title}\n{len(reward)} steps, return {reward.sum():.4g}", fontsize=9)
    ax.legend(fontsize=8, loc="lower center")
    return style.save(fig, path)
