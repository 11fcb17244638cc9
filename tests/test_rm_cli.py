"""``rmjax rm show|table|dot|check|convert``: output semantics (in-process) and error handling
(subprocess)."""

from __future__ import annotations

import html
import json
import os
import re
import shutil
import subprocess
import sys

import pytest

from rmjax.cli.rm_cmd import load_rm_arg

from conftest import ROOT, SHARED_ICARTE_RMS, run_main

BAD = ROOT / "tests" / "data" / "bad_rms"



def run_subprocess(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, RMJAX_CPU_DEVICES="1")
    return subprocess.run([sys.executable, "-m", "rmjax", *args], capture_output=True,
                          text=True, cwd=ROOT, env=env, timeout=120)


def _office_t3_path(icarte_dir) -> str:
    return str(icarte_dir / "office_t3.txt")


def test_table_json_office_t3(capsys, icarte_dir):
    code, out, err = run_main(capsys, "rm", "table", _office_t3_path(icarte_dir), "--json")
    assert code == 0 and err == ""
    doc = json.loads(out)  # exactly one JSON object
    assert set(doc) == {"props", "initial", "states", "terminal", "transitions"}
    assert doc["props"] == ["e", "f", "g", "n"] and doc["initial"] == 0
    assert doc["states"] == [0, 2, 3, 4] and doc["terminal"] == [1]
    rows = doc["transitions"]
    assert len(rows) == 4 * 16
    assert [r["u"] for r in rows[:17:16]] == [0, 2]
    assert rows[0]["label"] == "" and rows[1]["label"] == "e" and rows[15]["label"] == "efgn"
    by = {(r["u"], r["label"]): r for r in rows}
    assert by[0, "en"] == {"u": 0, "label": "en", "next": None, "reward": 0, "reward_fn": None,
                           "done": True}
    assert by[4, "g"] == {"u": 4, "label": "g", "next": 1, "reward": 1, "reward_fn": None,
                          "done": True}
    assert by[0, "ef"]["next"] == 2 and by[0, "ef"]["done"] is False
    assert by[0, "f"]["next"] == 3
    assert by[2, ""] == {"u": 2, "label": "", "next": 2, "reward": 0, "reward_fn": None,
                         "done": False}


def test_table_json_feature_rewards(capsys):
    code, out, _ = run_main(capsys, "rm", "table", "cheetah_t1", "--json")
    rows = {(r["u"], r["label"]): r for r in json.loads(out)["transitions"]}
    assert code == 0
    assert rows[0, "c"] == {"u": 0, "label": "c", "next": 1, "reward": 0,
                            "reward_fn": "RewardControl", "done": False}
    assert rows[1, "d"]["reward"] == 1000 and rows[1, "d"]["reward_fn"] is None
    code, out, _ = run_main(capsys, "rm", "table",
                            str(ROOT / "rmjax/rm/data/swimmer_circle.rm"), "--json")
    doc = json.loads(out)
    assert doc["initial"] == "wait_b" and doc["terminal"] == ["dead"]
    assert doc["states"] == ["wait_b", "wait_c", "wait_d", "wait_a"]
    rows = {(r["u"], r["label"]): r for r in doc["transitions"]}
    assert rows["wait_b", "quad_b"] == {"u": "wait_b", "label": "quad_b", "next": "wait_c",
                                        "reward": 0, "reward_fn": "control", "done": False}
    assert rows["wait_a", "kill_zonequad_a"]["next"] == "dead"
    assert rows["wait_a", "kill_zonequad_a"]["reward"] == -1000
    assert rows["wait_a", "quad_a"]["reward"] == 1000


def test_table_and_show_print_tables(capsys):
    code, out, _ = run_main(capsys, "rm", "table", "office_t3")
    assert code == 0 and "fall-off" in out
    code, out, _ = run_main(capsys, "rm", "show", "office_t3.rm")
    assert code == 0
    for word in ("States", "Edges", "Phi", "u4", "0.81", "e f g n", "terminal"):
        assert word in out


def test_dot(capsys, tmp_path):
    code, out, _ = run_main(capsys, "rm", "dot", "swimmer_circle")
    assert code == 0 and out.startswith("digraph swimmer_circle {")
    assert "s_wait_a -> s_wait_b" in out and "doublecircle" in out
    target = tmp_path / "rm.dot"
    code, _, _ = run_main(capsys, "rm", "dot", "office_t3", "-o", str(target))
    assert code == 0 and target.read_text().startswith("digraph office_t3")
    code, _, err = run_main(capsys, "rm", "dot", "office_t3", "-o", str(tmp_path / "x.jpg"))
    assert code == 2 and "unknown output type '.jpg'" in err


