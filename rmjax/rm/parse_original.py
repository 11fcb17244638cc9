"""Reader of the original code's text format (SPEC 1.1), with a lark grammar (never eval).

```
0 # initial state
[2] # terminal states
(0, 1, 'f&!n', ConstantRewardFunction(0))
(1, 2, 'g&!n', ConstantRewardFunction(1))
```
States are implicit (every int mentioned is one); edges out of a state are tried in file
order; a label no edge matches falls off the RM (episode ends, reward 0).
"""

from __future__ import annotations

import functools
import pathlib

import lark

from rmjax.errors import UserError
from rmjax.rm._syntax import raise_syntax_error
from rmjax.rm.formula import FALSE, TRUE, And, Formula, Not, Or, Prop, atoms
from rmjax.rm.machine import ORIGINAL_REWARD_FUNCTIONS, Edge, RewardMachine, RewardTerm

_FILE_GRAMMAR = r"""
start: (_line? _NL)*
_line: initial | terminals | edge
initial: WORD
terminals: "[" [WORD ("," WORD)* ","?] "]"
edge: LPAR WORD "," WORD "," FORMULA "," WORD "(" [WORD] ")" ")"
LPAR: "("
WORD: /[A-Za-z0-9_.+\-]+/
FORMULA: /'[^'\n]*'/ | /"[^"\n]*"/
COMMENT: /#[^\n]*/
_NL: /\n/
%ignore /[ \t\f\r]+/
%ignore COMMENT
"""

# DNF without parentheses: `|` of `&` of literals; a literal is an atom, maybe negated.
_FORMULA_GRAMMAR = r"""
start: conj ("|" conj)*
conj: lit ("&" lit)*
lit: NEG? ATOM
NEG: "!"
ATOM: /[A-Za-z0-9_]+/
%ignore /[ \t]+/
"""

_REWARD_FUNCTIONS_TEXT = ("ConstantRewardFunction(c), RewardControl(), RewardForward(), "
                          "RewardBackwards()")

_FILE_NAMES = {
    "WORD": "a state (an integer)",
    "FORMULA": "a quoted formula (e.g. 'a&!b')",
    "LPAR": "'('",
    "LSQB": "a terminal state list (e.g. [2] or [])",
    "_NL": "end of line",
}
_FILE_SPECIAL = {
    frozenset({"WORD", "LSQB", "LPAR", "_NL"}):
        "a line: the initial state, the terminal state list or an edge "
        "(u1, u2, 'formula', RewardFunction(...))",
}
_FORMULA_NAMES = {"ATOM": "a proposition (one lower-case letter), True or False",
                  "NEG": "'!'", "$END": "end of formula"}


@functools.cache
def _file_parser() -> lark.Lark:
    return lark.Lark(_FILE_GRAMMAR, parser="lalr", maybe_placeholders=True)


@functools.cache
def _formula_parser() -> lark.Lark:
    return lark.Lark(_FORMULA_GRAMMAR, parser="lalr")


def parse_formula(text: str, *, path: str = "<formula>", line: int = 1,
                  column: int = 1) -> Formula:
    """Parse an original-format DNF formula; ``line``/``column`` place it in its file."""
    if "(" in text or ")" in text:
        col = min(i for i in (text.find("("), text.find(")")) if i >= 0)
        raise UserError("parentheses are not allowed in the original format's formulas "
                        "(write the formula in DNF: 'a&!b|c')", path=path, line=line,
                        column=column + col)
    try:
        tree = _formula_parser().parse(text)
    except lark.exceptions.UnexpectedInput as exc:
        special = {frozenset({"ATOM", "NEG"}): "a formula (e.g. 'a&!b')"}
        raise_syntax_error(exc, text, _formula_parser(), _FORMULA_NAMES, path,
                           line_offset=line - 1, column_offset=column - 1, special=special,
                           end="end of formula")

    def literal(node: lark.Tree) -> Formula:
        neg, atom = (None, node.children[0]) if len(node.children) == 1 else node.children
        name = str(atom)
        if name == "True":
            f: Formula = TRUE
        elif name == "False":
            f = FALSE
        elif len(name) == 1 and "a" <= name <= "z":
            f = Prop(name)
        else:
            raise UserError(f"expected a proposition (one lower-case letter), True or False, "
                            f"got {name!r}", path=path, line=line,
                            column=column + atom.column - 1)
        return Not(f) if neg is not None else f

    def conj(node: lark.Tree) -> Formula:
        lits = [literal(c) for c in node.children]
        return lits[0] if len(lits) == 1 else And(tuple(lits))

    disjuncts = [conj(c) for c in tree.children]
    return disjuncts[0] if len(disjuncts) == 1 else Or(tuple(disjuncts))


def _int_state(tok: lark.Token, path: str) -> int:
    try:
        return int(str(tok))
    except ValueError:
        raise UserError(f"expected a state (an integer), got {str(tok)!r}", path=path,
                        line=tok.line, column=tok.column) from None


