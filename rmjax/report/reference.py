"""The report's reference overlay: another code's published results beside ours.

``[report] reference`` names a *source* and, optionally, a *domain*: ``"original"`` (the
original reward machine code's results, shipped in ``reference_data/original/``: each task
gets its own domain, e.g. ``office-t3`` -> ``office-single``), ``"original:craft"`` (that
domain for every task), or a directory of the same format (``DIR`` or ``DIR:domain``); a
table env -> such a value gives each task its own. A source holds ``summary/<domain>-<alg>.txt``
(steps in thousands, then the 25th, 50th and 75th percentiles over seeds) and, optionally,
``*per_seed.csv`` (one row per algorithm, task and seed: ``rps_<N>k`` and
``first_bonus_step``). :func:`task_overlay` gives a task's bands for the learning-curve plot
(in our runs' algorithm names mapped to the source's: cpb -> ql, rs -> ql-rs, HRM learner ->
hrm / hrm-rs) and the report's sections: the original's medians beside ours at our last
step and, where per-seed data exist, seeds learned (reward per step > 0) with Fisher's exact
test, the learned seeds' range and the first-bonus steps.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import re
from typing import Any

import numpy as np

DATA_DIR = pathlib.Path(__file__).resolve().parent / "reference_data"
SOURCES = {"original": DATA_DIR / "original"}

# Our algo -> the original's folder name (its cross-product baseline is "ql").
ALGO_NAMES = {"cpb": "ql", "rs": "ql-rs", "crm": "crm", "crm-rs": "crm-rs",
              "hrm": "hrm", "hrm-rs": "hrm-rs"}
_OURS_OF = {v: k for k, v in ALGO_NAMES.items()}

_GRID_CAVEAT = ("normalised by optima the original estimated under its fall-off bug "
                "(a label that matches no edge pays the goal reward; SPEC 1.1): compare shapes "
                "and orderings, not third decimals")


@dataclasses.dataclass(frozen=True)
class Domain:
    metric: str | None  # our metrics column holding the same quantity (None: none does)
    what: str  # what the original's curves are, for the report


DOMAINS = {
    "office": Domain("normalized_reward_per_step", "office round robin t1-t4, 60 seeds; reward "
                     "per step over the last 400 episodes / the task's optimum; " + _GRID_CAVEAT),
    "office-single": Domain("normalized_reward_per_step", "office t3 alone, 60 seeds; reward "
                            "per step over the last 100 episodes / t3's optimum; "
                            + _GRID_CAVEAT),
    "craft": Domain("normalized_reward_per_step", "craft round robin t1-t10 pooled over the "
                    "maps M1-M10 (6 seeds each; ours is map 1 only); reward per step over the "
                    "last 1000 episodes / the task's optimum; " + _GRID_CAVEAT),
    "craft-single": Domain("normalized_reward_per_step", "craft t10 alone pooled over the maps "
                           "M1-M10 (6 seeds each; ours is map 1 only); last 100 episodes / "
                           "t10's optimum; " + _GRID_CAVEAT),
    "water": Domain(None, "water round robin, 10 maps x 2 seeds; reward per step / the best "
                    "any agent reached on the task (no column of ours is that)"),
    "water-single": Domain(None, "water single task, 10 maps x 2 seeds; reward per step / the "
                           "best any agent reached (no column of ours is that)"),
    "cheetah-M1": Domain("reward_per_step", "half-cheetah task 1, 20 seeds; raw reward per "
                         "step over the last 100 episodes; gym HalfCheetah v3 on mujoco-py, "
                         "the original's DDPG; produced with its fall-off bug (SPEC 1.1)"),
    "cheetah-M2": Domain("reward_per_step", "half-cheetah task 2, 20 seeds; raw reward per "
                         "step over the last 100 episodes; gym HalfCheetah v3 on mujoco-py, "
                         "the original's DDPG; produced with its fall-off bug (SPEC 1.1)"),
}
# Our task -> the original's domain of the same task (office-single is t3 alone, craft-single
# t10 alone: the optima in the original's export_results.py).
TASK_DOMAIN = {"office": "office", "office-t3": "office-single", "craft-m1": "craft",
               "craft-single-m1": "craft-single", "water-m1": "water",
               "water-single-m1": "water-single", "cheetah-rm1": "cheetah-M1",
               "cheetah-rm2": "cheetah-M2"}

_RPS_RE = re.compile(r"^rps_(\d+)k$")


def original_algo(algo: str, learner: str | None) -> str | None:
    """The original's algorithm name for one of our runs (HRM runs are ``--algo cpb`` or
    ``rs`` with an HRM learner), or None."""
    if learner and learner.lower().startswith(("hrm", "dhrm")):
        algo = {"cpb": "hrm", "rs": "hrm-rs"}.get(algo, algo)
    return ALGO_NAMES.get(algo)


# -- parsing and validating the setting --------------------------------------------------------

def _split(value: str) -> tuple[str, str | None]:
    """``source[:domain]``; a drive letter or a path with ':' in it is left to the caller."""
    head, sep, tail = value.rpartition(":")
    if sep and head and "/" not in tail and "\\" not in tail:
        return head, tail
    return value, None


def _source_dir(source: str) -> pathlib.Path | None:
    """A shipped source, or a directory (relative: to the current one) of the same format."""
    if source in SOURCES:
        return SOURCES[source]
    p = pathlib.Path(source).expanduser().absolute()
    if (p / "summary").is_dir() or any(p.glob("*per_seed*.csv")):
        return p
    return None


def domains_of(root: pathlib.Path) -> list[str]:
    """The domains with a summary file in a source directory."""
    names = set()
    for f in (root / "summary").glob("*.txt"):
        m = re.match(r"^(.*)-(ql-rs|crm-rs|hrm-rs|ql|crm\d*|hrm|qrm)$", f.stem)
        if m:
            names.add(m.group(1))
    for csv in root.glob("*per_seed*.csv"):
        names.update(TASK_DOMAIN.get(t, t) for t in _read_per_seed(csv)["task"].unique())
    return sorted(names)


def _valid_text() -> str:
    return ("'original' (each task's own domain), 'original:<domain>' with domain one of "
            f"{', '.join(domains_of(SOURCES['original']))}, a directory of the same format "
            "('DIR' or 'DIR:<domain>'), or a table env -> one of these")


def check_value(value: str) -> None:
    """Raise ValueError (one line, naming what is valid) for a bad ``reference`` value."""
    if not isinstance(value, str) or not value:
        raise ValueError(f"expected {_valid_text()}")
    source, domain = _split(value)
    root = _source_dir(source)
    if root is None:
        raise ValueError(f"unknown reference '{value}': no such source (expected "
                         f"{_valid_text()}; a directory needs summary/ or a *per_seed.csv)")
    if domain is not None and domain not in domains_of(root):
        raise ValueError(f"reference '{value}': no domain '{domain}' in {source} (domains: "
                         f"{', '.join(domains_of(root))})")


def check_setting(value: Any) -> None:
    """Check a ``reference`` setting: one value, or a table env -> value."""
    for v in (value.values() if isinstance(value, dict) else [value]):
        check_value(v)


# -- reading a source --------------------------------------------------------------------------

def _read_per_seed(path: pathlib.Path):
    import pandas as pd

    df = pd.read_csv(path)
    missing = {"algorithm", "task", "seed"} - set(df.columns)
    if missing:
        raise ValueError(f"{path}: missing column(s) {', '.join(sorted(missing))}")
    return df


@dataclasses.dataclass(frozen=True)
class Band:
    """One algorithm's reference curve: 25th/50th/75th percentiles over its seeds."""

    label: str  # legend text
    like: str  # our run label whose colour it takes
    algo: str  # the source's algorithm name
    steps: np.ndarray  # environment steps
    q25: np.ndarray
    q50: np.ndarray
    q75: np.ndarray