def test_dot_image(capsys, tmp_path, monkeypatch):
    png = tmp_path / "rm.png"
    if shutil.which("dot"):
        code, _, err = run_main(capsys, "rm", "dot", "office_t3", "-o", str(png))
        assert code == 0 and png.read_bytes()[:4] == b"\x89PNG" and "(graphviz)" in err
    monkeypatch.setattr(shutil, "which", lambda name: None)  # as without Graphviz
    svg = tmp_path / "y.svg"
    code, _, err = run_main(capsys, "rm", "dot", "swimmer_circle", "-o", str(svg))
    assert code == 0 and "(matplotlib)" in err
    text = svg.read_text()
    assert text.lstrip().startswith(("<?xml", "<svg")) and "</svg>" in text
    # Text stays text: every state name and every edge's guard and reward is in the drawing.
    rm = load_rm_arg("swimmer_circle")
    for u in [*rm.states, *rm.terminal]:
        assert f">{u}<" in text, u
    for e in rm.edges:
        assert html.escape(e.formula_text, quote=False) in text, e.formula_text
    assert "-1000" in text and "control" in text
    for suffix, magic in ((".png", b"\x89PNG"), (".pdf", b"%PDF")):
        out = tmp_path / f"z{suffix}"
        code, _, _ = run_main(capsys, "rm", "dot", "office_t3", "-o", str(out))
        assert code == 0 and out.read_bytes()[:4] == magic
    code, _, err = run_main(capsys, "rm", "dot", "office_t3", "-o", str(tmp_path / "g.svg"),
                            "--engine", "graphviz")
    assert code == 2 and "Graphviz is not installed" in err and "--engine matplotlib" in err


def test_draw_layout_puts_states_in_columns_by_distance():
    from rmjax.rm.draw import layout

    rm = load_rm_arg("office_t3")
    pos = layout(rm)
    assert set(pos) == {*rm.states, *rm.terminal}
    x = {u: p[0] for u, p in pos.items()}
    # 0 -> {2, 3} -> 4 -> terminal 1, left to right
    assert x[0] < x[2] == x[3] < x[4] < x[1]
    assert len(set(pos.values())) == len(pos)  # no two states drawn on top of each other


def test_error_in_a_subprocess():
    proc = run_subprocess("rm", "show", str(BAD / "unknown_reward_fn.txt"))
    assert proc.returncode == 2
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rmjax: error: ")
    assert "unknown_reward_fn.txt:4:14: expected a reward function" in lines[0]
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("args, message", [
    (["rm", "show", str(BAD / "native_overlapping_guards.rm")],
     "native_overlapping_guards.rm:6:18: guard overlaps"),
    (["rm", "dot", "no_such_rm"], "no_such_rm: no such file or built-in reward machine"),
    (["rm", "show", "x.json"], "unknown RM file extension '.json'"),
    (["rm", "table", "missing.txt"], "missing.txt: no such file"),
    (["rm", "show", "office_t3", "--gamma", "1.5"], "gamma_rs must be in [0, 1)"),
    (["rm", "table"], "Missing argument"),
    (["rm", "check", str(BAD / "garbage_line.txt")], "garbage_line.txt:4:1: expected a line"),
    (["rm", "check", "no_such_rm"], "no_such_rm: no such file or built-in reward machine"),
    (["rm", "convert", str(BAD / "native_overlapping_guards.rm")], "guard overlaps"),
    (["rm", "convert", "office_t3", "--to", "original"], "Invalid value for '--to'"),
    (["rm", "convert", "office_t3", "-o", "out.txt"], "out.txt: the native format's files end in .rm"),
])
def test_errors_in_process(capsys, args, message):
    code, out, err = run_main(capsys, *args)
    assert code == 2 and out == "", args
    assert len(err.strip().splitlines()) == 1 and message in err, (args, err)
    assert err.startswith("rmjax: error: ")


@pytest.mark.skipif(not SHARED_ICARTE_RMS.is_dir(), reason="needs the shared RM files")
def test_script_entry_point_json():
    proc = run_subprocess("rm", "table", str(SHARED_ICARTE_RMS / "office_t3.txt"), "--json")
    assert proc.returncode == 0 and proc.stderr == ""
    assert json.loads(proc.stdout)["states"] == [0, 2, 3, 4]


