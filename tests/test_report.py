"""Report and plots from a tiny real sweep; the statistics behind the tables."""

from __future__ import annotations

import json
import math
import pathlib
import shutil
import sys

import numpy as np
import pandas as pd
import pytest

from rmjax.errors import UserError
from rmjax.sweep.experiment import load_experiment
from rmjax.report.plots import interval_estimates, iqm
from rmjax.report.markdown import final_values, steps_to_threshold
from rmjax.sweep.sweep import run_sweep

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_threshold_and_final_values():
    df = pd.DataFrame({"seed": [0, 0, 0, 1, 1, 1, 2, 2, 2],
                       "step": [10, 20, 30] * 3,
                       "m": [0.1, 0.6, 0.9, 0.7, 0.2, 0.8, 0.0, 0.1, float("nan")]})
    med, reached, n = steps_to_threshold(df, "m", 0.5)
    assert (med, reached, n) == (20.0, 2, 3)  # seeds: 20, 10, never -> median 20
    assert steps_to_threshold(df, "m", 0.85) == (math.inf, 1, 3)  # median seed never reaches
    np.testing.assert_allclose(sorted(final_values(df, "m")), [0.8, 0.9])  # NaN dropped


def test_iqm_bootstrap():
    rng = np.random.default_rng(0)
    scores = {"a": rng.normal(1.0, 0.1, (20, 2)), "b": rng.normal(0.0, 0.1, (20, 2))}
    est, method = interval_estimates(scores, reps=300)
    for k, (m, lo, hi) in est.items():
        assert lo <= m <= hi and m == pytest.approx(iqm(scores[k]))
    assert est["a"][1] > est["b"][2]
    assert "bootstrap" in method


def test_report_from_tiny_sweep(tmp_path, capsys):
    exp = load_experiment(ROOT / "experiments" / "smoke.toml")
    result = run_sweep(exp, tmp_path)
    exp_dir = tmp_path / "smoke"
    assert result.directory == exp_dir
    assert [(o.name, o.status) for o in result.outcomes] == [("office-t3__cpb", "done"),
                                                            ("office-t3__crm", "done")]
    report = (exp_dir / "report.md").read_text()
    rows = [line for line in report.splitlines() if line.startswith("| cpb") or
            line.startswith("| crm")]
    assert len(rows) == 2
    cells = [c.strip() for c in rows[0].strip("|").split("|")]
    assert cells[:4] == ["cpb", "`office-t3__cpb`", "2", "2,000"]
    assert "(cpu)" in rows[0]  # device from config.json
    assert "steps to 0.5" in report and "## Final-point comparison" in report
    # 2 seeds a run: the report says its intervals mean little (issue 28)
    assert ("**Fewer than 5 seeds** in `office-t3__cpb` (2), `office-t3__crm` (2)" in report
            or "**Fewer than 5 seeds** in `office-t3__crm` (2), `office-t3__cpb` (2)" in report)
    pngs = sorted(p.name for p in (exp_dir / "plots").glob("*.png"))
    assert pngs == ["curves_office-t3.png", "final_iqm.png", "greedy_curves_office-t3.png",
                    "iqm_over_steps.png", "performance_profiles.png", "prob_improvement.png"]
    assert "## Probability of improvement" in report and "| office-t3 | crm | cpb |" in report
    for name in pngs:
        assert f"(plots/{name})" in report
        assert (exp_dir / "plots" / name).read_bytes()[:4] == b"\x89PNG"

    # The results as one tidy DataFrame (rmjax.results.load), for the whole experiment and for
    # one run directory.
    import rmjax.results

    df = rmjax.results.load(exp_dir)
    assert list(df.columns[:6]) == ["run", "env", "algo", "learner", "seed", "step"]
    assert set(df["run"]) == {"office-t3__cpb", "office-t3__crm"}
    assert set(df["env"]) == {"office-t3"} and set(df["learner"]) == {"qlearning"}
    assert "normalized_reward_per_step" in df.columns
    one = rmjax.results.load(exp_dir / "office-t3__crm")
    assert len(one) == (df["run"] == "office-t3__crm").sum() and set(one["algo"]) == {"crm"}

    # `rmjax plot DIR` regenerates both from the stored results, without training.
    from rmjax.cli import main

    shutil.rmtree(exp_dir / "plots")
    (exp_dir / "report.md").unlink()
    with pytest.raises(SystemExit) as info:
        main(["plot", str(exp_dir)])
    assert info.value.code == 0
    # run table, IQM table, probability of improvement
    assert (exp_dir / "report.md").read_text().count("| crm") == 3
    assert sorted(p.name for p in (exp_dir / "plots").glob("*.png")) == pngs

    # The sweep command on the finished experiment skips everything.
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:
        main(["sweep", str(ROOT / "experiments" / "smoke.toml"), "--results", str(tmp_path),
              "--no-progress"])
    assert info.value.code == 0
    out = capsys.readouterr()
    assert out.err.count("already complete, skipped") == 2
    assert "report.md (up to date: these results made it)" in out.out  # not regenerated


