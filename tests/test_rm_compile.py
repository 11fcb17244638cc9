"""Compiling RMs to dense tables, RS potentials, multi-task unions, stepping with JAX."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rmjax.rm as R
from rmjax.errors import UserError
from rmjax.rm.formula import Prop

PROPS = ("a", "b", "c")


def _arrays(c: R.CompiledRM) -> dict[str, np.ndarray]:
    names = ("next_state", "reward_const", "reward_weights", "falls_off", "is_terminal",
             "potential", "initial_states")
    return {n: np.asarray(getattr(c, n)) for n in names}


def _assert_same_arrays(a: R.CompiledRM, b: R.CompiledRM) -> None:
    for name, x in _arrays(a).items():
        np.testing.assert_array_equal(x, _arrays(b)[name], err_msg=name)
    assert a.props == b.props and a.feature_names == b.feature_names


def test_every_shared_rm_compiles(icarte_dir):
    for f in sorted(icarte_dir.glob("*.txt")):
        rm = R.load(f)
        c = R.compile_rm(rm)
        U, P = len(rm.states), len(rm.props)
        assert c.num_states == U and c.terminal_index == U and c.num_labels == 2 ** P
        assert c.next_state.dtype == jnp.int32 and c.reward_const.dtype == jnp.float32
        assert c.reward_weights.shape == (U + 1, 2 ** P, len(rm.feature_names))
        assert c.state_names == tuple(str(u) for u in rm.states)
        assert c.props == rm.props
        a = _arrays(c)
        # The terminal is absorbing and pays nothing.
        assert (a["next_state"][U] == U).all()
        assert (a["reward_const"][U] == 0).all() and (a["reward_weights"][U] == 0).all()
        assert a["is_terminal"].tolist() == [False] * U + [True]
        # Fall-offs go to the terminal and pay 0 (not the original's goal reward).
        off = a["falls_off"]
        assert (a["next_state"][off] == U).all() and (a["reward_const"][off] == 0).all()
        assert int(c.initial_state) == rm.states.index(rm.initial)


def test_office_t3_spot_checks():
    c = R.compile_rm(R.builtin("office_t3"))
    assert c.props == ("e", "f", "g", "n") and c.state_names == ("0", "2", "3", "4")
    U = c.num_states
    en = R.label_mask({"e", "n"}, c.props)
    assert en == 0b1001
    assert int(c.next_state[0, en]) == U and bool(c.falls_off[0, en])
    assert float(c.reward_const[0, en]) == 0.0
    g = R.label_mask({"g"}, c.props)
    assert int(c.next_state[3, g]) == U and not bool(c.falls_off[3, g])
    assert float(c.reward_const[3, g]) == 1.0
    ef = R.label_mask({"e", "f"}, c.props)
    assert int(c.next_state[0, ef]) == 1  # state 2 (mail first: first match wins)
    assert int(c.next_state[1, R.label_mask({"f"}, c.props)]) == 3  # 2 -> 4
    assert int(c.next_state[0, 0]) == 0


def test_cheetah_t1_spot_checks():
    c = R.compile_rm(R.builtin("cheetah_t1"))
    assert c.feature_names == ("control",) and c.props == ("c", "d")
    cl, dl = R.label_mask({"c"}, c.props), R.label_mask({"d"}, c.props)
    assert int(c.next_state[0, cl]) == 1 and float(c.reward_weights[0, cl, 0]) == 1.0
    assert int(c.next_state[1, dl]) == 0 and float(c.reward_const[1, dl]) == 1000.0
    assert float(c.reward_weights[1, dl, 0]) == 0.0
    assert not np.asarray(c.falls_off).any()


def test_native_and_original_office_t3_compile_to_the_same_arrays():
    _assert_same_arrays(R.compile_rm(R.builtin("office_t3")),
                        R.compile_rm(R.builtin("office_t3.rm")))


def test_native_round_trip_compiles_to_the_same_arrays():
    for name in R.builtin_names():
        rm = R.builtin(name)
        _assert_same_arrays(R.compile_rm(rm), R.compile_rm(R.parse_native(R.to_native_text(rm))))


def test_swimmer_laps_rm_1_is_swimmer_circle():
    a, b = R.compile_rm(R.swimmer_laps_rm(1)), R.compile_rm(R.builtin("swimmer_circle"))
    _assert_same_arrays(a, b)
    assert R.compile_rm(R.swimmer_laps_rm(3)).num_states == 12


def test_potentials_sign_office_t3():
    phi = R.potentials(R.builtin("office_t3"), 0.9)
    assert phi[4] == pytest.approx(1.0) and phi[2] == pytest.approx(0.9)
    assert phi[3] == pytest.approx(0.9) and phi[0] == pytest.approx(0.81)
    assert phi[1] == 0.0  # terminal
    # Phi increases toward the goal (the original code's -V would decrease).
    assert phi[0] < phi[2] < phi[4]
    c = R.compile_rm(R.builtin("office_t3"), gamma_rs=0.9)
    np.testing.assert_allclose(np.asarray(c.potential), [0.81, 0.9, 0.9, 1.0, 0.0], rtol=1e-6)


def test_potentials_positive_cycle_converges():
    # cheetah_t1: 0 -> 1 (0), 1 -> 0 (+1000) forever; V1 = 1000 + g^2 V1.
    g = 0.9
    phi = R.potentials(R.builtin("cheetah_t1"), g)
    assert phi[1] == pytest.approx(1000 / (1 - g * g), rel=1e-8)
    assert phi[0] == pytest.approx(g * phi[1], rel=1e-8)
    assert R.potentials(R.builtin("cheetah_t1"), 0.0) == {0: 0.0, 1: 1000.0}
    for bad in (1.0, -0.1):
        with pytest.raises(UserError, match=r"gamma_rs must be in \[0, 1\)"):
            R.potentials(R.builtin("cheetah_t1"), bad)


def test_potentials_ignore_feature_rewards_and_fall_offs():
    text = ("props a\nstates s t\ninitial s\nterminal goal\nunmatched fall-off\n"
            "s -> t : a reward 1000*control\nt -> goal : a reward 5\n")
    phi = R.potentials(R.parse_native(text), 0.5)
    assert phi == {"s": 2.5, "t": 5.0, "goal": 0.0}


def test_multitask_union():
    rms = [R.builtin(f"office_t{i}") for i in range(1, 5)]
    c = R.compile_rm(rms)
    assert c.props == ("a", "b", "c", "d", "e", "f", "g", "n")
    assert np.asarray(c.initial_states).tolist() == [0, 2, 4, 8]
    assert c.num_states == 12 and c.state_names[:3] == ("t0:0", "t0:1", "t1:0")
    U = c.num_states
    union = R.compile_tables(rms)
    offset = 0
    for rm in rms:
        single = R.compile_tables(rm)
        n = len(rm.states)
        for label in range(c.num_labels):
            true = R.label_props(label, c.props)
            own = R.label_mask([p for p in true if p in rm.props], rm.props)
            nxt = single.next_state[:n, own]
            expected = np.where(nxt == n, U, offset + nxt)
            np.testing.assert_array_equal(union.next_state[offset:offset + n, label], expected)
            np.testing.assert_array_equal(union.reward_const[offset:offset + n, label],
                                          single.reward_const[:n, own])
        single = R.compile_rm(rm)
        np.testing.assert_allclose(np.asarray(c.potential[offset:offset + single.num_states]),
                                   np.asarray(single.potential[:-1]))
        offset += single.num_states


def test_too_many_props():
    props = tuple(f"p{i:02d}" for i in range(17))
    rms = [R.parse_native(f"props {' '.join(props[i::2])}\nstates s\ninitial s\n"
                          "unmatched stay\n") for i in range(2)]
    with pytest.raises(UserError, match="17 propositions.*at most 16"):
        R.compile_rm(rms)


# -- property tests: compiled tables == direct evaluation --------------------------------

def _evaluate(tree, true: set[str]) -> bool:
    """The test's own evaluator of the tuple trees drawn below."""
    op = tree[0]
    if op == "atom":
        return tree[1] in true
    if op == "const":
        return tree[1]
    if op == "not":
        return not _evaluate(tree[1], true)
    if op == "and":
        return all(_evaluate(t, true) for t in tree[1:])
    return any(_evaluate(t, true) for t in tree[1:])