# -- rm check / rm convert ---------------------------------------------------------------------

WARNINGS_RM = """\
props a b c
states s0 s1 s2 s3
initial s0
terminal t1 t2
unmatched fall-off
s0 -> s1 : a
s0 -> s0 : !a & b
s1 -> t1 : a & !a
s2 -> t1 : true reward 1
"""
SHADOWED_TXT = """\
0 # initial
[3]
(0, 1, 'a', ConstantRewardFunction(0))
(0, 2, 'a&b', ConstantRewardFunction(1))
(1, 3, 'b', ConstantRewardFunction(1))
"""


def test_check_prints_size_and_no_warnings_for_the_builtins(capsys):
    from rmjax.rm import builtin_names

    code, out, err = run_main(capsys, "rm", "check", "swimmer_circle")
    assert code == 0 and err == ""
    assert "swimmer_circle.rm: ok (native format, rm swimmer_circle)" in out
    assert "states: 4 non-terminal (initial wait_b), 1 terminal (dead)" in out
    assert "propositions: 5 (kill_zone quad_a quad_b quad_c quad_d); 32 labels" in out
    assert "edges: 12" in out and "reward features: control" in out and "no warnings" in out
    for name in builtin_names():
        code, out, _ = run_main(capsys, "rm", "check", name, "--strict")
        assert code == 0 and "no warnings" in out, (name, out)


def test_check_warnings(capsys, tmp_path):
    path = tmp_path / "w.rm"
    path.write_text(WARNINGS_RM)
    code, out, _ = run_main(capsys, "rm", "check", str(path))
    assert code == 0  # warnings alone do not fail the check ...
    warnings = [line for line in out.splitlines() if line.startswith("warning: ")]
    assert warnings == [
        "warning: line 8 (s1 -> t1 : a & !a) is never taken: its guard holds on no label",
        "warning: state 's2' is unreachable from the initial state 's0'",
        "warning: state 's3' is unreachable from the initial state 's0'",
        "warning: terminal state 't1' is unreachable from the initial state 's0'",
        "warning: terminal state 't2' is unreachable from the initial state 's0'",
        "warning: state 's3' has no outgoing edge and is not terminal: every label falls off, "
        "ending the episode with reward 0",
        "warning: proposition 'c' is declared but no guard uses it",
        "warning: no edge reachable from the initial state pays a reward: the RM's reward is "
        "always 0",
    ]
    assert "states: 4 non-terminal (initial s0), 2 terminal (t1, t2)" in out
    code, _, _ = run_main(capsys, "rm", "check", str(path), "--strict")
    assert code == 1  # ... unless --strict
    stay = tmp_path / "stay.rm"
    stay.write_text(WARNINGS_RM.replace("unmatched fall-off", "unmatched stay"))
    _, out, _ = run_main(capsys, "rm", "check", str(stay))
    assert "state 's3' has no outgoing edge and is not terminal: the RM stays there forever" in out
    txt = tmp_path / "shadow.txt"
    txt.write_text(SHADOWED_TXT)
    _, out, _ = run_main(capsys, "rm", "check", str(txt))
    assert ("warning: line 4 (0 -> 2 : a&b) is never taken: the edges before it out of '0' "
            "take every label it matches (first match wins)") in out
    assert "warning: state '2' has no outgoing edge and is not terminal" in out


def test_check_malformed_file_in_a_subprocess(tmp_path):
    proc = run_subprocess("rm", "check", str(BAD / "native_overlapping_guards.rm"))
    assert proc.returncode == 2 and proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "native_overlapping_guards.rm:6:18: guard overlaps" in lines[0]
    assert "Traceback" not in proc.stderr


