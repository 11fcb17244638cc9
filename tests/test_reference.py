"""The report's reference overlay (rmjax.report.reference) on small stored result trees."""

from __future__ import annotations

import csv
import itertools
import math

import numpy as np
import pytest

from rmjax.errors import UserError
from rmjax.report import reference
from rmjax import store
from rmjax.sweep.experiment import ReportSpec, load_experiment, parse_experiment
from rmjax.report.markdown import write_report

ORIGINAL = reference.SOURCES["original"]
STEPS = [50_000, 100_000, 250_000, 500_000]


def _store_run(exp_dir, env, algo, per_seed: dict[str, list[list[float]]], steps=STEPS,
               learner=None, tag=None, **defaults):
    """A run written with the result store's own API: ``per_seed[column][seed]`` is the
    column's value at each of ``steps``."""
    table = {"env": env, "algo": algo, **({"learner": learner} if learner else {}),
             **({"tag": tag} if tag else {})}
    exp = parse_experiment({"defaults": {"seeds": len(next(iter(per_seed.values()))),
                                         "steps": steps[-1], **defaults},
                            "grid": [table]}, "fixture.toml")
    run = exp.runs[0]
    run_dir = exp_dir / run.name
    run_dir.mkdir(parents=True)
    store.write_config(run_dir, run.config)
    rows = [{"seed": s, "step": st, **{c: v[s][i] for c, v in per_seed.items()}}
            for s in range(len(next(iter(per_seed.values())))) for i, st in enumerate(steps)]
    store.write_results(run_dir, rows, {"complete": True, "wall_time_s": 1.0})
    return run_dir


def _original_csv(algo, task):
    with open(ORIGINAL / "cheetah_per_seed.csv") as f:
        return [r for r in csv.DictReader(f) if r["algorithm"] == algo and r["task"] == task]


def _fisher_two_sided(a, b, c, d):
    """Fisher's exact test by hand: the hypergeometric tables with the margins of
    [[a, b], [c, d]] no more probable than it."""
    row, col, n = a + b, a + c, a + b + c + d
    prob = lambda x: math.comb(col, x) * math.comb(n - col, row - x) / math.comb(n, row)  # noqa: E731
    p0 = prob(a)
    return sum(prob(x) for x in range(max(0, row + col - n), min(row, col) + 1)
               if prob(x) <= p0 * (1 + 1e-7))


def _rank_sum_two_sided(ours, theirs):
    """The exact Mann-Whitney U test by hand (no ties): every way of drawing len(ours) of the
    pooled ranks, the two-sided p twice the smaller tail at ours' U, at most 1."""
    pooled = sorted(ours + theirs)
    ranks = {v: i + 1 for i, v in enumerate(pooled)}
    n = len(ours)
    u = sum(ranks[v] for v in ours) - n * (n + 1) / 2
    us = [sum(c) - n * (n + 1) / 2 for c in itertools.combinations(range(1, len(pooled) + 1), n)]
    low, high = sum(x <= u for x in us) / len(us), sum(x >= u for x in us) / len(us)
    return min(1.0, 2 * min(low, high))


def _section(report, env):
    return report.split(f"## {env}\n")[1].split("\n## ")[0]


def _table(text, column):
    """The rows (header -> cell) of the markdown table in ``text`` that has ``column``."""
    lines = text.splitlines()
    cells = lambda line: [c.strip() for c in line.strip().strip("|").split("|")]  # noqa: E731
    for i, line in enumerate(lines):
        if line.startswith("|") and column in cells(line):
            header, rows = cells(line), []
            for row in lines[i + 2:]:
                if not row.startswith("|"):
                    break
                rows.append(dict(zip(header, cells(row))))
            return rows
    raise AssertionError(f"no table with column {column!r}")


@pytest.fixture
def cheetah_dir(tmp_path):
    exp_dir = tmp_path / "cheetah"
    # 3 seeds; reward per step at 50k, 100k, 250k, 500k, and the cumulative bonus count.
    _store_run(exp_dir, "cheetah-rm1", "crm",
               {"reward_per_step": [[-0.5, 1.0, 4.0, 6.5], [-0.6, -0.5, 2.0, 3.0],
                                    [-0.6, -0.6, -0.6, -0.6]],
                "bonus": [[0, 3, 40, 200], [0, 0, 9, 30], [0, 0, 0, 0]],
                "episodes": [[50, 100, 250, 500]] * 3},
               stats_window=100)
    _store_run(exp_dir, "cheetah-rm1", "cpb",
               {"reward_per_step": [[-0.6, -0.6, -0.6, -0.6]] * 2 + [[-0.6, -0.6, 1.0, 2.5]],
                "bonus": [[0, 0, 0, 0]] * 2 + [[0, 0, 1, 5]],
                "episodes": [[50, 100, 250, 500]] * 3},
               stats_window=100)
    return exp_dir