def _native_text(tree) -> str:
    op = tree[0]
    if op == "atom":
        return tree[1]
    if op == "const":
        return "true" if tree[1] else "false"
    if op == "not":
        return f"!({_native_text(tree[1])})"
    joiner = " & " if op == "and" else " | "
    return "(" + joiner.join(_native_text(t) for t in tree[1:]) + ")"


leaves = st.one_of(st.tuples(st.just("atom"), st.sampled_from(PROPS)),
                   st.tuples(st.just("const"), st.booleans()))
trees = st.recursive(
    leaves,
    lambda kids: st.one_of(st.tuples(st.just("not"), kids),
                           st.tuples(st.sampled_from(["and", "or"]), kids, kids),
                           st.tuples(st.sampled_from(["and", "or"]), kids, kids, kids)),
    max_leaves=8)

literal = st.tuples(st.booleans(), st.sampled_from(PROPS + ("True", "False")))
dnfs = st.lists(st.lists(literal, min_size=1, max_size=3), min_size=1, max_size=3)


def _dnf_text(dnf) -> str:
    return "|".join("&".join(("!" if neg else "") + atom for neg, atom in conj) for conj in dnf)


def _dnf_holds(dnf, true: set[str]) -> bool:
    def lit(neg, atom):
        v = {"True": True, "False": False}.get(atom, atom in true)
        return v != neg
    return any(all(lit(*x) for x in conj) for conj in dnf)