def _fake_run(exp_dir: pathlib.Path, env: str, algo: str, finals, *, steps=(100, 200, 300),
              metric="normalized_reward_per_step", name=None) -> pathlib.Path:
    """A stored run as the sweep writes it: config.json, metrics.csv, summary.json; seed i
    climbs linearly to ``finals[i]``."""
    run_dir = exp_dir / (name or f"{env}__{algo}")
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text(json.dumps(
        {"config": {"env": env, "algo": algo, "seeds": len(finals), "steps": steps[-1]},
         "device": "cpu", "git_commit": "0" * 40}))
    rows = [{"seed": s, "step": st, metric: f * (i + 1) / len(steps)}
            for s, f in enumerate(finals) for i, st in enumerate(steps)]
    pd.DataFrame(rows).to_csv(run_dir / "metrics.csv", index=False)
    (run_dir / "summary.json").write_text(json.dumps({"complete": True, "wall_time_s": 1.0}))
    return run_dir


def test_report_uses_rliable(tmp_path, monkeypatch):
    """A tiny fake result store: the report's statistics all come from rliable.library."""
    import rliable.library as rly

    from rmjax.sweep.experiment import ReportSpec
    from rmjax.report.markdown import write_report

    calls = []
    for fn in ("get_interval_estimates", "create_performance_profile"):
        real = getattr(rly, fn)
        monkeypatch.setattr(rly, fn, lambda *a, _real=real, _fn=fn, **k:
                            calls.append(_fn) or _real(*a, **k))
    exp_dir = tmp_path / "fake"
    rng = np.random.default_rng(0)
    for env in ("office-t1", "office-t2"):
        _fake_run(exp_dir, env, "cpb", rng.uniform(0.1, 0.4, 5))
        _fake_run(exp_dir, env, "crm", rng.uniform(0.8, 1.0, 5))
    _fake_run(exp_dir, "office-t2", "rs", rng.uniform(0.0, 1.0, 4))
    path = write_report(exp_dir, ReportSpec(metric="normalized_reward_per_step",
                                            bootstrap_reps=50, swimmer_path=False))
    report = path.read_text()
    assert "create_performance_profile" in calls
    assert calls.count("get_interval_estimates") >= 2 * 3 + 2  # IQM x3, PoI x4, curves x3
    assert "numpy" not in report and report.count("rliable stratified bootstrap") == 4
    poi = report.split("## Probability of improvement")[1].split("\n## ")[0]
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in poi.splitlines()
            if line.startswith("| office") or line.startswith("| all of")]
    assert [r[:3] for r in rows] == [["office-t1", "crm", "cpb"], ["office-t2", "crm", "cpb"],
                                     ["office-t2", "rs", "cpb"],
                                     ["all of office-t1, office-t2", "crm", "cpb"]]
    for r in rows:
        if r[1] == "crm":  # every CRM run beats every CPB run
            assert r[3] == "1" and r[4] == "[1, 1]"
    assert rows[0][5] == "5 vs 5" and rows[3][5] == "5 vs 5 x 2"
    for section in ("## Performance profiles", "## IQM over training"):
        assert section in report
    for name in ("prob_improvement.png", "performance_profiles.png", "iqm_over_steps.png"):
        assert f"(plots/{name})" in report
        assert (exp_dir / "plots" / name).read_bytes()[:4] == b"\x89PNG"