def read_summary(root: pathlib.Path, domain: str, algo: str) -> tuple[np.ndarray, ...] | None:
    """``steps, q25, q50, q75`` of ``summary/<domain>-<algo>.txt`` (steps from thousands),
    or None when there is no such file."""
    path = root / "summary" / f"{domain}-{algo}.txt"
    if not path.is_file():
        return None
    rows = np.loadtxt(path, delimiter="\t", ndmin=2)
    if rows.shape[1] != 4:
        raise ValueError(f"{path}: expected 4 tab-separated columns (steps in thousands, "
                         f"q25, q50, q75), got {rows.shape[1]}")
    return rows[:, 0] * 1000.0, rows[:, 1], rows[:, 2], rows[:, 3]


def per_seed(root: pathlib.Path, domain: str):
    """The source's per-seed rows of ``domain`` (a task column naming our task or the
    domain), with an ``algo`` column in the source's names; None without any."""
    import pandas as pd

    frames = [_read_per_seed(p) for p in sorted(root.glob("*per_seed*.csv"))]
    if not frames:
        return None
    df = pd.concat(frames, ignore_index=True)
    df = df[[TASK_DOMAIN.get(t, t) == domain for t in df["task"]]].copy()
    if df.empty:
        return None
    df["algo"] = [ALGO_NAMES.get(a, a) for a in df["algorithm"]]
    return df


