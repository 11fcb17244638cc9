"""Reader of rmjax's native RM format (``.rm``, documented in docs/rm_format.md).

```
rm office_coffee
props f g n
states get_coffee deliver
initial get_coffee
terminal done
get_coffee -> deliver    : f & !n          reward 0
get_coffee -> get_coffee : !f & !n
deliver    -> done       : g & !n          reward 1
deliver    -> deliver    : !g & !n
unmatched fall-off       # labels with n end the episode with reward 0
```
Guards out of one state must agree wherever they overlap (edge order is irrelevant) and,
unless an ``unmatched`` directive says otherwise, cover every label.
"""

from __future__ import annotations

import functools
import pathlib

import lark
import numpy as np

from rmjax.errors import UserError
from rmjax.rm._syntax import raise_syntax_error
from rmjax.rm.compiled import MAX_PROPS
from rmjax.rm.formula import FALSE, TRUE, And, Formula, Not, Or, Prop, truth_table
from rmjax.rm.machine import Edge, RewardMachine, RewardTerm

_GRAMMAR = r"""
start: (_stmt? _NL)*
_stmt: rm_decl | props_decl | states_decl | initial_decl | terminal_decl | unmatched_decl | edge
rm_decl: RM NAME
props_decl: PROPS NAME*
states_decl: STATES NAME+
initial_decl: INITIAL NAME
terminal_decl: TERMINAL NAME*
unmatched_decl: UNMATCHED MODE
edge: NAME ARROW NAME COLON or_ reward?
reward: REWARD first_term (ADDOP term)*
first_term: ADDOP? term
term: NUMBER -> const
    | NUMBER STAR NAME -> scaled
    | NAME -> feature

?or_: and_ (OR and_)*
?and_: not_ (AND not_)*
?not_: NOT not_ -> neg
     | atom
?atom: NAME -> prop
     | TRUE -> true
     | FALSE -> false
     | LPAR or_ ")" -> group

RM: "rm"
PROPS: "props"
STATES: "states"
INITIAL: "initial"
TERMINAL: "terminal"
UNMATCHED: "unmatched"
REWARD: "reward"
MODE.-1: /[A-Za-z][A-Za-z_\-]*/
ARROW: "->"
COLON: ":"
STAR: "*"
LPAR: "("
ADDOP: "+" | "-"
OR.2: /\||or\b/
AND.2: /&|and\b/
NOT.2: /!|not\b/
TRUE.2: /(true|True)\b/
FALSE.2: /(false|False)\b/
NAME: /[A-Za-z_][A-Za-z0-9_]*/
NUMBER: /(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?/
COMMENT: /#[^\n]*/
_NL: /\n/
%ignore /[ \t\f\r]+/
%ignore COMMENT
"""

RESERVED = frozenset({"rm", "props", "states", "initial", "terminal", "unmatched", "reward",
                      "and", "or", "not", "true", "false", "True", "False"})
UNMATCHED_MODES = ("error", "stay", "fall-off")

_STATEMENT_START = frozenset({"RM", "PROPS", "STATES", "INITIAL", "TERMINAL", "UNMATCHED",
                              "NAME", "_NL"})
_NAMES = {
    "NAME": "a name",
    "NUMBER": "a number",
    "MODE": "one of " + ", ".join(UNMATCHED_MODES),
    "_NL": "end of line",
    "REWARD": "'reward'",
    "OR": "'|'",
    "AND": "'&'",
    "NOT": "'!'",
    "ADDOP": "'+' or '-'",
    "TRUE": "true",
    "FALSE": "false",
}
_SPECIAL = {
    _STATEMENT_START: "a statement (rm, props, states, initial, terminal, unmatched, "
                      "or an edge 'source -> target : guard reward r')",
    frozenset({"NAME", "TRUE", "FALSE", "NOT", "LPAR"}): "a guard formula (e.g. a & !b)",
    frozenset({"ADDOP", "NAME", "NUMBER"}):
        "a reward expression (e.g. 1, control or 2*forward + control - 0.5)",
    frozenset({"ARROW"}): "'->' (edges read 'source -> target : guard reward r'; the "
                          "directives are rm, props, states, initial, terminal, unmatched)",
}


@functools.cache
def _parser() -> lark.Lark:
    return lark.Lark(_GRAMMAR, parser="lalr", maybe_placeholders=False)


def _label_text(props: tuple[str, ...], label: int) -> str:
    true = [p for i, p in enumerate(props) if label >> i & 1]
    return "{" + ", ".join(true) + "}"


