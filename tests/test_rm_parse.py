"""Parsing RM files: the original text format, the native format, the malformed corpus."""

from __future__ import annotations

import pathlib

import pytest

import rmjax.rm as R
from rmjax.errors import UserError
from rmjax.rm.formula import And, Not, Or, Prop

from conftest import PACKAGED_RMS

BAD_RMS = pathlib.Path(__file__).parent / "data" / "bad_rms"
ORIGINAL_NAMES = sorted(["cheetah_t1", "cheetah_t2", "office_t1", "office_t2", "office_t3",
                         "office_t4"] + [f"{w}_t{i}" for w in ("craft", "water")
                                         for i in range(1, 11)])
REQUIRED_BUILTINS = ORIGINAL_NAMES + ["swimmer_circle"]


def test_every_shared_rm_file_loads(icarte_dir):
    files = sorted(icarte_dir.glob("*.txt"))
    assert [f.stem for f in files] == ORIGINAL_NAMES
    for f in files:
        rm = R.load(f)
        assert rm.source_format == "original" and rm.matching == "first"
        assert rm.unmatched == "fall-off"
        assert rm.initial in rm.states
        assert not set(rm.states) & set(rm.terminal)


def test_packaged_copies_equal_the_shared_files(icarte_dir):
    for f in sorted(icarte_dir.glob("*.txt")):
        packaged = PACKAGED_RMS / f.name
        assert packaged.read_bytes() == f.read_bytes()
        assert R.builtin(f.stem).edges == R.load(f).edges


def test_builtin_names_and_unknown_name():
    names = R.builtin_names()
    assert set(REQUIRED_BUILTINS) <= set(names)
    assert "office_t3.rm" in names  # the native twin
    assert R.builtin("office_t3").source_format == "original"
    assert R.builtin("office_t3.rm").source_format == "native"
    with pytest.raises(UserError, match="unknown built-in reward machine 'nope'.*office_t3"):
        R.builtin("nope")


def test_office_t3_structure():
    rm = R.builtin("office_t3")
    assert rm.name == "office_t3"
    assert rm.states == (0, 2, 3, 4) and rm.initial == 0 and rm.terminal == (1,)
    assert rm.props == ("e", "f", "g", "n")
    assert rm.feature_names == ()
    e = rm.edges[1]
    assert (e.source, e.target, e.formula_text, e.line) == (0, 2, "e&!n", 4)
    assert e.formula == And((Prop("e"), Not(Prop("n"))))
    assert rm.edges[7].reward == R.RewardTerm(1.0)
    # First match wins: {e, f} from 0 takes the mail edge (line 4), not the coffee one.
    assert rm.transition(0, {"e", "f"}).target == 2
    assert rm.transition(0, {"e", "n"}).fell_off
    assert rm.transition(4, {"g"}).target == 1


def test_cheetah_t1_reward_functions():
    rm = R.builtin("cheetah_t1")
    assert rm.states == (0, 1) and rm.terminal == () and rm.props == ("c", "d")
    assert rm.feature_names == ("control",)
    control = rm.transition(0, {"c"})
    assert control.target == 1 and control.reward.weights == {"control": 1.0}
    assert control.reward.function == "RewardControl" and control.reward.constant == 0.0
    goal = rm.transition(1, {"d"})
    assert goal.target == 0 and goal.reward == R.RewardTerm(1000.0)
    assert rm.transition(1, {"c"}).target == 1


def test_original_reward_functions_map_to_features():
    text = ("0\n[1]\n(0,0,'a',RewardForward())\n(0,2,'b',RewardBackwards())\n"
            "(0,1,'c',ConstantRewardFunction(-2.5))\n")
    rm = R.parse_original(text, "x.txt")
    assert rm.edges[0].reward.weights == {"control": 1.0, "forward": 1.0}
    assert rm.edges[1].reward.weights == {"control": 1.0, "forward": -1.0}
    assert rm.edges[2].reward == R.RewardTerm(-2.5)


def test_original_tolerates_blank_lines_comments_and_true():
    text = "# header\n\n3   # initial\n[ ]  # none\n\n(3, 3, ' True ', RewardControl())  # loop\n"
    rm = R.parse_original(text, "x.txt")
    assert rm.states == (3,) and rm.terminal == () and rm.props == ()
    assert rm.transition(3, set()).target == 3


def _expectation(path: pathlib.Path) -> tuple[str, str]:
    """A corpus file's last line: ``# expect: LINE:COL: message`` (``-`` for no position)."""
    last = path.read_text().rstrip("\n").splitlines()[-1]
    assert last.startswith("# expect: "), path
    where, message = last[len("# expect: "):].split(": ", 1)
    return where, message


@pytest.mark.parametrize("path", sorted(BAD_RMS.iterdir()), ids=lambda p: p.name)
def test_bad_rm_corpus(path):
    where, message = _expectation(path)
    with pytest.raises(UserError) as info:
        R.load(path)
    text = str(info.value)
    assert "\n" not in text
    prefix = f"{path}: " if where == "-" else f"{path}:{where}: "
    assert text.startswith(prefix), text
    assert message in text, text