def per_seed_steps(df) -> list[int]:
    return sorted(int(m.group(1)) * 1000 for c in df.columns if (m := _RPS_RE.match(c)))


# -- one task's overlay ------------------------------------------------------------------------

@dataclasses.dataclass
class TaskOverlay:
    value: str  # the setting, as written
    domain: str
    root: pathlib.Path
    bands: list[Band]
    lines: list[str]  # report markdown
    notes: list[str]


def _fmt(x: float, digits: int = 3) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.{digits}g}"


def _fmt_steps(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{int(x):,}"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"] + \
        ["| " + " | ".join(r) + " |" for r in rows]


def _last_step(run) -> int:
    """The last step every seed of ``run`` has reached (0: no metrics yet)."""
    if run.metrics is None or not len(run.metrics):
        return 0
    return int(run.metrics.groupby("seed")["step"].max().min())


def _value_at(df, metric: str, step: int) -> np.ndarray:
    """Each seed's ``metric`` at its last point at or before ``step`` (NaN: none yet)."""
    out = []
    for _, g in df.sort_values("step").groupby("seed"):
        g = g[g["step"] <= step]
        out.append(float(g[metric].iloc[-1]) if len(g) else math.nan)
    return np.array(out)


def _range(vals: np.ndarray) -> str:
    vals = vals[np.isfinite(vals)]
    return "-" if not vals.size else f"{vals.min():.3g} to {vals.max():.3g}"


def learned_row(ours: np.ndarray, theirs: np.ndarray) -> dict[str, Any]:
    """Seeds learned (reward per step > 0) ours k/n against theirs K/N, Fisher's exact test
    (two-sided), the learned seeds' values; and, since every seed may learn but at another
    level, both medians and the Mann-Whitney U test (two-sided) of all seeds' values."""
    from scipy.stats import fisher_exact, mannwhitneyu

    ours, theirs = ours[np.isfinite(ours)], theirs[np.isfinite(theirs)]
    k, n, big_k, big_n = int((ours > 0).sum()), ours.size, int((theirs > 0).sum()), theirs.size
    both = bool(n and big_n)
    p = float(fisher_exact([[k, n - k], [big_k, big_n - big_k]]).pvalue) if both else math.nan
    p_rank = float(mannwhitneyu(ours, theirs, alternative="two-sided").pvalue) if both \
        else math.nan
    return {"k": k, "n": n, "K": big_k, "N": big_n, "p": p, "p_rank": p_rank,
            "ours_median": float(np.median(ours)) if n else math.nan,
            "theirs_median": float(np.median(theirs)) if big_n else math.nan,
            "ours_learned": ours[ours > 0], "theirs_learned": theirs[theirs > 0]}


def first_event_steps(df, event: str) -> np.ndarray:
    """Per seed: the first metric point's step at which the cumulative ``event`` is > 0
    (inf: never)."""
    out = []
    for _, g in df.sort_values("step").groupby("seed"):
        hit = g.loc[g[event].to_numpy(dtype=float) > 0, "step"]
        out.append(float(hit.iloc[0]) if len(hit) else math.inf)
    return np.array(out)