def test_aggregates_are_rliables(monkeypatch):
    from rliable import metrics as rmetrics

    from rmjax.report import aggregates

    rng = np.random.default_rng(1)
    x, y = rng.normal(1.0, 1.0, (6, 2)), rng.normal(0.0, 1.0, (8, 2))
    state = np.random.get_state()
    p, lo, hi = aggregates.probability_of_improvement(x, y, reps=200, seed=3)
    assert p == pytest.approx(rmetrics.probability_of_improvement(x, y))
    assert 0 <= lo <= p <= hi <= 1
    assert (p, lo, hi) == aggregates.probability_of_improvement(x, y, reps=200, seed=3)
    np.testing.assert_array_equal(np.random.get_state()[1], state[1])  # global RNG restored

    curves = rng.normal(0, 1, (7, 2, 5))
    est = aggregates.iqm_over_steps({"a": curves}, reps=100)["a"]
    np.testing.assert_allclose(est[0], [rmetrics.aggregate_iqm(curves[..., t])
                                        for t in range(5)])
    assert np.all(est[1] <= est[0]) and np.all(est[0] <= est[2])
    for n in range(1, 10):  # the vectorised IQM is rliable's at every trimming size
        s = rng.normal(0, 1, (n, 1, 3))
        np.testing.assert_allclose(aggregates.iqm_per_step(s),
                                   [rmetrics.aggregate_iqm(s[..., t]) for t in range(3)])

    taus = np.array([-10.0, 0.0, 10.0])
    prof = aggregates.performance_profiles({"x": x}, taus, reps=100)["x"]
    np.testing.assert_allclose(prof[0], [1.0, np.mean(x > 0), 0.0])

    import rliable

    monkeypatch.delattr(rliable, "library", raising=False)
    monkeypatch.setitem(sys.modules, "rliable.library", None)
    with pytest.raises(UserError, match="pip install -r requirements.lock"):
        aggregates.interval_estimates({"a": x})


def test_plot_errors(tmp_path, capsys):
    from rmjax.cli import main

    for target in (tmp_path / "missing", tmp_path):
        with pytest.raises(SystemExit) as info:
            main(["plot", str(target)])
        assert info.value.code == 2
    err = capsys.readouterr().err
    assert "no such results directory" in err and "no runs with results" in err


@pytest.mark.slow
def test_swimmer_path(tmp_path):
    """A tiny swimmer run, then the head path of its policy (MJX compiles for minutes)."""
    exp_file = tmp_path / "swim.toml"
    exp_file.write_text("""
name = "swim"
[defaults]
seeds = 1
steps = 400
eval_points = 1
env_options = { episode_length = 100 }
[[grid]]
env = "swimmer-circle"
algo = "crm"
""")
    result = run_sweep(load_experiment(exp_file), tmp_path)
    assert [o.status for o in result.outcomes] == ["done"], [o.error for o in result.outcomes]
    assert (result.directory / "plots" / "path_swimmer-circle__crm.png").is_file()
    assert "(plots/path_swimmer-circle__crm.png)" in (result.directory / "report.md").read_text()


def test_first_lap_per_seed_table():
    import pathlib

    import pandas as pd

    from rmjax.report.markdown import RunData, first_event_rows

    df = pd.DataFrame({"seed": [0, 0, 0, 1, 1, 1], "step": [10, 20, 30, 10, 20, 30],
                       "laps": [0.0, 2.0, 5.0, 0.0, 0.0, 0.0],
                       "eval_reward_per_step": [0.0, 1.5, 2.0, 0.0, 0.0, -0.5]})
    run = RunData("swimmer-circle__crm", pathlib.Path("."),
                  {"config": {"env": "swimmer-circle", "algo": "crm"}}, {}, df)
    rows = first_event_rows(run, "laps")
    assert rows[0][1:4] == ["0", "20", "5"] and rows[1][1:4] == ["1", "never", "0"]
    assert first_event_rows(run, "no_such_event") == []


