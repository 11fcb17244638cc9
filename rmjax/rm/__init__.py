"""Reward machines: parsing (original text format and native ``.rm``), compiling, shaping.

Public API:
- :class:`RewardMachine` (+ :class:`Edge`, :class:`RewardTerm`): the plain description.
- :func:`load` (``.txt`` original / ``.rm`` native), :func:`loads`, :func:`builtin`,
  :func:`builtin_names`.
- :func:`compile_rm` -> :class:`CompiledRM` (dense jnp tables, see ``compiled.py``),
  :func:`potentials` (RS potentials, ``Phi = V``).
- :func:`swimmer_laps_rm`, :func:`to_native_text`, :func:`transition_rows`,
  :func:`label_mask`, :func:`label_props`.
- :func:`to_dot` (Graphviz DOT text), :func:`draw` (a PNG/SVG/PDF drawing; Graphviz or,
  without it, matplotlib), what ``rmjax rm dot`` writes.
- :func:`lint`: sizes and warnings (unreachable states, dead ends, unused propositions, edges
  never taken), what ``rmjax rm check`` prints.
"""

from __future__ import annotations

from rmjax.rm.compile import (compile_rm, compile_tables, label_mask, label_props, potentials,
                              value_iteration)
from rmjax.rm.compiled import MAX_PROPS, CompiledRM, RMStep
from rmjax.rm.draw import draw, to_dot
from rmjax.rm.formula import And, Const, Formula, Not, Or, Prop
from rmjax.rm.library import (builtin, builtin_names, builtin_path, load, loads,
                              swimmer_laps_rm, to_native_text, transition_rows)
from rmjax.rm.lint import LintResult, lint
from rmjax.rm.machine import Edge, RewardMachine, RewardTerm, Transition
from rmjax.rm.parse_native import parse_native
from rmjax.rm.parse_original import parse_original

__all__ = [
    "MAX_PROPS", "And", "CompiledRM", "Const", "Edge", "Formula", "LintResult", "Not", "Or",
    "Prop",
    "RMStep", "RewardMachine", "RewardTerm", "Transition", "builtin", "builtin_names",
    "builtin_path", "compile_rm", "compile_tables", "draw", "label_mask", "label_props", "lint",
    "load", "loads", "parse_native", "parse_original", "potentials", "swimmer_laps_rm",
    "to_dot", "to_native_text", "transition_rows", "value_iteration",
]