def _reward(fn: lark.Token, arg: lark.Token | None, path: str) -> RewardTerm:
    name = str(fn)
    if name == "ConstantRewardFunction":
        if arg is None:
            raise UserError("ConstantRewardFunction needs a number, e.g. "
                            "ConstantRewardFunction(1)", path=path, line=fn.line,
                            column=fn.column + len(name) + 1)
        try:
            value = float(str(arg))
        except ValueError:
            raise UserError(f"expected a number, got {str(arg)!r}", path=path, line=arg.line,
                            column=arg.column) from None
        return RewardTerm(value)
    if name in ORIGINAL_REWARD_FUNCTIONS:
        if arg is not None:
            raise UserError(f"{name}() takes no argument, got {str(arg)!r}", path=path,
                            line=arg.line, column=arg.column)
        return RewardTerm(0.0, ORIGINAL_REWARD_FUNCTIONS[name], function=name)
    raise UserError(f"expected a reward function ({_REWARD_FUNCTIONS_TEXT}), got {name!r}",
                    path=path, line=fn.line, column=fn.column)


def parse_original(text: str, path: str = "<string>", *, name: str | None = None) -> RewardMachine:
    """Parse the original text format; errors are one-line UserErrors ``path:line:col: ...``."""
    if not text.endswith("\n"):
        text += "\n"  # the last line need not end with a newline
    try:
        tree = _file_parser().parse(text)
    except lark.exceptions.UnexpectedInput as exc:
        raise_syntax_error(exc, text, _file_parser(), _FILE_NAMES, path, special=_FILE_SPECIAL)

    statements = list(tree.children)
    if not statements:
        raise UserError("empty file: expected the initial state (an integer) on the first line",
                        path=path)
    first = statements[0]
    if first.data != "initial":
        tok = first.children[0] if first.children else None
        raise UserError("expected the initial state (an integer) on the first line", path=path,
                        line=getattr(tok, "line", 1), column=1)
    initial_tok = first.children[0]
    initial = _int_state(initial_tok, path)
    if len(statements) < 2 or statements[1].data != "terminals":
        at = statements[1].children[0] if len(statements) > 1 else initial_tok
        raise UserError("expected the terminal state list (e.g. [2] or []) on the line after "
                        "the initial state", path=path, line=at.line,
                        column=at.column if len(statements) > 1 else 1)
    terminal = [_int_state(t, path) for t in statements[1].children if t is not None]
    if initial in terminal:
        raise UserError(f"the initial state {initial} is terminal", path=path,
                        line=initial_tok.line, column=initial_tok.column)

    edges: list[Edge] = []
    seen_pairs: dict[tuple[int, int], int] = {}
    seen_formulas: dict[tuple[int, str], int] = {}
    for st in statements[2:]:
        if st.data != "edge":
            tok = st.children[0] if st.children else None
            kind = "initial state" if st.data == "initial" else "terminal list"
            raise UserError(f"expected an edge (u1, u2, 'formula', RewardFunction(...)), got a "
                            f"second {kind}", path=path, line=getattr(tok, "line", None),
                            column=getattr(tok, "column", None))
        lpar, u1_tok, u2_tok, f_tok, fn_tok, arg_tok = st.children
        u1, u2 = _int_state(u1_tok, path), _int_state(u2_tok, path)
        formula_text = str(f_tok)[1:-1]
        formula = parse_formula(formula_text, path=path, line=f_tok.line,
                                column=f_tok.column + 1)
        reward = _reward(fn_tok, arg_tok, path)
        line = lpar.line
        if u1 in terminal:
            raise UserError(f"edge out of terminal state {u1} (terminal states have no edges)",
                            path=path, line=line, column=u1_tok.column)
        if (u1, u2) in seen_pairs:
            raise UserError(f"duplicate edge {u1} -> {u2} (first on line {seen_pairs[u1, u2]}): "
                            "the original format allows one formula per pair of states",
                            path=path, line=line, column=lpar.column)
        key = (u1, formula_text.replace(" ", ""))
        if key in seen_formulas:
            raise UserError(f"duplicate formula {formula_text!r} out of state {u1} (first on "
                            f"line {seen_formulas[key]})", path=path, line=line,
                            column=f_tok.column)
        seen_pairs[u1, u2] = seen_formulas[key] = line
        edges.append(Edge(u1, u2, formula, reward, formula_text, line))

    mentioned = {initial} | {e.source for e in edges} | {e.target for e in edges}
    states = tuple(sorted(mentioned - set(terminal)))
    props = tuple(sorted({a for e in edges for a in atoms(e.formula)}))
    return RewardMachine(
        name=name or pathlib.Path(path).stem,
        states=states,
        initial=initial,
        terminal=tuple(sorted(set(terminal))),
        props=props,
        edges=tuple(edges),
        unmatched="fall-off",
        matching="first",
        source_format="original",
        path=path,
    )

