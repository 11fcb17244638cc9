"""The plain, host-side description of a reward machine (what the parsers produce).

A :class:`RewardMachine` keeps states as written (ints for the original format, names for
the native one) and edges in file order. :meth:`RewardMachine.transition` is the reference
semantics: the compiler's tables and the CLI's transition table agree with it.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

from rmjax.rm.formula import Formula, evaluate

StateId = int | str

# What a label that matches no edge out of a state does.
#   "fall-off": the episode ends (the RM goes to its terminal) with reward 0;
#   "stay":     the RM stays where it is with reward 0;
#   "error":    not allowed; the native parser rejects RMs whose guards leave labels uncovered.
Unmatched = Literal["fall-off", "stay", "error"]

# Names the original format's reward functions stand for (docs/architecture.md).
ORIGINAL_REWARD_FUNCTIONS = {
    "RewardControl": {"control": 1.0},
    "RewardForward": {"forward": 1.0, "control": 1.0},
    "RewardBackwards": {"forward": -1.0, "control": 1.0},
}


def _format_number(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else repr(float(x))


@dataclass(frozen=True)
class RewardTerm:
    """``constant + sum(weights[f] * feature f)``; features are supplied by the environment.

    ``function`` is the original format's reward function name (``"RewardControl"``, ...)
    when the term came from one; it is only used for display.
    """

    constant: float = 0.0
    weights: Mapping[str, float] = field(default_factory=dict)
    function: str | None = None

    def __post_init__(self) -> None:
        # Normalise: float constant, features sorted, zero weights dropped.
        object.__setattr__(self, "constant", float(self.constant))
        clean = {k: float(v) for k, v in sorted(self.weights.items()) if float(v) != 0.0}
        object.__setattr__(self, "weights", clean)

    def __eq__(self, other: object) -> bool:  # the display name does not change the reward
        if not isinstance(other, RewardTerm):
            return NotImplemented
        return self.constant == other.constant and dict(self.weights) == dict(other.weights)

    def __hash__(self) -> int:
        return hash((self.constant, tuple(self.weights.items())))

    def feature_text(self) -> str | None:
        """The environment-dependent part, readable (``"2*forward + control"``), or None."""
        if self.function is not None:
            return self.function
        if not self.weights:
            return None
        parts: list[str] = []
        for name, w in self.weights.items():
            mag = abs(w)
            term = name if mag == 1.0 else f"{_format_number(mag)}*{name}"
            if not parts:
                parts.append(term if w > 0 else f"-{term}")
            else:
                parts.append(("+ " if w > 0 else "- ") + term)
        return " ".join(parts)

    def to_text(self) -> str:
        """Native-format reward expression (``"2*forward + control - 0.5"``)."""
        weights_text = None
        if self.weights:
            weights_text = RewardTerm(0.0, self.weights).feature_text()
        if weights_text is None:
            return _format_number(self.constant)
        if self.constant == 0.0:
            return weights_text
        sign = "+" if self.constant > 0 else "-"
        return f"{weights_text} {sign} {_format_number(abs(self.constant))}"


@dataclass(frozen=True)
class Edge:
    """``source -> target`` taken when ``formula`` holds, paying ``reward``."""

    source: StateId
    target: StateId
    formula: Formula
    reward: RewardTerm
    formula_text: str  # as written in the file (or generated)
    line: int | None = None  # where the edge is written, for messages


class Transition(NamedTuple):
    """What one label does in one state: ``target`` is None on a fall-off."""

    target: StateId | None
    reward: RewardTerm
    edge: Edge | None  # the edge taken (None on a fall-off or an implicit "stay")

    @property
    def fell_off(self) -> bool:
        return self.target is None


@dataclass(frozen=True)
class RewardMachine:
    """A reward machine as written.

    - ``states``: the non-terminal states, in index order (ints sorted numerically for the
      original format; the ``states`` declaration's order for the native one).
    - ``terminal``: the terminal states (all behave as one absorbing state).
    - ``props``: the propositions, sorted (bit ``i`` of a compiled label is ``props[i]``).
    - ``edges``: in file order. With ``matching == "first"`` (original format) the first edge
      whose formula holds wins; with ``"unique"`` (native) the guards of one state never
      disagree, so order is irrelevant.
    """

    name: str
    states: tuple[StateId, ...]
    initial: StateId
    terminal: tuple[StateId, ...]
    props: tuple[str, ...]
    edges: tuple[Edge, ...]
    unmatched: Unmatched = "fall-off"
    matching: Literal["first", "unique"] = "first"
    source_format: Literal["original", "native", "generated"] = "generated"
    path: str | None = None

    @property
    def feature_names(self) -> tuple[str, ...]:
        """Sorted names of every environment-dependent reward feature the RM uses."""
        return tuple(sorted({f for e in self.edges for f in e.reward.weights}))

    def edges_from(self, u: StateId) -> tuple[Edge, ...]:
        return tuple(e for e in self.edges if e.source == u)

    def is_terminal(self, u: StateId) -> bool:
        return u in self.terminal

    def transition(self, u: StateId, true_props: Collection[str]) -> Transition:
        """Reference semantics: where non-terminal ``u`` goes on a label, and what it pays."""
        if u not in self.states:
            raise KeyError(f"{u!r} is not a non-terminal state of {self.name}")
        for e in self.edges_from(u):
            if evaluate(e.formula, true_props):
                return Transition(e.target, e.reward, e)
        if self.unmatched == "stay":
            return Transition(u, RewardTerm(), None)
        return Transition(None, RewardTerm(), None)