def _all_labels(props):
    return [set(c) for r in range(len(props) + 1) for c in itertools.combinations(props, r)]


@settings(max_examples=60, deadline=None)
@given(trees, st.floats(-10, 10, allow_nan=False, width=32))
def test_native_formula_table_equals_direct_evaluation(tree, reward):
    text = (f"props {' '.join(PROPS)}\nstates s\ninitial s\nterminal t\nunmatched stay\n"
            f"s -> t : {_native_text(tree)} reward {reward!r}\n")
    rm = R.parse_native(text)
    tables = R.compile_tables(rm)
    for true in _all_labels(PROPS):
        label = R.label_mask(true, tables.props)
        holds = _evaluate(tree, true)
        assert rm.transition("s", true).target == ("t" if holds else "s")
        assert tables.next_state[0, label] == (1 if holds else 0)
        assert tables.reward_const[0, label] == (np.float32(reward) if holds else 0.0)
        assert not tables.falls_off[0, label]


@settings(max_examples=60, deadline=None)
@given(st.lists(dnfs, min_size=1, max_size=3, unique_by=_dnf_text))
def test_original_first_match_table_equals_direct_evaluation(formulas):
    # Edges 0 -> k+1 (k-th formula, reward k+1), all to distinct targets, tried in order.
    lines = ["0", "[]"] + [f"(0,{k + 1},'{_dnf_text(f)}',ConstantRewardFunction({k + 1}))"
                           for k, f in enumerate(formulas)]
    rm = R.parse_original("\n".join(lines), "gen.txt")
    tables = R.compile_tables(rm)
    U = len(rm.states)
    for true in _all_labels(tables.props):
        label = R.label_mask(true, tables.props)
        first = next((k for k, f in enumerate(formulas) if _dnf_holds(f, true)), None)
        if first is None:
            assert tables.falls_off[0, label] and tables.next_state[0, label] == U
            assert tables.reward_const[0, label] == 0.0
        else:
            assert rm.states[tables.next_state[0, label]] == first + 1
            assert tables.reward_const[0, label] == first + 1


# -- stepping with JAX ------------------------------------------------------------------

@pytest.mark.parametrize("name", ["office_t3", "cheetah_t1"])
def test_step_all_equals_step_for_every_state(name):
    c = R.compile_rm(R.builtin(name))
    features = jnp.arange(1, len(c.feature_names) + 1, dtype=jnp.float32) * -0.25
    labels = jnp.arange(c.num_labels)

    @jax.jit
    def both(rm, labels, features):
        per_state = jax.vmap(lambda lab: jax.vmap(
            lambda u: rm.step(u, lab, features))(jnp.arange(rm.num_states)))(labels)
        return per_state, jax.vmap(lambda lab: rm.step_all(lab, features))(labels)

    per_state, all_states = both(c, labels, features)
    for a, b in zip(per_state, all_states):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # And both agree with the numpy tables.
    tables = R.compile_tables(R.builtin(name))
    np.testing.assert_array_equal(np.asarray(all_states.next_state),
                                  tables.next_state[:-1].T)
    expected_reward = tables.reward_const + tables.reward_weights @ np.asarray(features)
    np.testing.assert_allclose(np.asarray(all_states.reward), expected_reward[:-1].T,
                               rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(all_states.done),
                                  tables.next_state[:-1].T == c.num_states)


def test_label_mask_helpers():
    assert R.label_mask(set(), PROPS) == 0 and R.label_mask({"a", "c"}, PROPS) == 0b101
    assert R.label_props(0b110, PROPS) == ("b", "c")
    with pytest.raises(ValueError):
        R.label_mask({"z"}, PROPS)
    assert Prop("a") == R.Prop("a")
