"""Compile :class:`RewardMachine` descriptions into the dense :class:`CompiledRM` tables.

Everything is computed with numpy on the host and handed out as jnp arrays. See
``rmjax/rm/compiled.py`` for the index conventions; in short: non-terminal states ``0..U-1``
in ``rm.states`` order, one absorbing terminal ``U`` (every terminal state and every
fall-off), labels are bitmasks over the sorted propositions, fall-offs pay 0.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from rmjax.errors import UserError
from rmjax.rm.compiled import MAX_PROPS, CompiledRM
from rmjax.rm.formula import truth_table
from rmjax.rm.machine import RewardMachine, StateId

# Value iteration stops when no value moves by more than this (relative to the largest).
_VI_TOLERANCE = 1e-10
_VI_MAX_ITERATIONS = 1_000_000


def label_mask(true_props: Collection[str], props: Sequence[str]) -> int:
    """The label bitmask (bit i <=> ``props[i]``) of a set of true propositions."""
    unknown = set(true_props) - set(props)
    if unknown:
        raise ValueError(f"unknown propositions {sorted(unknown)} (props: {list(props)})")
    return sum(1 << i for i, p in enumerate(props) if p in true_props)


def label_props(label: int, props: Sequence[str]) -> tuple[str, ...]:
    """The propositions true in a label bitmask, in ``props`` order."""
    return tuple(p for i, p in enumerate(props) if label >> i & 1)


@dataclass(frozen=True)
class RMTables:
    """The compiled tables as numpy arrays (what :class:`CompiledRM` holds as jnp arrays)."""

    next_state: np.ndarray  # int32[U+1, 2^P]
    reward_const: np.ndarray  # float32[U+1, 2^P]
    reward_weights: np.ndarray  # float32[U+1, 2^P, F]
    falls_off: np.ndarray  # bool[U+1, 2^P]
    is_terminal: np.ndarray  # bool[U+1]
    initial_states: np.ndarray  # int32[T]
    props: tuple[str, ...]
    state_names: tuple[str, ...]
    feature_names: tuple[str, ...]


def _as_list(rm_or_list: RewardMachine | Sequence[RewardMachine]) -> list[RewardMachine]:
    rms = [rm_or_list] if isinstance(rm_or_list, RewardMachine) else list(rm_or_list)
    if not rms:
        raise ValueError("compile_rm needs at least one reward machine")
    for rm in rms:
        if not isinstance(rm, RewardMachine):
            raise TypeError(f"expected a RewardMachine, got {type(rm).__name__}")
    return rms


def compile_tables(rm_or_list: RewardMachine | Sequence[RewardMachine]) -> RMTables:
    """numpy tables of one RM, or of the disjoint union of several (multi-task)."""
    rms = _as_list(rm_or_list)
    props = tuple(sorted({p for rm in rms for p in rm.props}))
    if len(props) > MAX_PROPS:
        names = ", ".join(rm.name for rm in rms)
        raise UserError(f"{len(props)} propositions in {names}: at most {MAX_PROPS} are "
                        f"supported (the tables have 2^P label columns)")
    features = tuple(sorted({f for rm in rms for f in rm.feature_names}))
    feature_index = {f: i for i, f in enumerate(features)}
    bit = {p: i for i, p in enumerate(props)}
    labels = np.arange(2 ** len(props), dtype=np.int64)
    total = sum(len(rm.states) for rm in rms)  # U; index U is the shared terminal
    n_labels = len(labels)

    next_state = np.full((total + 1, n_labels), total, dtype=np.int32)
    reward_const = np.zeros((total + 1, n_labels), dtype=np.float32)
    reward_weights = np.zeros((total + 1, n_labels, len(features)), dtype=np.float32)
    falls_off = np.zeros((total + 1, n_labels), dtype=bool)
    initial_states = np.zeros(len(rms), dtype=np.int32)
    state_names: list[str] = []

    offset = 0
    for t, rm in enumerate(rms):
        index = {u: offset + i for i, u in enumerate(rm.states)}
        initial_states[t] = index[rm.initial]
        state_names += [str(u) if len(rms) == 1 else f"t{t}:{u}" for u in rm.states]
        for u in rm.states:
            row = index[u]
            unassigned = np.ones(n_labels, dtype=bool)
            for edge in rm.edges_from(u):  # first match wins (native guards never disagree)
                taken = truth_table(edge.formula, bit, labels) & unassigned
                unassigned &= ~taken
                next_state[row, taken] = index.get(edge.target, total)  # terminal -> U
                reward_const[row, taken] = edge.reward.constant
                for f, w in edge.reward.weights.items():
                    reward_weights[row, taken, feature_index[f]] = w
            if rm.unmatched == "stay":
                next_state[row, unassigned] = row  # reward stays 0
            else:
                falls_off[row, unassigned] = True  # next_state is already U, reward 0
        offset += len(rm.states)

    is_terminal = np.zeros(total + 1, dtype=bool)
    is_terminal[total] = True
    return RMTables(next_state, reward_const, reward_weights, falls_off, is_terminal,
                    initial_states, props, tuple(state_names), features)


def _check_gamma(gamma_rs: float) -> float:
    gamma = float(gamma_rs)
    if not 0.0 <= gamma < 1.0:
        raise UserError(f"gamma_rs must be in [0, 1), got {gamma_rs}")
    return gamma


def value_iteration(tables: RMTables, gamma_rs: float) -> np.ndarray:
    """RS values ``V[u] = max_{u->u'} r_const(u,u') + gamma_rs * V[u']``, ``V[terminal] = 0``.

    Each distinct (target, constant reward) reachable from ``u`` by some label is an action;
    feature-weighted reward terms count as 0 and fall-offs are not actions. A state with no
    action (every label falls off) gets V = 0. float64[U+1].
    """
    gamma = _check_gamma(gamma_rs)
    num_states = tables.next_state.shape[0] - 1
    actions = []
    for u in range(num_states):
        ok = ~tables.falls_off[u]
        pairs = set(zip(tables.next_state[u, ok].tolist(),
                        tables.reward_const[u, ok].astype(np.float64).tolist()))
        actions.append(sorted(pairs))
    width = max((len(a) for a in actions), default=0)
    values = np.zeros(num_states + 1)
    if width == 0:
        return values
    # Padded action arrays; padding points at the terminal with reward -inf (never chosen).
    targets = np.full((num_states, width), num_states, dtype=np.int64)
    rewards = np.full((num_states, width), -np.inf)
    for u, acts in enumerate(actions):
        for k, (target, reward) in enumerate(acts):
            targets[u, k], rewards[u, k] = target, reward
    has_action = np.isfinite(rewards).any(axis=1)
    for _ in range(_VI_MAX_ITERATIONS):
        q = rewards + gamma * values[targets]
        new = np.where(has_action, q.max(axis=1), 0.0)
        delta = np.max(np.abs(new - values[:num_states]))
        values[:num_states] = new
        # A contraction for gamma < 1, so this always converges (the cap is only a guard).
        if delta <= _VI_TOLERANCE * max(1.0, np.max(np.abs(values))):
            break
    return values


def potentials(rm: RewardMachine, gamma_rs: float = 0.9) -> dict[StateId, float]:
    """RS potential ``Phi(u) = V(u)`` of every state as written (terminal states: 0).

    Learners apply it as the shaped reward ``r + gamma * Phi(u') - Phi(u)`` with
    ``Phi(u') = 0`` when the transition is terminal (goal or fall-off).
    """
    values = value_iteration(compile_tables(rm), gamma_rs)
    out: dict[StateId, float] = {u: float(values[i]) for i, u in enumerate(rm.states)}
    out.update({u: 0.0 for u in rm.terminal})
    return out


def compile_rm(rm_or_list: RewardMachine | Sequence[RewardMachine], *,
               gamma_rs: float = 0.9) -> CompiledRM:
    """Dense jnp tables of one RM or of the disjoint union of several (multi-task).

    For a list, ``props`` is the sorted union (each RM ignores the props it does not
    mention), states are numbered task by task (``state_names`` like ``"t1:u0"``) and
    ``initial_states[t]`` is task t's start. ``potential`` holds the RS potentials for
    ``gamma_rs``.
    """
    tables = compile_tables(rm_or_list)
    values = value_iteration(tables, gamma_rs)
    return CompiledRM(
        next_state=jnp.asarray(tables.next_state),
        reward_const=jnp.asarray(tables.reward_const),
        reward_weights=jnp.asarray(tables.reward_weights),
        falls_off=jnp.asarray(tables.falls_off),
        is_terminal=jnp.asarray(tables.is_terminal),
        potential=jnp.asarray(values, dtype=jnp.float32),
        initial_states=jnp.asarray(tables.initial_states),
        props=tables.props,
        state_names=tables.state_names,
        feature_names=tables.feature_names,
    )