def test_per_seed_table_against_the_shipped_cheetah_seeds(cheetah_dir):
    report = write_report(cheetah_dir, ReportSpec(reference="original", bootstrap_reps=20,
                                                  reference_steps=[100_000, 500_000, 3_000_000],
                                                  swimmer_path=False)).read_text()
    sec = _section(report, "cheetah-rm1")
    assert "domain `cheetah-M1`" in sec and "fall-off bug" in sec
    assert "left out: 3,000,000" in sec  # past our runs' 500k
    from scipy.stats import fisher_exact

    learned = {(r["ours"], r["step"]): r for r in _table(sec, "Fisher p")}
    assert sorted(learned) == [(a, s) for a in ("cpb", "crm") for s in ("100,000", "500,000")]
    ours_k = {("crm", "100,000"): 1, ("crm", "500,000"): 2,
              ("cpb", "100,000"): 0, ("cpb", "500,000"): 1}
    for (algo, step), row in learned.items():
        theirs = [float(r[f"rps_{int(step.replace(',', '')) // 1000}k"])
                  for r in _original_csv(algo, "cheetah-rm1")]
        big_k = sum(v > 0 for v in theirs)
        k = ours_k[(algo, step)]
        assert row["reference algo"] == {"crm": "crm", "cpb": "ql"}[algo]
        assert row["ours learned"] == f"{k}/3" and row["ref. learned"] == f"{big_k}/20"
        p = _fisher_two_sided(k, 3 - k, big_k, 20 - big_k)
        assert p == pytest.approx(fisher_exact([[k, 3 - k], [big_k, 20 - big_k]]).pvalue)
        assert float(row["Fisher p"]) == pytest.approx(p, rel=1e-2)
        good = [v for v in theirs if v > 0]
        assert row["ref. learned range"] == (f"{min(good):.3g} to {max(good):.3g}" if good
                                             else "-")
    # medians over all seeds, and the rank-sum test of all seeds' values (CRM has no ties)
    ours_at = {("crm", "100,000"): [1.0, -0.5, -0.6], ("crm", "500,000"): [6.5, 3.0, -0.6],
               ("cpb", "100,000"): [-0.6, -0.6, -0.6], ("cpb", "500,000"): [-0.6, -0.6, 2.5]}
    for (algo, step), row in learned.items():
        theirs = [float(r[f"rps_{int(step.replace(',', '')) // 1000}k"])
                  for r in _original_csv(algo, "cheetah-rm1")]
        assert row["ours median"] == f"{np.median(ours_at[(algo, step)]):.3g}"
        assert row["ref. median"] == f"{np.median(theirs):.3g}"
        if algo == "crm":
            p = _rank_sum_two_sided(ours_at[(algo, step)], theirs)
            assert float(row["rank-sum p"]) == pytest.approx(p, rel=1e-2)
    # ours 6.5, 3.0, -0.6 among the original's 2.08-7.49: no clear shift in level
    assert float(learned[("crm", "500,000")]["rank-sum p"]) > 0.1
    # the shipped data's README: at 500k, task 1 CRM 20/20 learned, CPB 1/20
    assert learned[("crm", "500,000")]["ref. learned"] == "20/20"
    assert learned[("cpb", "500,000")]["ref. learned"] == "1/20"
    assert learned[("crm", "500,000")]["ours learned range"] == "3 to 6.5"
    assert learned[("cpb", "100,000")]["ours learned range"] == "-"

    bonus = {r["ours"]: r for r in _table(sec, "ours seeds")}
    theirs = sorted(float(r["first_bonus_step"]) for r in _original_csv("crm", "cheetah-rm1")
                    if r["first_bonus_step"] and float(r["first_bonus_step"]) <= 500_000)
    assert [bonus["crm"][c] for c in ("ours seeds", "ours median", "ours range")] == \
        ["2/3", "175,000", "100,000 to 250,000"]
    assert bonus["crm"]["ref. seeds"] == f"{len(theirs)}/20"
    assert bonus["crm"]["ref. median"] == f"{int(np.median(theirs)):,}"
    assert bonus["cpb"]["ours seeds"] == "1/3" and bonus["cpb"]["ours median"] == "250,000"