def test_corpus_covers_the_required_kinds():
    names = {p.name for p in BAD_RMS.iterdir()}
    for kind in ("truncated", "unknown_reward_fn", "formula", "undefined_state",
                 "undefined_prop", "duplicate_edge", "overlapping", "not_covering",
                 "edge_out_of_terminal"):
        assert any(kind in n for n in names), kind


def test_load_errors(tmp_path):
    with pytest.raises(UserError, match=r"x\.json: unknown RM file extension '\.json'"):
        R.load(tmp_path / "x.json")
    with pytest.raises(UserError, match="no such file"):
        R.load(tmp_path / "missing.rm")
    (tmp_path / "empty.txt").write_text("# nothing\n")
    with pytest.raises(UserError, match="empty.txt: empty file"):
        R.load(tmp_path / "empty.txt")


NATIVE = """\
# every feature of the syntax
rm demo
props b a c
states s0 s1
initial s0
terminal goal
s0 -> s1   : a and not (b or c)      reward 2*forward + control - 0.5
s0 -> s0   : !a | b | c              reward -control
s1 -> goal : (a & b) | false         reward 10
s1 -> s1   : !(a & b) & true
"""


def test_native_syntax():
    rm = R.parse_native(NATIVE, "demo.rm")
    assert rm.name == "demo" and rm.source_format == "native" and rm.matching == "unique"
    assert rm.props == ("a", "b", "c")  # sorted
    assert rm.states == ("s0", "s1") and rm.terminal == ("goal",) and rm.initial == "s0"
    assert rm.edges[0].formula == And((Prop("a"), Not(Or((Prop("b"), Prop("c"))))))
    assert rm.edges[0].formula_text == "a and not (b or c)"
    assert rm.edges[0].reward == R.RewardTerm(-0.5, {"forward": 2.0, "control": 1.0})
    assert rm.edges[0].reward.feature_text() == "control + 2*forward"
    assert rm.edges[1].reward.weights == {"control": -1.0}
    assert rm.edges[3].reward == R.RewardTerm(0.0)
    assert rm.feature_names == ("control", "forward")
    assert rm.transition("s0", {"a"}).target == "s1"
    assert rm.transition("s0", {"a", "c"}).target == "s0"
    assert rm.transition("s1", {"a", "b"}).target == "goal"


def test_native_overlap_with_same_effect_is_allowed():
    text = ("props a b\nstates s\ninitial s\nterminal t\n"
            "s -> t : a reward 1\ns -> t : b reward 1\ns -> s : !a & !b\n")
    rm = R.parse_native(text)
    assert rm.transition("s", {"a", "b"}).target == "t"


@pytest.mark.parametrize("mode, target", [("stay", "s"), ("fall-off", None)])
def test_native_unmatched_modes(mode, target):
    text = f"props a b\nstates s\ninitial s\nterminal t\nunmatched {mode}\ns -> t : a reward 1\n"
    rm = R.parse_native(text)
    tr = rm.transition("s", {"b"})
    assert tr.target == target and tr.reward == R.RewardTerm(0.0)


def test_swimmer_circle():
    rm = R.builtin("swimmer_circle")
    assert rm.props == ("kill_zone", "quad_a", "quad_b", "quad_c", "quad_d")
    assert rm.states == ("wait_b", "wait_c", "wait_d", "wait_a") and rm.initial == "wait_b"
    assert rm.terminal == ("dead",) and rm.feature_names == ("control",)
    control = R.RewardTerm(0.0, {"control": 1.0})
    order = ["wait_b", "wait_c", "wait_d", "wait_a"]
    for i, u in enumerate(order):
        # The kill zone wins over any quadrant.
        for q in "abcd":
            dead = rm.transition(u, {"kill_zone", f"quad_{q}"})
            assert dead.target == "dead" and dead.reward == R.RewardTerm(-1000.0)
        wanted = f"quad_{u[-1]}"
        nxt = rm.transition(u, {wanted})
        if u == "wait_a":
            assert nxt.target == "wait_b" and nxt.reward == R.RewardTerm(1000.0)
        else:
            assert nxt.target == order[i + 1] and nxt.reward == control
        for q in "abcd":
            if f"quad_{q}" != wanted:
                stay = rm.transition(u, {f"quad_{q}"})
                assert stay.target == u and stay.reward == control


def test_swimmer_laps_rm():
    one = R.swimmer_laps_rm(1)
    assert [(e.source, e.target, e.formula, e.reward) for e in one.edges] == \
        [(e.source, e.target, e.formula, e.reward) for e in R.builtin("swimmer_circle").edges]
    two = R.swimmer_laps_rm(2)
    assert len(two.states) == 8 and two.props == one.props
    assert two.transition("lap0_wait_a", {"quad_a"}).target == "lap1_wait_b"
    assert two.transition("lap0_wait_a", {"quad_a"}).reward.constant == 0.0
    last = two.transition("lap1_wait_a", {"quad_a"})
    assert last.target == "lap0_wait_b" and last.reward == R.RewardTerm(1000.0)
    with pytest.raises(UserError):
        R.swimmer_laps_rm(0)


def test_native_round_trip_of_every_builtin():
    for name in R.builtin_names():
        rm = R.builtin(name)
        back = R.parse_native(R.to_native_text(rm))
        assert len(back.states) == len(rm.states) and back.props == rm.props