def test_convert_to_native(capsys, tmp_path, icarte_dir):
    from rmjax.rm import compile_tables, load

    code, out, _ = run_main(capsys, "rm", "convert", _office_t3_path(icarte_dir), "--to", "native")
    assert code == 0 and out.startswith("rm office_t3\nprops e f g n\n")
    # First-match guards made disjoint, then minimised (not `e & !n & !(!e & !f & !n)`).
    assert "u0 -> u2 : e & !n reward 0" in out and "u0 -> u3 : f & !e & !n reward 0" in out
    assert "!(" not in out
    target = tmp_path / "t3.rm"
    code, _, err = run_main(capsys, "rm", "convert", _office_t3_path(icarte_dir), "-o", str(target))
    assert code == 0 and f"wrote {target}" in err and target.read_text() == out
    for name in ("office_t3", "cheetah_t1", "craft_t10", "swimmer_circle"):
        code, _, _ = run_main(capsys, "rm", "convert", name, "-o", str(tmp_path / "x.rm"))
        a, b = compile_tables(load(rmjax_rm_path(name))), compile_tables(load(tmp_path / "x.rm"))
        assert code == 0 and a.props == b.props and a.feature_names == b.feature_names
        for field in ("next_state", "reward_const", "reward_weights", "falls_off"):
            assert (getattr(a, field) == getattr(b, field)).all(), (name, field)
    # The converted file trains like the original: the task's RM tables are the same.
    import rmjax.envs

    converted = rmjax.envs.make_task("office-t3", rm=str(target)).rm
    builtin = rmjax.envs.make_task("office-t3").rm
    assert (converted.next_state == builtin.next_state).all()
    assert (converted.reward_const == builtin.reward_const).all()


def rmjax_rm_path(name: str):
    from rmjax.rm import builtin_path

    return builtin_path(name)


def test_simplify_keeps_a_formulas_meaning():
    """rmjax.rm.formula.simplify on random formulas over 4 atoms: the same truth table."""
    import itertools
    import random

    from rmjax.rm.formula import And, Const, Not, Or, Prop, evaluate, simplify

    rng = random.Random(0)
    names = ("a", "b", "c", "d")

    def rand(depth):
        if depth == 0 or rng.random() < 0.3:
            return Prop(rng.choice(names)) if rng.random() < 0.9 else Const(rng.random() < 0.5)
        kind = rng.choice(("not", "and", "or"))
        if kind == "not":
            return Not(rand(depth - 1))
        args = tuple(rand(depth - 1) for _ in range(rng.randint(2, 3)))
        return And(args) if kind == "and" else Or(args)

    labels = [set(c) for k in range(5) for c in itertools.combinations(names, k)]
    for _ in range(60):
        f = rand(4)
        g = simplify(f)
        assert [evaluate(f, lab) for lab in labels] == [evaluate(g, lab) for lab in labels], (f, g)


REACH_A = """\
rm reach_a
props a n
states u0
initial u0
terminal goal
unmatched fall-off
u0 -> goal : a & !n  reward 1
u0 -> u0   : !a & !n
"""


def test_check_against_a_task_and_env_show_with_the_same_rm(capsys, tmp_path):
    from rmjax.envs.grid_oracle import office_oracle

    code, out, err = run_main(capsys, "rm", "check", "office_t3", "--env", "office-t3")
    steps = office_oracle("office-t3").optimal_steps
    assert code == 0 and err == "" and "ok (original text format" in out
    assert "task office-t3: the RM fits (propositions it labels: a b c d e f g n)" in out
    assert f"oracle: optimal steps {steps}, optimal reward / step" in out
    path = tmp_path / "reach_a.rm"
    path.write_text(REACH_A)
    code, out, _ = run_main(capsys, "rm", "check", str(path), "--env", "office-t3")
    assert code == 0 and "oracle: optimal steps 1, optimal reward / step 1" in out
    code, out, _ = run_main(capsys, "env", "show", "office-t3", "--set",
                            f"env_options.rm={path}")
    rows = [re.split(r"\s{2,}", line.strip()) for line in out.splitlines()]
    facts = {r[0]: r[-1] for r in rows if len(r) == 2}
    assert code == 0 and facts["oracle: optimal steps"] == "1" and "reach_a" in out
    assert facts["RM props"] == "a n"
    # not a grid world: the fit, no oracle
    code, out, _ = run_main(capsys, "rm", "check", "swimmer_circle", "--env", "swimmer-circle")
    assert code == 0 and "task swimmer-circle: the RM fits" in out and "oracle" not in out


def test_check_against_a_task_it_does_not_fit_in_a_subprocess(tmp_path):
    path = tmp_path / "reach_a.rm"
    path.write_text(REACH_A.replace("props a n", "props a n zz").replace("a & !n", "a & !n & zz"))
    for args in (["rm", "check", str(path), "--env", "office-t3"],
                 ["env", "show", "office-t3", "--set", f"env_options.rm={path}"]):
        proc = run_subprocess(*args)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and "Traceback" not in proc.stderr and len(lines) == 1
        assert "ok" not in proc.stdout and str(path) in lines[0]
        assert "propositions ['zz'] that the office world does not label" in lines[0]
