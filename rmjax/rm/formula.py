"""Propositional formulas over named propositions: the guards of RM edges.

A formula is a small immutable tree (:class:`Prop`, :class:`Const`, :class:`Not`,
:class:`And`, :class:`Or`). It can be evaluated on one label (a set of true propositions)
or, vectorised with numpy, on every label bitmask at once (:func:`truth_table`), which is
how the compiler fills the dense ``[U, 2^P]`` tables.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Prop:
    name: str


@dataclass(frozen=True)
class Const:
    value: bool


@dataclass(frozen=True)
class Not:
    arg: Formula


@dataclass(frozen=True)
class And:
    args: tuple[Formula, ...]


@dataclass(frozen=True)
class Or:
    args: tuple[Formula, ...]


Formula = Prop | Const | Not | And | Or

TRUE = Const(True)
FALSE = Const(False)


def evaluate(formula: Formula, true_props: Collection[str]) -> bool:
    """Whether ``formula`` holds when exactly ``true_props`` are true."""
    match formula:
        case Prop(name):
            return name in true_props
        case Const(value):
            return value
        case Not(arg):
            return not evaluate(arg, true_props)
        case And(args):
            return all(evaluate(a, true_props) for a in args)
        case Or(args):
            return any(evaluate(a, true_props) for a in args)
    raise TypeError(f"not a formula: {formula!r}")


def truth_table(formula: Formula, prop_bit: Mapping[str, int], labels: np.ndarray) -> np.ndarray:
    """bool array, ``formula`` evaluated on each int bitmask in ``labels``.

    ``prop_bit[name]`` is the bit of proposition ``name`` in a label; every atom of the
    formula must have one.
    """
    match formula:
        case Prop(name):
            return ((labels >> prop_bit[name]) & 1).astype(bool)
        case Const(value):
            return np.full(labels.shape, value, dtype=bool)
        case Not(arg):
            return ~truth_table(arg, prop_bit, labels)
        case And(args):
            out = np.ones(labels.shape, dtype=bool)
            for a in args:
                out &= truth_table(a, prop_bit, labels)
            return out
        case Or(args):
            out = np.zeros(labels.shape, dtype=bool)
            for a in args:
                out |= truth_table(a, prop_bit, labels)
            return out
    raise TypeError(f"not a formula: {formula!r}")


def atoms(formula: Formula) -> frozenset[str]:
    """The propositions the formula mentions."""
    match formula:
        case Prop(name):
            return frozenset((name,))
        case Const():
            return frozenset()
        case Not(arg):
            return atoms(arg)
        case And(args) | Or(args):
            return frozenset().union(*(atoms(a) for a in args))
    raise TypeError(f"not a formula: {formula!r}")


def to_text(formula: Formula) -> str:
    """Native-format text (``&``, ``|``, ``!``, parentheses, ``true``/``false``)."""

    def go(f: Formula, parent: int) -> str:
        # Precedence: Or 1 < And 2 < Not/atoms 3; parenthesise a looser child.
        match f:
            case Prop(name):
                return name
            case Const(value):
                return "true" if value else "false"
            case Not(arg):
                return "!" + go(arg, 3)
            case And(args):
                text = " & ".join(go(a, 2) for a in args)
                return f"({text})" if parent > 2 else text
            case Or(args):
                text = " | ".join(go(a, 1) for a in args)
                return f"({text})" if parent > 1 else text
        raise TypeError(f"not a formula: {formula!r}")

    return go(formula, 0)


def simplify(formula: Formula) -> Formula:
    """An equivalent formula in minimal disjunctive normal form (sympy's ``simplify_logic``,
    a Quine-McCluskey minimiser, over the formula's own atoms)."""
    import sympy
    from sympy.logic import boolalg

    symbols = {name: sympy.Symbol(name) for name in sorted(atoms(formula))}

    def to_sympy(f: Formula):
        match f:
            case Prop(name):
                return symbols[name]
            case Const(value):
                return sympy.true if value else sympy.false
            case Not(arg):
                return sympy.Not(to_sympy(arg))
            case And(args):
                return sympy.And(*(to_sympy(a) for a in args))
            case Or(args):
                return sympy.Or(*(to_sympy(a) for a in args))
        raise TypeError(f"not a formula: {f!r}")

    def back(e) -> Formula:
        if e is sympy.true or e is boolalg.true:
            return Const(True)
        if e is sympy.false or e is boolalg.false:
            return Const(False)
        if isinstance(e, sympy.Symbol):
            return Prop(e.name)
        if isinstance(e, sympy.Not):
            return Not(back(e.args[0]))
        ordered = sorted(e.args, key=sympy.default_sort_key)
        if isinstance(e, sympy.And):
            return And(tuple(back(a) for a in ordered))
        if isinstance(e, sympy.Or):
            return Or(tuple(back(a) for a in ordered))
        raise TypeError(f"unexpected sympy expression {e!r}")

    return back(boolalg.simplify_logic(to_sympy(formula), form="dnf", force=True))