def test_events_per_episode_over_the_last_interval_and_the_run():
    import pathlib

    import pandas as pd

    from rmjax.report.markdown import RunData, event_rate_row

    # cumulative counts, as host tasks record them; two seeds pooled
    df = pd.DataFrame({"seed": [0, 0, 1, 1], "step": [100, 200, 100, 200],
                       "episodes": [4.0, 10.0, 2.0, 4.0], "frags": [1.0, 7.0, 0.0, 2.0],
                       "deaths": [4.0, 6.0, 2.0, 3.0]})
    run = RunData("doom-deathmatch__crm__rm", pathlib.Path("."),
                  {"config": {"env": "doom-deathmatch", "algo": "crm"}}, {}, df)
    row = event_rate_row(run, ["frags", "deaths", "kills"])
    # last interval: 8 episodes, 200 steps, frags 6 + 2, deaths 2 + 1; run: 14 episodes
    assert row[2:] == ["100-200", "8", "25", "1", "0.375", "–", "14", "0.643", "0.643", "–"]
    assert event_rate_row(run, ["kills"]) is None


def test_run_labels_match_across_tasks():
    """Runs sharing an algo are told apart by their tag, without the task's name, so the
    cross-task aggregates pair the same variant on every task."""
    import types

    from rmjax.report.markdown import run_labels

    runs = lambda env: [types.SimpleNamespace(algo=a, name=f"{env}__{n}")  # noqa: E731
                        for a, n in [("cpb", "cpb"), ("rs", "rs"),
                                     ("cpb", "cpb__abstract-mdp")]]
    assert run_labels("office", runs("office")) == ["cpb", "rs", "cpb__abstract-mdp"]
    assert run_labels("office-t3", runs("office-t3")) == run_labels("office", runs("office"))
    assert run_labels("x", [types.SimpleNamespace(algo="crm", name="x__crm")]) == ["crm"]


def test_baseline_is_the_plain_cpb_run_when_several_runs_use_cpb():
    """HRM and shaping run as ``--algo cpb`` beside plain CPB: the probability of improvement
    still compares every run against the plain one (it had no section at all before)."""
    from rmjax.report.aggregates import _pairs, baseline_label

    assert baseline_label([("cpb", "cpb"), ("crm", "crm"), ("cpb__hrm", "cpb")]) == "cpb"
    assert baseline_label([("x__cpb__hrm", "cpb"), ("x__cpb", "cpb")]) == "x__cpb"
    assert baseline_label([("cpb__a", "cpb"), ("cpb__b", "cpb")]) is None  # no plain one
    assert baseline_label([("crm", "crm")]) is None
    curves = [(lab, algo, None) for lab, algo in
              [("cpb__hrm", "cpb"), ("rs", "rs"), ("cpb", "cpb"), ("crm", "crm")]]
    assert _pairs(curves) == [("crm", "cpb"), ("rs", "cpb"), ("cpb__hrm", "cpb")]
    # [report] baseline names it where no run is plainest (deathmatch: cpb__plain, cpb__rm)
    tied = [("cpb__plain", "cpb"), ("cpb__rm", "cpb"), ("crm", "crm")]
    assert baseline_label(tied) is None
    assert baseline_label(tied, "cpb__plain") == "cpb__plain"
    assert baseline_label(tied, "not-a-run") is None


def test_a_baseline_may_be_given_as_the_full_run_name():
    from rmjax.report.markdown import baseline_as_label

    tasks = [("swimmer-circle", "reward_per_step",
              [("crm__ddpg.matmul_dtype=float32", "crm", None),
               ("crm__ddpg.matmul_dtype=bfloat16", "crm", None)])]
    full = "swimmer-circle__crm__ddpg.matmul_dtype=float32"
    assert baseline_as_label(full, tasks) == "crm__ddpg.matmul_dtype=float32"
    assert baseline_as_label("crm__ddpg.matmul_dtype=float32", tasks) == \
        "crm__ddpg.matmul_dtype=float32"
    assert baseline_as_label("office__crm", tasks) == "office__crm"  # names no run: as given
    assert baseline_as_label(None, tasks) is None


def test_a_baseline_naming_no_run_is_said_in_the_report(tmp_path):
    from rmjax.sweep.experiment import ReportSpec
    from rmjax.report.markdown import write_report

    exp_dir = tmp_path / "fake"
    rng = np.random.default_rng(0)
    _fake_run(exp_dir, "office-t1", "cpb", rng.uniform(0.1, 0.4, 3))
    _fake_run(exp_dir, "office-t1", "crm", rng.uniform(0.8, 1.0, 3))
    report = write_report(exp_dir, ReportSpec(metric="normalized_reward_per_step",
                                              bootstrap_reps=20, swimmer_path=False,
                                              baseline="cpb__plian")).read_text()
    notes = report.split("## Notes")[1]
    assert '`[report] baseline = "cpb__plian"` names no run (labels: cpb, crm)' in notes
    poi = report.split("## Probability of improvement")[1].split("\n## ")[0]
    assert "| office-t1 | crm | cpb |" in poi  # the task's CPB run, as without the key


