"""Loading RMs (files, the built-in ones), writing the native format, RM generators."""

from __future__ import annotations

import os
import pathlib
import re

from rmjax.errors import UserError
from rmjax.rm._syntax import read_text
from rmjax.rm.compile import label_props
from rmjax.rm.formula import And, Formula, Not, to_text
from rmjax.rm.formula import simplify as simplify_formula
from rmjax.rm.machine import RewardMachine, StateId
from rmjax.rm.parse_native import RESERVED, parse_native
from rmjax.rm.parse_original import parse_original

DATA_DIR = pathlib.Path(__file__).resolve().parent / "data"
_PARSERS = {".txt": parse_original, ".rm": parse_native}


def loads(text: str, fmt: str, path: str = "<string>") -> RewardMachine:
    """Parse RM text; ``fmt`` is ``"original"`` (SPEC 1.1) or ``"native"``."""
    if fmt == "original":
        return parse_original(text, path)
    if fmt == "native":
        return parse_native(text, path)
    raise ValueError(f"unknown RM format {fmt!r} (expected 'original' or 'native')")


def load(path: str | os.PathLike) -> RewardMachine:
    """Read an RM file: ``.txt`` is the original format, ``.rm`` the native one."""
    path_str = str(path)
    suffix = pathlib.Path(path_str).suffix
    parser = _PARSERS.get(suffix)
    if parser is None:
        raise UserError(f"unknown RM file extension {suffix or '(none)'!r}: expected .txt "
                        "(the original text format) or .rm (the native format)", path=path_str)
    return parser(read_text(path_str), path_str)


def builtin_names() -> list[str]:
    """Names accepted by :func:`builtin`: file stems, plus ``stem.rm`` where a stem has both."""
    stems: dict[str, list[str]] = {}
    for p in sorted(DATA_DIR.iterdir()):
        if p.suffix in _PARSERS:
            stems.setdefault(p.stem, []).append(p.suffix)
    names = sorted(stems)
    names += sorted(f"{s}.rm" for s, exts in stems.items() if len(exts) > 1)
    return sorted(names)


def builtin_path(name: str) -> pathlib.Path:
    """The file behind a built-in RM name (a stem prefers the original ``.txt``)."""
    candidates = [DATA_DIR / name] if pathlib.Path(name).suffix in _PARSERS else \
        [DATA_DIR / f"{name}.txt", DATA_DIR / f"{name}.rm"]
    for c in candidates:
        if c.is_file() and "/" not in name:
            return c
    raise UserError(f"unknown built-in reward machine {name!r} (built-in: "
                    f"{', '.join(builtin_names())})")


def builtin(name: str) -> RewardMachine:
    """An RM shipped in ``rmjax/rm/data`` (e.g. ``office_t3``, ``cheetah_t1``,
    ``swimmer_circle``; ``office_t3.rm`` is office_t3's native-format twin)."""
    return load(builtin_path(name))


# -- writing the native format ----------------------------------------------------------


def _native_state_name(u: StateId) -> str:
    return f"u{u}" if isinstance(u, int) else str(u)


def to_native_text(rm: RewardMachine, simplify: bool = True) -> str:
    """The RM in the native format (parse it back with :func:`parse_native`).

    First-match edges (original format) are made disjoint by conjoining the negation of the
    earlier guards out of the same state, then (``simplify``) each guard is minimised to an
    equivalent DNF (:func:`rmjax.rm.formula.simplify`); int states become ``u<n>``.
    """
    name = rm.name if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", rm.name) and \
        rm.name not in RESERVED else "rm"
    lines = [f"rm {name}", "props " + " ".join(rm.props),
             "states " + " ".join(_native_state_name(u) for u in rm.states),
             f"initial {_native_state_name(rm.initial)}",
             "terminal " + " ".join(_native_state_name(u) for u in rm.terminal)]
    if rm.unmatched != "error":
        lines.append(f"unmatched {rm.unmatched}")
    for u in rm.states:
        earlier: list[Formula] = []
        for e in rm.edges_from(u):
            guard = e.formula
            if rm.matching == "first" and earlier:
                guard = And((guard, *(Not(f) for f in earlier)))
            earlier.append(e.formula)
            if simplify:
                guard = simplify_formula(guard)
            lines.append(f"{_native_state_name(e.source)} -> {_native_state_name(e.target)} : "
                         f"{to_text(guard)} reward {e.reward.to_text()}")
    return "\n".join(lines) + "\n"


# -- the transition table (what `rmjax rm table` prints) --------------------------------


def label_text(true_props: tuple[str, ...]) -> str:
    """A label as the names of its true props concatenated in sorted order ('' for none)."""
    return "".join(true_props)


def transition_rows(rm: RewardMachine) -> list[dict]:
    """One row per non-terminal state and label bitmask (over ``rm.props``), in that order.

    Row keys: ``u``, ``label``, ``next`` (None on a fall-off), ``reward`` (the constant
    part), ``reward_fn`` (the environment-dependent part's name, or None), ``done``.
    Computed with the reference semantics :meth:`RewardMachine.transition`.
    """
    rows = []
    for u in rm.states:
        for label in range(2 ** len(rm.props)):
            true = label_props(label, rm.props)
            tr = rm.transition(u, true)
            rows.append({
                "u": u,
                "label": label_text(true),
                "next": tr.target,
                "reward": tr.reward.constant,
                "reward_fn": tr.reward.feature_text(),
                "done": tr.target is None or rm.is_terminal(tr.target),
            })
    return rows


# -- generated RMs --------------------------------------------------------------------


def swimmer_laps_rm(laps: int = 1) -> RewardMachine:
    """The swimmer circling task paying +1000 only every ``laps`` laps (4 * laps states).

    Same props as ``swimmer_circle`` (quadrants A..D, kill zone E): entering the next
    quadrant in order advances and pays ``control``; re-entering A completes a lap, which
    pays 1000 only on the last lap of a round; the kill zone pays -1000 and ends the episode;
    any other label stays and pays ``control``. ``swimmer_laps_rm(1)`` equals the built-in
    ``swimmer_circle``.
    """
    if not isinstance(laps, int) or laps < 1:
        raise UserError(f"laps must be a positive integer, got {laps!r}")
    order = ["b", "c", "d", "a"]  # wait_b: head in A, waiting for B; ...

    def state(lap: int, q: str) -> str:
        return f"wait_{q}" if laps == 1 else f"lap{lap}_wait_{q}"

    lines = [f"rm swimmer_laps_{laps}", "props quad_a quad_b quad_c quad_d kill_zone",
             "states " + " ".join(state(lap, q) for lap in range(laps) for q in order),
             f"initial {state(0, 'b')}", "terminal dead"]
    for lap in range(laps):
        for i, q in enumerate(order):
            here = state(lap, q)
            if q != "a":
                there, pay = state(lap, order[i + 1]), "control"
            else:  # completing a lap
                last = lap == laps - 1
                there, pay = state(0 if last else lap + 1, "b"), "1000" if last else "control"
            lines += [f"{here} -> dead : kill_zone reward -1000",
                      f"{here} -> {there} : quad_{q} & !kill_zone reward {pay}",
                      f"{here} -> {here} : !quad_{q} & !kill_zone reward control"]
    return parse_native("\n".join(lines) + "\n", f"<swimmer_laps_rm({laps})>")
