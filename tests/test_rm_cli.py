"""``rmjax rm show|table|dot``: output semantics (in-process) and error handling (subprocess)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

from rmjax.cli import main

from conftest import ROOT, SHARED_ICARTE_RMS

BAD = ROOT / "tests" / "data" / "bad_rms"


def run_main(capsys, *args: str) -> tuple[int, str, str]:
    """Run the CLI in-process; returns (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as info:
        main(list(args))
    out = capsys.readouterr()
    return info.value.code, out.out, out.err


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
        code, _, _ = run_main(capsys, "rm", "dot", "office_t3", "-o", str(png))
        assert code == 0 and png.read_bytes()[:4] == b"\x89PNG"
    monkeypatch.setattr(shutil, "which", lambda name: None)  # as without Graphviz
    code, _, err = run_main(capsys, "rm", "dot", "office_t3", "-o", str(tmp_path / "y.svg"))
    assert code == 2 and "Graphviz is not installed" in err and ".dot output works" in err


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