# -- [report] window and normalise = "best" ------------------------------------------------------
def _stored_run(exp_dir: pathlib.Path, env: str, algo: str, rows: list[dict],
                stats_window: int) -> pathlib.Path:
    """A run directory written by the real store (its config resolved as a run's is)."""
    from rmjax import store
    from rmjax.train.config import merge, resolve_config
    from rmjax.train.defaults import task_defaults

    cfg = resolve_config(merge(task_defaults(env), {
        "env": env, "algo": algo, "seeds": 2, "steps": 200, "stats_window": stats_window}))
    run_dir = exp_dir / f"{env}__{algo}"
    run_dir.mkdir(parents=True)
    store.write_config(run_dir, cfg)
    store.write_results(run_dir, rows, {"complete": True, "wall_time_s": 1.0})
    return run_dir


def _rr_row(seed, step, shares, best):
    return {"seed": seed, "step": step, "reward_per_step": sum(shares),
            **{f"reward_per_step_share_t{k}": v for k, v in enumerate(shares)},
            **{f"best_reward_per_step_t{k}": v for k, v in enumerate(best)},
            "best_reward_per_step": max((b for b in best if b == b), default=math.nan),
            "wall_time_s": 1.0}


def test_normalise_by_the_best_episode_of_any_run(tmp_path):
    """Two runs of a 2-task round robin and two of a single task: each task's best is the
    best of any run (round robin: t0 0.2 from crm, t1 0.25 from cpb; single: 0.05), and each
    point is the window's per-task shares over their task's best."""
    from rmjax.sweep.experiment import ReportSpec
    from rmjax.report.markdown import add_best_normalized, collect_runs, write_report

    nan = math.nan
    exp_dir = tmp_path / "water"
    _stored_run(exp_dir, "water-m1", "cpb", [
        _rr_row(0, 100, [0.01, 0.02], [0.1, nan]), _rr_row(1, 100, [0.0, 0.0], [nan, nan]),
        _rr_row(0, 200, [0.02, 0.05], [0.1, 0.25]), _rr_row(1, 200, [0.04, 0.0], [0.15, 0.0])],
        1000)
    _stored_run(exp_dir, "water-m1", "crm", [
        _rr_row(0, 100, [0.05, 0.05], [0.2, 0.1]), _rr_row(1, 100, [0.1, 0.0], [0.2, nan]),
        _rr_row(0, 200, [0.1, 0.1], [0.2, 0.2]), _rr_row(1, 200, [0.1, 0.05], [0.2, 0.2])],
        1000)
    single = [{"seed": s, "step": st, "reward_per_step": v, "best_reward_per_step": b,
               "wall_time_s": 1.0}
              for s, st, v, b in [(0, 100, 0.01, 0.02), (1, 100, 0.0, nan),
                                  (0, 200, 0.02, 0.05), (1, 200, 0.03, 0.04)]]
    _stored_run(exp_dir, "water-single-m1", "cpb", single, 100)
    _stored_run(exp_dir, "water-single-m1", "crm", [dict(r, reward_per_step=r["reward_per_step"]
                                                         / 2) for r in single], 100)
    spec = ReportSpec(metric="reward_per_step", normalise="best", window={"water-m1": 1000},
                      bootstrap_reps=20, swimmer_path=False)
    report = write_report(exp_dir, spec).read_text()
    runs = {r.name: r for r in collect_runs(exp_dir)}
    for env in ("water-m1", "water-single-m1"):  # as the report computes them
        add_best_normalized([r for r in runs.values() if r.env == env])
    got = lambda name: runs[name].metrics["normalized_by_best_reward_per_step"].tolist()  # noqa
    np.testing.assert_allclose(got("water-m1__cpb"), [
        0.01 / 0.2 + 0.02 / 0.25, 0.0, 0.02 / 0.2 + 0.05 / 0.25, 0.04 / 0.2])
    np.testing.assert_allclose(got("water-m1__crm"), [
        0.05 / 0.2 + 0.05 / 0.25, 0.1 / 0.2, 0.1 / 0.2 + 0.1 / 0.25, 0.1 / 0.2 + 0.05 / 0.25])
    np.testing.assert_allclose(got("water-single-m1__cpb"), [0.2, 0.0, 0.4, 0.6])
    np.testing.assert_allclose(got("water-single-m1__crm"), [0.1, 0.0, 0.2, 0.3])
    # the report: the metric, each task's best, the windows, and the final medians
    section = report.split("## water-m1")[1].split("\n## ")[0]
    assert "Metric: `normalized_by_best_reward_per_step`" in section
    assert "last 1,000 training episodes" in section and "0.2, 0.25." in section
    assert f"| `water-m1__crm` | 2 | 200 | {np.median([0.9, 0.7]):.4g} |" in section
    single_section = report.split("## water-single-m1")[1].split("\n## ")[0]
    assert "last 100 training episodes" in single_section and ": 0.05." in single_section
    assert "## Notes" not in report  # every run's stats_window is the [report] window


