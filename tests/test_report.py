"""Report and plots from a tiny real sweep; the statistics behind the tables."""

from __future__ import annotations

import math
import pathlib
import shutil

import numpy as np
import pandas as pd
import pytest

from rmjax.sweep.experiment import load_experiment
from rmjax.sweep.plots import interval_estimates, iqm
from rmjax.sweep.report import final_values, steps_to_threshold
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
    pngs = sorted(p.name for p in (exp_dir / "plots").glob("*.png"))
    assert pngs == ["curves_office-t3.png", "final_iqm.png"]
    for name in pngs:
        assert f"(plots/{name})" in report
        assert (exp_dir / "plots" / name).read_bytes()[:4] == b"\x89PNG"

    # `rmjax plot DIR` regenerates both from the stored results, without training.
    from rmjax.cli import main

    shutil.rmtree(exp_dir / "plots")
    (exp_dir / "report.md").unlink()
    with pytest.raises(SystemExit) as info:
        main(["plot", str(exp_dir)])
    assert info.value.code == 0
    assert (exp_dir / "report.md").read_text().count("| crm") == 2  # run table + IQM table
    assert sorted(p.name for p in (exp_dir / "plots").glob("*.png")) == pngs

    # The sweep command on the finished experiment skips everything.
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:
        main(["sweep", str(ROOT / "experiments" / "smoke.toml"), "--results", str(tmp_path),
              "--no-progress"])
    assert info.value.code == 0
    assert capsys.readouterr().err.count("already complete, skipped") == 2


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