class _Builder:
    """Turns the parse tree into a RewardMachine, checking names and guards."""

    def __init__(self, text: str, path: str, name: str | None):
        self.text, self.path, self.name = text, path, name
        self.decl_lines: dict[str, int] = {}

    def error(self, message: str, tok: lark.Token | None) -> UserError:
        return UserError(message, path=self.path, line=getattr(tok, "line", None),
                         column=getattr(tok, "column", None))

    def declare(self, kind: str, tok: lark.Token) -> None:
        if kind in self.decl_lines:
            raise self.error(f"second '{kind}' declaration (first on line "
                             f"{self.decl_lines[kind]})", tok)
        self.decl_lines[kind] = tok.line

    def names(self, toks: list[lark.Token], what: str) -> list[lark.Token]:
        seen: set[str] = set()
        for t in toks:
            if str(t) in RESERVED:
                raise self.error(f"{str(t)!r} is a reserved word and cannot name a {what}", t)
            if str(t) in seen:
                raise self.error(f"{what} {str(t)!r} is listed twice", t)
            seen.add(str(t))
        return toks

    # -- formulas and rewards -----------------------------------------------------------
    def formula(self, node: lark.Tree | lark.Token, atoms: list[lark.Token]) -> Formula:
        kids = [c for c in node.children if not (isinstance(c, lark.Token)
                                                  and c.type in ("OR", "AND", "NOT", "LPAR"))]
        match node.data:
            case "prop":
                atoms.append(kids[0])
                return Prop(str(kids[0]))
            case "true":
                return TRUE
            case "false":
                return FALSE
            case "neg":
                return Not(self.formula(kids[0], atoms))
            case "group":
                return self.formula(kids[0], atoms)
            case "and_":
                return And(tuple(self.formula(k, atoms) for k in kids))
            case "or_":
                return Or(tuple(self.formula(k, atoms) for k in kids))
        raise AssertionError(node.data)

    def reward(self, node: lark.Tree | None) -> RewardTerm:
        if node is None:
            return RewardTerm()
        constant, weights = 0.0, {}
        sign = 1.0
        for child in node.children[1:]:
            if isinstance(child, lark.Token):  # ADDOP between terms
                sign = -1.0 if str(child) == "-" else 1.0
                continue
            term = child
            if child.data == "first_term":
                if len(child.children) == 2:
                    sign = -1.0 if str(child.children[0]) == "-" else 1.0
                term = child.children[-1]
            match term.data:
                case "const":
                    constant += sign * float(term.children[0])
                case "scaled":
                    coef, _, feat = term.children
                    weights[str(feat)] = weights.get(str(feat), 0.0) + sign * float(coef)
                case "feature":
                    feat = term.children[0]
                    if str(feat) in RESERVED:
                        raise self.error(f"{str(feat)!r} is a reserved word, not a feature", feat)
                    weights[str(feat)] = weights.get(str(feat), 0.0) + sign
            sign = 1.0
        return RewardTerm(constant, weights)

    # -- the whole file -----------------------------------------------------------------
    def build(self, tree: lark.Tree) -> RewardMachine:
        rm_name = self.name
        props_toks: list[lark.Token] | None = None
        states_toks: list[lark.Token] | None = None
        initial_tok: lark.Token | None = None
        terminal_toks: list[lark.Token] = []
        unmatched = "error"
        edge_nodes: list[lark.Tree] = []
        for st in tree.children:
            kw, args = st.children[0], st.children[1:]
            match st.data:
                case "rm_decl":
                    self.declare("rm", kw)
                    rm_name = self.name or str(args[0])
                case "props_decl":
                    self.declare("props", kw)
                    props_toks = self.names(args, "proposition")
                case "states_decl":
                    self.declare("states", kw)
                    states_toks = self.names(args, "state")
                case "initial_decl":
                    self.declare("initial", kw)
                    initial_tok = args[0]
                case "terminal_decl":
                    self.declare("terminal", kw)
                    terminal_toks = self.names(args, "state")
                case "unmatched_decl":
                    self.declare("unmatched", kw)
                    if str(args[0]) not in UNMATCHED_MODES:
                        raise self.error(f"expected one of {', '.join(UNMATCHED_MODES)}, got "
                                         f"{str(args[0])!r}", args[0])
                    unmatched = str(args[0])
                case "edge":
                    edge_nodes.append(st)
        end = None  # a missing declaration has no line to point at: report the file
        if props_toks is None:
            raise self.error("missing 'props' declaration (e.g. 'props a b c', may be empty)",
                             end)
        if states_toks is None:
            raise self.error("missing 'states' declaration listing the non-terminal states",
                             end)
        if initial_tok is None:
            raise self.error("missing 'initial' declaration naming the start state", end)
        props = tuple(sorted(str(t) for t in props_toks))
        if len(props) > MAX_PROPS:
            raise self.error(f"too many propositions ({len(props)}; the limit is {MAX_PROPS}, "
                             "beyond it a dense table over all labels is not sensible)",
                             props_toks[MAX_PROPS])
        states = [str(t) for t in states_toks]
        terminal = [str(t) for t in terminal_toks]
        for t in terminal_toks:
            if str(t) in states:
                raise self.error(f"state {str(t)!r} is declared both non-terminal and terminal",
                                 t)
        known = f"states: {', '.join(states)}; terminal: {', '.join(terminal) or '(none)'}"
        initial = str(initial_tok)
        if initial in terminal:
            raise self.error(f"the initial state {initial!r} is terminal", initial_tok)
        if initial not in states:
            raise self.error(f"undefined state {initial!r} ({known})", initial_tok)

        edges: list[Edge] = []
        guard_toks: list[lark.Token] = []
        seen: dict[tuple[str, str, str], int] = {}
        for node in edge_nodes:
            src_tok, _, dst_tok, _, guard_node, *rest = node.children
            reward_node = rest[0] if rest else None
            guard_tok = self._first_token(guard_node)
            src, dst = str(src_tok), str(dst_tok)
            if src in terminal:
                raise self.error(f"edge out of terminal state {src!r} (terminal states have "
                                 "no edges)", src_tok)
            for tok in (src_tok, dst_tok):
                if str(tok) not in states and str(tok) not in terminal:
                    raise self.error(f"undefined state {str(tok)!r} ({known})", tok)
            atoms: list[lark.Token] = []
            formula = self.formula(guard_node, atoms)
            undefined = [a for a in atoms if str(a) not in props]
            if undefined:
                names = ", ".join(dict.fromkeys(repr(str(a)) for a in undefined))
                raise self.error(f"undefined proposition{'s' if len(undefined) > 1 else ''} "
                                 f"{names} (props: {', '.join(props) or '(none)'})",
                                 undefined[0])
            guard_text = self._source_between(guard_tok, reward_node)
            key = (src, dst, guard_text.replace(" ", ""))
            if key in seen:
                raise self.error(f"duplicate edge {src} -> {dst} : {guard_text} (first on line "
                                 f"{seen[key]})", src_tok)
            seen[key] = src_tok.line
            edges.append(Edge(src, dst, formula, self.reward(reward_node), guard_text,
                              src_tok.line))
            guard_toks.append(guard_tok)

        self._check_guards(props, states_toks, edges, guard_toks, unmatched)
        return RewardMachine(
            name=rm_name or pathlib.Path(self.path).stem,
            states=tuple(states),
            initial=initial,
            terminal=tuple(terminal),
            props=props,
            edges=tuple(edges),
            unmatched=unmatched,
            matching="unique",
            source_format="native",
            path=self.path,
        )

    @staticmethod
    def _first_token(node: lark.Tree | lark.Token) -> lark.Token:
        while isinstance(node, lark.Tree):
            node = node.children[0]
        return node

    def _source_between(self, start: lark.Token, reward_node: lark.Tree | None) -> str:
        """The guard's text as written: from its first token to 'reward' or the line end."""
        begin = start.start_pos
        if reward_node is not None:
            stop = reward_node.children[0].start_pos
        else:
            stop = self.text.index("\n", begin)
        text = self.text[begin:stop]
        return text.split("#", 1)[0].strip()

    def _check_guards(self, props: tuple[str, ...], states_toks: list[lark.Token],
                      edges: list[Edge], guard_toks: list[lark.Token], unmatched: str) -> None:
        labels = np.arange(2 ** len(props), dtype=np.int64)
        bit = {p: i for i, p in enumerate(props)}
        for state_tok in states_toks:
            u = str(state_tok)
            out = [(e, t, truth_table(e.formula, bit, labels))
                   for e, t in zip(edges, guard_toks) if e.source == u]
            for j, (e2, tok2, t2) in enumerate(out):
                for e1, _, t1 in out[:j]:
                    both = t1 & t2
                    if both.any() and (e1.target != e2.target or e1.reward != e2.reward):
                        lab = _label_text(props, int(np.argmax(both)))
                        what = "lead to different states" if e1.target != e2.target else \
                            "pay different rewards"
                        raise self.error(
                            f"guard overlaps the edge on line {e1.line} ({e1.source} -> "
                            f"{e1.target} : {e1.formula_text}) on label {lab} and the two "
                            f"{what}; guards out of one state must be disjoint", tok2)
            if unmatched == "error":
                covered = np.zeros(labels.shape, dtype=bool)
                for _, _, t in out:
                    covered |= t
                if not covered.all():
                    lab = _label_text(props, int(np.argmin(covered)))
                    raise self.error(
                        f"state {u!r} has no edge for label {lab}: cover every label, or add "
                        "'unmatched stay' (stay, reward 0) or 'unmatched fall-off' (end the "
                        "episode, reward 0)", state_tok)


def parse_native(text: str, path: str = "<string>", *, name: str | None = None) -> RewardMachine:
    """Parse the native format; errors are one-line UserErrors ``path:line:col: ...``."""
    if not text.endswith("\n"):
        text += "\n"
    try:
        tree = _parser().parse(text)
    except lark.exceptions.UnexpectedInput as exc:
        raise_syntax_error(exc, text, _parser(), _NAMES, path, special=_SPECIAL)
    return _Builder(text, path, name).build(tree)