def test_normalise_best_needs_the_best_columns_and_a_reward_metric(tmp_path):
    from rmjax.sweep.experiment import ReportSpec
    from rmjax.report.markdown import write_report

    exp_dir = tmp_path / "old"
    _stored_run(exp_dir, "water-single-m1", "cpb",
                [{"seed": 0, "step": 100, "reward_per_step": 0.1, "wall_time_s": 1.0}], 100)
    with pytest.raises(UserError, match="no best_reward_per_step columns"):
        write_report(exp_dir, ReportSpec(normalise="best", swimmer_path=False))
    office = tmp_path / "office"
    _stored_run(office, "office-t3", "cpb",
                [{"seed": 0, "step": 100, "reward_per_step": 0.1, "wall_time_s": 1.0}], 100)
    with pytest.raises(UserError, match="metric of office-t3 is 'normalized_reward_per_step'"):
        write_report(office, ReportSpec(normalise="best", swimmer_path=False))
    # a window the runs were not trained with is said in the notes
    report = write_report(exp_dir, ReportSpec(window=1000, swimmer_path=False,
                                              bootstrap_reps=20)).read_text()
    assert "`[report] window = 1000` but some runs were trained with another" in report


@pytest.mark.parametrize("report, message", [
    ({"window": 0}, "key 'window': must be a whole number of episodes >= 1"),
    ({"window": "100"}, "key 'window': must be a whole number"),
    ({"window": {"water-m1": 2.5}}, "key 'window': water-m1: must be a whole"),
    ({"normalise": "max"}, "key 'normalise': must be one of 'none', 'best'"),
    ({"normalise": "best", "metric": "eval_return"},
     "key 'normalise': 'best' divides reward_per_step"),
])
def test_bad_report_window_or_normalise_is_a_one_line_error(report, message):
    from rmjax.sweep.experiment import parse_experiment

    with pytest.raises(UserError) as err:
        parse_experiment({"grid": [{"env": "water-single-m1", "algo": "cpb"}],
                          "report": report}, "x.toml")
    assert str(err.value).startswith("x.toml: [report]: ") and message in str(err.value)
    assert "\n" not in str(err.value)


def test_report_window_is_every_runs_stats_window():
    from rmjax.sweep.experiment import parse_experiment

    grid = [{"env": ["water-m1", "water-single-m1"], "algo": "cpb"}]
    exp = parse_experiment({"grid": grid, "report": {"window": {"water-m1": 1000}}}, "x.toml")
    assert [r.config.stats_window for r in exp.runs] == [1000, 100]  # the task default
    with pytest.raises(UserError, match=r"\[\[grid\]\] #1: key 'stats_window' = 50 conflicts "
                                        r"with \[report\] window = 1000 \(water-m1\)"):
        parse_experiment({"grid": grid, "defaults": {"stats_window": 50},
                          "report": {"window": {"water-m1": 1000}}}, "x.toml")
    for name, windows in (("water", {1000}), ("hrm_water", {1000}),
                          ("abstract_mdp_water", {100})):
        exp = load_experiment(ROOT / "experiments" / f"{name}.toml")
        assert {r.config.stats_window for r in exp.runs} == windows, name
        assert exp.report.normalise == "best", name
        assert {exp.report.metric_for(e) for e in exp.envs} == \
            {"normalized_by_best_reward_per_step"}, name