def test_learned_row_sees_a_shift_in_level_where_every_seed_learns():
    # every seed learns in both (Fisher p = 1), but ours sit below all of theirs
    theirs = np.linspace(5.0, 9.0, 20)
    low = reference.learned_row(np.array([1.0, 1.5, 2.0, 2.5, 3.0, 3.5]), theirs)
    assert low["k"] == 6 and low["K"] == 20 and low["p"] == 1.0
    assert low["p_rank"] < 0.001 and low["ours_median"] == 2.25 and low["theirs_median"] == 7.0
    alike = reference.learned_row(theirs[::4] + 0.01, theirs)
    assert alike["p_rank"] > 0.5
    none = reference.learned_row(np.array([]), theirs)
    assert math.isnan(none["p"]) and math.isnan(none["p_rank"]) and math.isnan(none["ours_median"])


def test_an_unfinished_run_is_compared_where_it_has_got_to(tmp_path):
    # CRM has reached 100k of its 500k while CPB is complete: CRM's rows stop at 100k and
    # its final comparison is at 100k, not at CPB's 500k.
    exp_dir = tmp_path / "cheetah"
    _store_run(exp_dir, "cheetah-rm2", "cpb",
               {"reward_per_step": [[-0.6, 1.0, 2.0, 3.0]] * 3, "bonus": [[0, 1, 2, 3]] * 3},
               stats_window=100)
    _store_run(exp_dir, "cheetah-rm2", "crm",
               {"reward_per_step": [[-0.6, 2.0]] * 3, "bonus": [[0, 4]] * 3},
               steps=[50_000, 100_000], stats_window=100)
    report = write_report(exp_dir, ReportSpec(reference="original", bootstrap_reps=20,
                                              reference_steps=[100_000, 500_000],
                                              swimmer_path=False)).read_text()
    sec = _section(report, "cheetah-rm2")
    final = {r["ours"]: r for r in _table(sec, "ref. median")}
    assert final["crm"]["step"] == "100,000" and final["cpb"]["step"] == "500,000"
    assert final["crm"]["ours median"] == "2" and final["cpb"]["ours median"] == "3"
    learned = sorted((r["ours"], r["step"]) for r in _table(sec, "Fisher p"))
    assert learned == [("cpb", "100,000"), ("cpb", "500,000"), ("crm", "100,000")]
    bonus = {r["ours"]: r for r in _table(sec, "ours seeds")}
    assert bonus["crm"]["by step"] == "100,000" and bonus["cpb"]["by step"] == "500,000"


def test_the_plot_gets_the_reference_bands(cheetah_dir, monkeypatch):
    from rmjax.report import plots

    seen = {}
    real = plots.learning_curves
    monkeypatch.setattr(plots, "learning_curves", lambda curves, metric, path, **kw:
                        seen.update(kw, curves=curves) or real(curves, metric, path, **kw))
    write_report(cheetah_dir, ReportSpec(reference="original:cheetah-M1", bootstrap_reps=20,
                                         swimmer_path=False))
    bands = {b.algo: b for b in seen["reference"]}
    assert set(bands) == {"crm", "ql"}
    assert bands["ql"].like == "cpb" and bands["crm"].like == "crm"
    assert bands["ql"].like in [lab for lab, _ in seen["curves"]]
    with open(ORIGINAL / "summary" / "cheetah-M1-crm.txt") as f:
        rows = [[float(x) for x in line.split("\t")] for line in f if line.strip()]
    rows = [r for r in rows if r[0] * 1000 <= 500_000]  # drawn up to our runs' length
    np.testing.assert_allclose(bands["crm"].steps, [r[0] * 1000 for r in rows])
    np.testing.assert_allclose(bands["crm"].q25, [r[1] for r in rows])
    np.testing.assert_allclose(bands["crm"].q50, [r[2] for r in rows])
    np.testing.assert_allclose(bands["crm"].q75, [r[3] for r in rows])
    # without the setting: no bands, no reference section
    seen.clear()
    report = write_report(cheetah_dir, ReportSpec(bootstrap_reps=20)).read_text()
    assert not seen["reference"] and "**Reference**" not in report