def _dist(steps: np.ndarray, by: float) -> list[str]:
    got = steps[np.isfinite(steps) & (steps <= by)]
    if not got.size:
        return [f"0/{steps.size}", "-", "-"]
    return [f"{got.size}/{steps.size}", _fmt_steps(float(np.median(got))),
            f"{_fmt_steps(got.min())} to {_fmt_steps(got.max())}"]


def resolve(value: str, env: str) -> tuple[pathlib.Path | None, str | None, str | None]:
    """(source directory, domain, why not) of one task under a ``reference`` value."""
    source, domain = _split(value)
    root = _source_dir(source)
    if root is None:
        return None, None, f"reference '{value}': no such source"
    if domain is None:
        domain = TASK_DOMAIN.get(env)
        if domain is None or domain not in domains_of(root):
            return None, None, (f"reference '{value}' has no domain for task `{env}` (name "
                                "one: 'SOURCE:<domain>')")
    return root, domain, None


def task_overlay(setting: Any, env: str, runs: list, labels: list[str], metric: str, *,
                 steps: list[int] | None = None) -> TaskOverlay | None:
    """The reference of task ``env`` for its ``runs`` (RunData, labelled ``labels``) at the
    report's ``metric``: bands, report lines and notes; None when the task names none."""
    value = setting.get(env) if isinstance(setting, dict) else setting
    if not value:
        return None
    root, domain, why = resolve(value, env)
    if root is None:
        return TaskOverlay(value, "", pathlib.Path(), [], [], [why])
    info = DOMAINS.get(domain)
    notes: list[str] = []
    if info is not None and info.metric != metric:
        notes.append(f"`{env}`: reference `{value}` ({domain}) is not of the report's metric "
                     f"`{metric}`" + (f" but of `{info.metric}`" if info.metric else "")
                     + "; not drawn")
        return TaskOverlay(value, domain, root, [], [], notes)
    have = [r.metrics is not None and len(r.metrics) for r in runs]
    last = max([int(r.metrics["step"].max()) for r, h in zip(runs, have) if h] or [0])

    # One band per source algorithm, in the colour of the first of our runs that maps to it.
    bands, ours_of = [], {}
    for r, lab in zip(runs, labels):
        algo = original_algo(r.algo, r.config.get("learner"))
        if algo is None or algo in ours_of:
            continue
        curve = read_summary(root, domain, algo)
        if curve is None:
            notes.append(f"`{env}`: reference `{value}` has no `{domain}-{algo}` curve "
                         f"(for {lab})")
            continue
        ours_of[algo] = (lab, r)
        s, q25, q50, q75 = curve
        keep = s <= max(last, s[0])  # the original ran longer than most of our budgets
        bands.append(Band(f"original {algo} ({domain})", lab, algo, s[keep], q25[keep],
                          q50[keep], q75[keep]))
    what = info.what if info is not None else (f"the source's curves of `{domain}`, taken to "
                                               f"be of `{metric}`")
    src = "the original code's published" if root == SOURCES["original"] else \
        f"`{value.rpartition(':')[0] or value}`'s"
    lines = [f"**Reference** (`{value}`): {src} 25th/50th/75th percentiles over its seeds, "
             f"domain `{domain}`: {what}. Drawn dashed (median) with a hatched band, in the "
             "colour of our run of the same algorithm.", ""]
    if not bands:
        return TaskOverlay(value, domain, root, [], lines, notes)

    rows = []
    for b in bands:
        lab, r = ours_of[b.algo]
        r_last = _last_step(r)  # an unfinished run is compared where it has got to
        vals = _value_at(r.metrics, metric, r_last) if metric in r.metrics.columns \
            else np.array([])
        vals = vals[np.isfinite(vals)]
        i = int(np.searchsorted(b.steps, r_last, side="right")) - 1
        ref = [f"{int(b.steps[i]):,}", _fmt(b.q50[i]), f"{_fmt(b.q25[i])} to {_fmt(b.q75[i])}"] \
            if i >= 0 else ["-", "-", "-"]
        ours = [_fmt(float(np.median(vals))), f"{_fmt(np.percentile(vals, 25))} to "
                f"{_fmt(np.percentile(vals, 75))}"] if vals.size else ["-", "-"]
        rows.append([lab, b.algo, f"{r_last:,}", *ours, *ref])
    lines += [f"At our last step, our median over seeds of `{metric}` against the reference "
              "at its last point not after it:", "",
              *_table(["ours", "reference algo", "step", "ours median", "ours q25 to q75",
                       "ref. step", "ref. median", "ref. q25 to q75"], rows), ""]

    seeds = per_seed(root, domain)
    if seeds is not None:
        lines += _per_seed_lines(seeds, ours_of, last, steps, env)
    return TaskOverlay(value, domain, root, bands, lines, notes)