# -- issue 28: greedy curves, default threshold, the IQM plot's limits, unchanged reports --------
def _with_greedy(run_dir: pathlib.Path, scale: float = 1.0) -> None:
    """Add the greedy columns a training run records beside its exploring ones."""
    df = pd.read_csv(run_dir / "metrics.csv")
    df["normalized_eval_reward_per_step"] = (df["normalized_reward_per_step"] * scale).clip(0, 1)
    df.to_csv(run_dir / "metrics.csv", index=False)


def test_greedy_curves_are_drawn_beside_the_training_curves(tmp_path, monkeypatch):
    from rmjax.report import plots
    from rmjax.report.markdown import greedy_metric, write_report
    from rmjax.sweep.experiment import ReportSpec

    drawn = []
    real = plots.learning_curves
    monkeypatch.setattr(plots, "learning_curves", lambda curves, metric, path, **k:
                        drawn.append((metric, pathlib.Path(path).name, k.get("reference")))
                        or real(curves, metric, path, **k))
    exp_dir = tmp_path / "greedy"
    rng = np.random.default_rng(0)
    for algo in ("cpb", "crm"):
        _with_greedy(_fake_run(exp_dir, "office", algo, rng.uniform(0.2, 0.9, 3)), 1.2)
    _fake_run(exp_dir, "office-t3", "crm", rng.uniform(0.2, 0.9, 3))  # no greedy columns
    report = write_report(exp_dir, ReportSpec(bootstrap_reps=20, swimmer_path=False,
                                              reference="original")).read_text()
    assert ("![learning curves for office](plots/curves_office.png) ![greedy evaluation curves "
            "for office](plots/greedy_curves_office.png)") in report
    assert (exp_dir / "plots" / "greedy_curves_office.png").read_bytes()[:4] == b"\x89PNG"
    assert "greedy_curves_office-t3" not in report
    assert not (exp_dir / "plots" / "greedy_curves_office-t3.png").exists()
    # the original's curves are training curves: the overlay goes on the training figure only
    by_file = {name: (metric, ref) for metric, name, ref in drawn}
    assert by_file["curves_office.png"][0] == "normalized_reward_per_step"
    assert by_file["curves_office.png"][1]  # the reference bands
    assert by_file["greedy_curves_office.png"] == ("normalized_eval_reward_per_step", None)
    frame = pd.DataFrame({"reward_per_step": [1.0], "eval_reward_per_step": [math.nan]})
    assert greedy_metric("reward_per_step", [frame]) is None  # never evaluated
    frame["eval_reward_per_step"] = [0.5]
    assert greedy_metric("reward_per_step", [None, frame]) == "eval_reward_per_step"
    assert greedy_metric("eval_reward_per_step", [frame]) is None  # already greedy


def test_a_normalised_metric_has_a_default_threshold(tmp_path):
    from rmjax.report.markdown import write_report
    from rmjax.sweep.experiment import DEFAULT_NORMALIZED_THRESHOLD, ReportSpec

    assert DEFAULT_NORMALIZED_THRESHOLD == 0.9
    assert ReportSpec().threshold_for("office") == 0.9  # normalized_reward_per_step
    assert ReportSpec().threshold_for("swimmer-circle") is None  # reward_per_step
    assert ReportSpec(threshold=0.5).threshold_for("office") == 0.5  # set: it wins
    spec = ReportSpec(threshold={"office": 0.7, "swimmer-circle": 1.0})
    assert [spec.threshold_for(e) for e in ("office", "office-t3", "swimmer-circle")] == \
        [0.7, 0.9, 1.0]
    assert ReportSpec(metric="reward_per_step").threshold_for("office") is None

    exp_dir = tmp_path / "thr"
    _fake_run(exp_dir, "office", "cpb", [0.95, 1.0, 0.5])  # seeds reach 0.9 at 300, 300, never
    report = write_report(exp_dir, ReportSpec(bootstrap_reps=20, swimmer_path=False)).read_text()
    assert "Metric: `normalized_reward_per_step`; threshold 0.9." in report
    row = next(line for line in report.splitlines() if line.startswith("| cpb"))
    assert "| steps to 0.9 | seeds reaching |" in report and "| 300 | 2/3 |" in row
    assert "*steps to threshold*" in report
    # a metric that is not normalised and no threshold: neither the column nor its description
    plain = tmp_path / "plain"
    _fake_run(plain, "office", "cpb", [0.5, 0.6], metric="reward_per_step")
    report = write_report(plain, ReportSpec(metric="reward_per_step", bootstrap_reps=20,
                                            swimmer_path=False)).read_text()
    assert "steps to" not in report and "threshold" not in report