def test_hrm_runs_map_to_the_originals_hrm_and_a_task_without_a_domain_is_noted(
        tmp_path, monkeypatch):
    from rmjax.report import plots

    exp_dir = tmp_path / "office"
    vals = {"normalized_reward_per_step": [[0.1, 0.5, 0.8, 0.9]] * 2}
    _store_run(exp_dir, "office", "cpb", vals, learner="hrm", tag="hrm")
    _store_run(exp_dir, "office", "cpb", vals)
    _store_run(exp_dir, "office-t1", "crm", vals)
    calls = {}
    real = plots.learning_curves
    monkeypatch.setattr(plots, "learning_curves", lambda curves, metric, path, **kw:
                        calls.update({kw["title"].split(":")[0]: kw["reference"]})
                        or real(curves, metric, path, **kw))
    report = write_report(exp_dir, ReportSpec(reference="original", bootstrap_reps=20,
                                              swimmer_path=False)).read_text()
    assert {b.algo: b.like for b in calls["office"]} == {"hrm": "cpb__hrm", "ql": "cpb"}
    assert not calls["office-t1"]  # the original's single office task is t3
    assert "has no domain for task `office-t1`" in report.split("## Notes")[1]
    sec = _section(report, "office")
    assert "domain `office`" in sec and "compare shapes and orderings" in sec
    last = {r["ours"]: r for r in _table(sec, "ref. median")}
    assert last["cpb__hrm"]["reference algo"] == "hrm" and last["cpb"]["ours median"] == "0.9"
    with open(ORIGINAL / "summary" / "office-hrm.txt") as f:
        final = f.read().split("\n")[-2].split("\t")  # its last point, 99k
    assert last["cpb__hrm"]["ref. step"] == "99,000"
    assert float(last["cpb__hrm"]["ref. median"]) == pytest.approx(float(final[2]), rel=1e-3)

    # a reference of another quantity than the report's metric is not drawn
    report = write_report(exp_dir, ReportSpec(metric="reward_per_step", reference="original",
                                              bootstrap_reps=20)).read_text()
    assert "is not of the report's metric `reward_per_step` but of " \
           "`normalized_reward_per_step`; not drawn" in report


def test_a_directory_of_the_same_format(tmp_path, monkeypatch):
    src = tmp_path / "mine"
    (src / "summary").mkdir(parents=True)
    (src / "summary" / "lines-crm.txt").write_text("100.0\t0.1\t0.2\t0.3\n250.0\t0.4\t0.5\t0.6\n")
    exp_dir = tmp_path / "exp"
    _store_run(exp_dir, "office-t3", "crm",
               {"normalized_reward_per_step": [[0.1, 0.2, 0.3, 0.4]] * 2})
    monkeypatch.chdir(tmp_path)
    report = write_report(exp_dir, ReportSpec(reference="mine:lines", bootstrap_reps=20,
                                              swimmer_path=False)).read_text()
    row = _table(_section(report, "office-t3"), "ref. median")[0]
    assert list(row.values()) == ["crm", "crm", "500,000", "0.4", "0.4 to 0.4", "250,000",
                                  "0.5", "0.4 to 0.6"]
    assert "`mine`'s 25th/50th/75th" in report
    ReportSpec(reference="mine:lines")  # valid from here


@pytest.mark.parametrize("value, expected", [
    ('"orignal"', "unknown reference 'orignal': no such source (expected 'original'"),
    ('"original:ofice"', "no domain 'ofice' in original (domains: cheetah-M1, cheetah-M2, "
                         "craft, craft-single, office"),
    ('{ office = "original:craft", office-t3 = "x/y" }', "unknown reference 'x/y'"),
])
def test_a_bad_reference_is_a_one_line_error(tmp_path, value, expected):
    f = tmp_path / "exp.toml"
    f.write_text(f'[[grid]]\nenv = "office-t3"\nalgo = "crm"\n[report]\nreference = {value}\n')
    with pytest.raises(UserError) as info:
        load_experiment(f)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"{f}: [report]: key 'reference': ")
    assert expected in msg
    f.write_text('[[grid]]\nenv = "office-t3"\nalgo = "crm"\n[report]\nreference_steps = [0]\n')
    with pytest.raises(UserError, match="key 'reference_steps'"):
        load_experiment(f)


def test_shipped_data_and_algorithm_names():
    assert len(list((ORIGINAL / "summary").glob("*.txt"))) == 52
    assert (ORIGINAL / "README.md").is_file()
    assert reference.original_algo("cpb", None) == "ql"
    assert reference.original_algo("rs", "qlearning") == "ql-rs"
    assert reference.original_algo("rs", "hrm") == "hrm-rs"
    assert reference.original_algo("crm", "ddpg") == "crm"
    assert reference.original_algo("qrm", None) is None