def _per_seed_lines(seeds, ours_of: dict, last: int, steps: list[int] | None,
                    env: str) -> list[str]:
    """The per-seed table: learned seeds at each step count and the first-bonus steps."""
    avail = per_seed_steps(seeds)
    chosen = [s for s in (steps or avail) if s in avail and s <= last]
    rows, bonus_rows = [], []
    windows = set()
    for algo, (lab, r) in ours_of.items():
        theirs = seeds[seeds["algo"] == algo]
        if theirs.empty or "reward_per_step" not in r.metrics.columns:
            continue
        windows.add(r.config.get("stats_window"))
        r_last = _last_step(r)
        for s in (s for s in chosen if s <= r_last):
            row = learned_row(_value_at(r.metrics, "reward_per_step", s),
                              theirs[f"rps_{s // 1000}k"].to_numpy(dtype=float))
            rows.append([lab, algo, f"{s:,}", f"{row['k']}/{row['n']}",
                         f"{row['K']}/{row['N']}", _fmt(row["p"]),
                         _range(row["ours_learned"]), _range(row["theirs_learned"]),
                         _fmt(row["ours_median"]), _fmt(row["theirs_median"]),
                         _fmt(row["p_rank"])])
        if "first_bonus_step" in theirs.columns and "bonus" in r.metrics.columns:
            ours_first = first_event_steps(r.metrics, "bonus")
            theirs_first = theirs["first_bonus_step"].to_numpy(dtype=float)
            theirs_first[~np.isfinite(theirs_first)] = math.inf
            bonus_rows.append([lab, algo, f"{r_last:,}", *_dist(ours_first, r_last),
                               *_dist(theirs_first, r_last)])
    out = []
    if rows:
        win = ", ".join(str(w) for w in sorted(windows, key=str))
        skipped = sorted(set(steps or []) - set(chosen))
        out += [f"Per seed against the reference's {len(seeds['seed'].unique())} seeds per "
                "algorithm: a seed has *learned* at a step where its reward per step (ours: "
                f"`reward_per_step`, the running mean over the last {win} episodes, at the "
                "last metric point not after the step; the reference: the last 100 episodes "
                "ended by it) is above 0. Fisher's exact test (two-sided) of ours k/n against "
                "the reference's; the ranges are the learned seeds' reward per step. The "
                "medians are over all seeds, and the rank-sum p is the Mann-Whitney U test "
                "(two-sided) of all seeds' reward per step, ours against the reference's: it "
                "sees a shift in level where both learn."
                + " An unfinished run is compared up to the step all its seeds have reached."
                + (f" Step counts past our runs or not in the reference left out: "
                   f"{', '.join(f'{s:,}' for s in skipped)}." if skipped else ""), "",
                *_table(["ours", "reference algo", "step", "ours learned", "ref. learned",
                         "Fisher p", "ours learned range", "ref. learned range",
                         "ours median", "ref. median", "rank-sum p"], rows), ""]
    if bonus_rows:
        out += ["First bonus by the step each run has reached (its length when complete): "
                "ours, the first metric point at which the seed's cumulative `bonus` count is "
                "above 0 (so at the resolution of the metric points); the reference, the end "
                "of the first episode with a positive return.", "",
                *_table(["ours", "reference algo", "by step", "ours seeds", "ours median",
                         "ours range", "ref. seeds", "ref. median", "ref. range"],
                        bonus_rows), ""]
    return out