def test_every_algorithm_is_inside_the_final_iqm_axes():
    """Office's RS scored 0 with the interval [0, 0]: its bar's left end is a sticky edge,
    which margins do not pass, and it sat on the axes' left edge."""
    from rmjax.report.plots import comparison_xlim, final_comparison_figure

    panels = [{"title": "office", "metric": "m", "estimates": {
                  "cpb": (0.08, 0.07, 0.09), "crm": (1.0, 1.0, 1.0), "rs": (0.0, 0.0, 0.0)}},
              {"title": "office-t3", "metric": "m", "estimates": {
                  "cpb": (0.99, 0.973, 1.011), "crm": (1.006, 0.987, 1.027)}},
              {"title": "one", "metric": "m", "estimates": {"cpb": (0.5, 0.5, 0.5)}}]
    fig = final_comparison_figure(panels)
    for ax, panel in zip(fig.axes, panels):
        lo, hi = ax.get_xlim()
        values = [v for e in panel["estimates"].values() for v in e]
        assert lo < min(values) and max(values) < hi, (panel["title"], lo, hi)
    assert comparison_xlim([(np.nan, np.nan, np.nan)]) == (0.0, 1.0)


def test_an_unchanged_report_is_not_rewritten(tmp_path):
    """update_report (what a sweep calls at its end) skips a report made from exactly these
    inputs and rewrites it when a run's metrics, a report setting or one of its files changed."""
    import os

    from rmjax.report import fingerprint
    from rmjax.report.markdown import report_is_current, update_report, write_report
    from rmjax.sweep.experiment import ReportSpec

    exp_dir = tmp_path / "same"
    rng = np.random.default_rng(0)
    runs = [_fake_run(exp_dir, "office", a, rng.uniform(0.2, 0.9, 3)) for a in ("cpb", "crm")]
    spec = ReportSpec(bootstrap_reps=10, swimmer_path=False)
    report = exp_dir / "report.md"
    assert not report_is_current(exp_dir, spec)
    path, written = update_report(exp_dir, spec)
    assert path == report and written and (exp_dir / fingerprint.FILE).is_file()

    def rewritten() -> bool:
        os.utime(report, ns=(10**9, 10**9))  # an old mtime, so that any rewrite shows
        _, was = update_report(exp_dir, spec)
        assert was == (report.stat().st_mtime_ns != 10**9)
        return was

    assert not rewritten()  # unchanged
    assert report_is_current(exp_dir, ReportSpec(bootstrap_reps=10, swimmer_path=False))
    assert not report_is_current(exp_dir, ReportSpec(bootstrap_reps=30, swimmer_path=False))
    assert not report_is_current(exp_dir, spec, swimmer_path=True)  # another option
    metrics = runs[1] / "metrics.csv"
    df = pd.read_csv(metrics)
    df.loc[df.index[-1], "normalized_reward_per_step"] = 0.123  # a run's results changed
    df.to_csv(metrics, index=False)
    assert not report_is_current(exp_dir, spec)
    assert rewritten() and not rewritten()
    (exp_dir / "plots" / "final_iqm.png").unlink()  # a file of the report is gone
    assert not report_is_current(exp_dir, spec)
    _fake_run(exp_dir, "office", "rs", [0.1, 0.2, 0.3])  # a new run
    assert not report_is_current(exp_dir, spec)
    # `rmjax plot` (write_report) always writes, and leaves the fingerprint current
    write_report(exp_dir, spec)
    assert (exp_dir / "plots" / "final_iqm.png").is_file() and "`office__rs`" in \
        report.read_text()
    assert not rewritten()
