"""Checks of a parsed reward machine beyond what the parsers reject (``rmjax rm check``).

:func:`lint` returns the warnings of an RM that parses but probably does not mean what its
author wanted:

- a state (non-terminal or terminal) that cannot be reached from the initial state;
- a non-terminal state with no outgoing edge (every label falls off, ending the episode with
  reward 0, or stays there forever, as ``unmatched`` says);
- a declared proposition that no guard mentions;
- an edge that is never taken: its guard holds on no label, or (original format, first
  match wins) the earlier edges out of its state take every label it matches;
- no edge reachable from the initial state pays anything (the RM's reward is always 0).

Reachability follows the edges each label actually takes (the compiler's semantics:
first match in file order; a native file's guards never disagree).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rmjax.rm.formula import atoms, truth_table
from rmjax.rm.machine import Edge, RewardMachine, StateId


@dataclass(frozen=True)
class LintResult:
    num_states: int  # non-terminal
    num_terminal: int
    num_props: int
    num_edges: int
    num_labels: int  # 2 ** num_props
    warnings: tuple[str, ...]


def _state(u: StateId) -> str:
    return f"'{u}'"


def _edge_where(e: Edge) -> str:
    where = f"line {e.line}" if e.line is not None else "edge"
    return f"{where} ({e.source} -> {e.target} : {e.formula_text})"


def taken_labels(rm: RewardMachine) -> dict[int, np.ndarray]:
    """For every edge (by position in ``rm.edges``): the labels (bitmasks over ``rm.props``)
    on which it is the edge taken."""
    bit = {p: i for i, p in enumerate(rm.props)}
    labels = np.arange(2 ** len(rm.props), dtype=np.int64)
    out: dict[int, np.ndarray] = {}
    position = {id(e): i for i, e in enumerate(rm.edges)}
    for u in rm.states:
        unassigned = np.ones(labels.shape, dtype=bool)
        for e in rm.edges_from(u):
            taken = truth_table(e.formula, bit, labels) & unassigned
            unassigned &= ~taken
            out[position[id(e)]] = taken
    return out


def lint(rm: RewardMachine) -> LintResult:
    """Sizes and warnings of ``rm``; see the module docstring."""
    warnings: list[str] = []
    taken = taken_labels(rm)

    # Edges never taken.
    bit = {p: i for i, p in enumerate(rm.props)}
    labels = np.arange(2 ** len(rm.props), dtype=np.int64)
    for i, e in enumerate(rm.edges):
        if taken[i].any():
            continue
        if not truth_table(e.formula, bit, labels).any():
            warnings.append(f"{_edge_where(e)} is never taken: its guard holds on no label")
        else:
            warnings.append(f"{_edge_where(e)} is never taken: the edges before it out of "
                            f"{_state(e.source)} take every label it matches (first match "
                            "wins)")

    # Reachability over the edges actually taken (a "stay" keeps the state).
    succ: dict[StateId, set[StateId]] = {u: set() for u in rm.states}
    for i, e in enumerate(rm.edges):
        if taken[i].any():
            succ[e.source].add(e.target)
    seen = {rm.initial}
    frontier = [rm.initial]
    while frontier:
        u = frontier.pop()
        for v in succ.get(u, ()):
            if v not in seen:
                seen.add(v)
                frontier.append(v)
    for u in rm.states:
        if u not in seen:
            warnings.append(f"state {_state(u)} is unreachable from the initial state "
                            f"{_state(rm.initial)}")
    for u in rm.terminal:
        if u not in seen:
            warnings.append(f"terminal state {_state(u)} is unreachable from the initial state "
                            f"{_state(rm.initial)}")

    # Dead ends.
    for u in rm.states:
        if not rm.edges_from(u):
            what = ("the RM stays there forever with reward 0" if rm.unmatched == "stay" else
                    "every label falls off, ending the episode with reward 0")
            warnings.append(f"state {_state(u)} has no outgoing edge and is not terminal: "
                            f"{what}")

    # Unused propositions.
    used = set().union(*(atoms(e.formula) for e in rm.edges)) if rm.edges else set()
    for p in rm.props:
        if p not in used:
            warnings.append(f"proposition '{p}' is declared but no guard uses it")

    # Nothing ever paid.
    paying = [e for i, e in enumerate(rm.edges) if taken[i].any() and e.source in seen
              and (e.reward.constant != 0 or e.reward.weights)]
    if rm.edges and not paying:
        warnings.append("no edge reachable from the initial state pays a reward: the RM's "
                        "reward is always 0")

    return LintResult(num_states=len(rm.states), num_terminal=len(rm.terminal),
                      num_props=len(rm.props), num_edges=len(rm.edges),
                      num_labels=2 ** len(rm.props), warnings=tuple(warnings))
