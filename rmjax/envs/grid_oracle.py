"""Exact oracle for the grid tasks (office, craft): value iteration on the product MDP.

Everything here is host-side numpy in float64. Any deterministic grid task whose environment
offers ``transition_table()``, ``label_bits_table(props)`` and ``start_cell`` gets it;
:func:`grid_oracle` caches it per task content (map, RMs, episode length), :func:`office_oracle`
looks it up by name. It gives ``Q*`` and the numbers the metrics are normalised by (SPEC 2.3):
``optimal_steps`` and ``optimal_reward_per_step`` (normalisation (a), the greedy optimum),
``epsilon_reward_per_step`` (normalisation (b), the optimal policy run epsilon-greedy, exact)
and ``epsilon_renewal_reward_per_step`` (the renewal-reward reading of (b)). What each number
means and how it is computed: docs/worlds.md, "Normalisation (the exact oracle)" and "Module
notes: grid_oracle".
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from rmjax.envs.base import Task
from rmjax.envs.office import (EPISODE_LENGTH, GAMMA, NUM_ACTIONS, START_CELL,
                               label_bits_table, make_office_task, transition_table)

EPSILON = 0.1


@dataclasses.dataclass(frozen=True)
class OracleResult:
    task_name: str
    policy: np.ndarray  # int32[C, U]: an optimal action (the first argmax of Q*)
    q_values: np.ndarray  # float64[C, U, 4]: Q* of the product MDP
    values: np.ndarray  # float64[C, U]
    optimal_steps: int  # shortest successful episode (sum over the cycle for the round robin)
    optimal_reward_per_step: float  # num_tasks / optimal_steps
    epsilon: float
    epsilon_reward_per_step: float  # E[R/L] of epsilon-greedy Q*, mean over the cycle's tasks
    epsilon_renewal_reward_per_step: float  # E[R]/E[L] over the cycle
    task_optimal_steps: tuple[int, ...]  # per task of the cycle (one entry for a single task)
    task_epsilon_reward_per_step: tuple[float, ...]  # E[R/L] per task
    optimal_paths: tuple[tuple[int, ...], ...]  # per task: the actions of a shortest episode
    gamma: float = GAMMA


@dataclasses.dataclass(frozen=True)
class ProductMDP:
    """Tabular product of the office grid and a compiled RM (flat tables, numpy)."""

    next_cell: np.ndarray  # int32[C, 4]
    next_u: np.ndarray  # int32[C, U, 4] (U = terminal)
    reward: np.ndarray  # float64[C, U, 4]
    done: np.ndarray  # bool[C, U, 4]
    initial_states: np.ndarray  # int32[T]
    num_rm_states: int
    start_cell: int = START_CELL

    @property
    def num_cells(self) -> int:
        return int(self.next_cell.shape[0])


def _grid_tables(task: Task, props: tuple[str, ...]):
    """(next cell table, label bits per cell, start cell) of the task's grid."""
    env = task.env.unwrapped
    if hasattr(env, "transition_table"):  # the grid protocol (craft)
        return env.transition_table(), env.label_bits_table(props), int(env.start_cell)
    return transition_table(), label_bits_table(props), START_CELL


def product_mdp(task: Task) -> ProductMDP:
    rm = task.rm
    if rm.reward_weights.shape[-1] and np.any(np.asarray(rm.reward_weights) != 0):
        raise ValueError("the office oracle handles constant RM rewards only")
    U = rm.num_states
    nxt_cell, bits, start = _grid_tables(task, tuple(rm.props))
    ns = np.asarray(rm.next_state)
    rc = np.asarray(rm.reward_const, np.float64)
    term = np.asarray(rm.is_terminal)
    lab = bits[nxt_cell]  # [C, 4]
    us = np.arange(U)[None, :, None]
    next_u = ns[us, lab[:, None, :]]  # [C, U, 4]
    reward = rc[us, lab[:, None, :]]
    done = term[next_u]
    return ProductMDP(nxt_cell, next_u.astype(np.int32), reward, done,
                      np.asarray(rm.initial_states, np.int32), U, start)


def value_iteration(mdp: ProductMDP, gamma: float = GAMMA, tol: float = 1e-13,
                    max_iter: int = 100_000) -> np.ndarray:
    """Q* of the product MDP, float64[C, U, 4]."""
    C, U = mdp.num_cells, mdp.num_rm_states
    V = np.zeros((C, U + 1))  # column U: the absorbing terminal, value 0
    cont = (~mdp.done).astype(np.float64)
    for _ in range(max_iter):
        Q = mdp.reward + gamma * cont * V[mdp.next_cell[:, None, :], mdp.next_u]
        newV = Q.max(-1)
        delta = np.max(np.abs(newV - V[:, :U]))
        V[:, :U] = newV
        if delta <= tol:
            break
    return Q


def shortest_path(mdp: ProductMDP, u0: int, start: int | None = None) -> tuple[int, ...] | None:
    """Actions of a shortest episode from ``(start, u0)`` ending with a positive reward."""
    from collections import deque

    start = mdp.start_cell if start is None else start

    parent = {(start, u0): None}
    queue = deque([(start, u0)])
    while queue:
        c, u = queue.popleft()
        for a in range(NUM_ACTIONS):
            c2, u2 = int(mdp.next_cell[c, a]), int(mdp.next_u[c, u, a])
            if mdp.done[c, u, a]:
                if mdp.reward[c, u, a] > 0:
                    path = [a]
                    node = (c, u)
                    while parent[node] is not None:
                        node, act = parent[node]
                        path.append(act)
                    return tuple(reversed(path))
                continue
            if (c2, u2) not in parent:
                parent[(c2, u2)] = ((c, u), a)
                queue.append((c2, u2))
    return None


def action_probabilities(q: np.ndarray, epsilon: float, atol: float = 1e-12) -> np.ndarray:
    """Epsilon-greedy over ``q`` [C, U, 4], ties between maximal actions split evenly."""
    best = q >= q.max(-1, keepdims=True) - atol
    greedy = best / best.sum(-1, keepdims=True)
    return epsilon / NUM_ACTIONS + (1.0 - epsilon) * greedy


def _restrict(mdp: ProductMDP, probs: np.ndarray, u0: int):
    """The product MDP over the RM states reachable from ``u0`` only (a round robin's task)."""
    U = mdp.num_rm_states
    seen, frontier = {u0}, [u0]
    while frontier:
        u = frontier.pop()
        for v in np.unique(mdp.next_u[:, u, :]):
            if v < U and int(v) not in seen:
                seen.add(int(v))
                frontier.append(int(v))
    if len(seen) == U:
        return mdp, probs, u0
    keep = np.array(sorted(seen))
    remap = np.full(U + 1, len(keep), np.int32)
    remap[keep] = np.arange(len(keep))
    sub = dataclasses.replace(mdp, next_u=remap[mdp.next_u[:, keep, :]],
                              reward=mdp.reward[:, keep, :], done=mdp.done[:, keep, :],
                              num_rm_states=len(keep))
    return sub, probs[:, keep, :], int(remap[u0])


def episode_statistics(mdp: ProductMDP, probs: np.ndarray, u0: int,
                       horizon: int = EPISODE_LENGTH, start: int | None = None):
    """Exact ``(E[R], E[L], E[R/L])`` of one episode under the stochastic policy ``probs``.

    ``probs`` is float[C, U, 4] (or int[C, U] for a deterministic policy); the episode ends
    at an RM terminal or after ``horizon`` steps. ``E[R/L]`` assumes rewards are paid only on
    terminal transitions (true of the office RMs).
    """
    start = mdp.start_cell if start is None else start
    if probs.ndim == 2:
        probs = np.eye(NUM_ACTIONS)[probs]
    mdp, probs, u0 = _restrict(mdp, probs, u0)
    C, U = mdp.num_cells, mdp.num_rm_states
    flat_next = (mdp.next_cell[:, None, :] * U + np.minimum(mdp.next_u, U - 1)).reshape(-1)
    alive = (~mdp.done).reshape(-1)
    rew = mdp.reward.reshape(-1)
    p = np.zeros(C * U)
    p[start * U + u0] = 1.0
    exp_r = exp_l = exp_ratio = 0.0
    for t in range(1, horizon + 1):
        if p.sum() < 1e-15:
            break
        flow = (p[:, None] * probs.reshape(C * U, NUM_ACTIONS)).reshape(-1)
        exp_l += p.sum()  # every live episode takes step t
        r_t = float(flow @ rew)
        exp_r += r_t
        exp_ratio += float(flow[~alive] @ rew[~alive]) / t
        p = np.bincount(flat_next[alive], weights=flow[alive], minlength=C * U)
    return exp_r, exp_l, exp_ratio


def greedy_steps(mdp: ProductMDP, policy: np.ndarray, u0: int, horizon: int = EPISODE_LENGTH,
                 start: int | None = None) -> tuple[int, float]:
    """Run a deterministic policy int[C, U] from the start: ``(steps, episode reward)``."""
    start = mdp.start_cell if start is None else start
    c, u, total = start, u0, 0.0
    for t in range(1, horizon + 1):
        a = int(policy[c, u])
        total += float(mdp.reward[c, u, a])
        done = bool(mdp.done[c, u, a])
        c, u = int(mdp.next_cell[c, a]), int(mdp.next_u[c, u, a])
        if done:
            return t, total
    return horizon, total


def policy_reward_per_step(task: Task | str, policy: np.ndarray, epsilon: float = 0.0,
                           horizon: int = EPISODE_LENGTH) -> float:
    """Exact long-run reward per step of ``policy`` (int[C, U], or Q values float[C, U, 4]
    whose ties are split evenly) run ``epsilon``-greedy, over the task cycle (renewal rate).

    With ``epsilon = 0`` and a deterministic policy this is normalisation (a)'s numerator.
    """
    task = make_office_task(task) if isinstance(task, str) else task
    mdp = product_mdp(task)
    policy = np.asarray(policy)
    if policy.ndim == 3:
        probs = action_probabilities(policy.astype(np.float64), epsilon)
    else:
        probs = epsilon / NUM_ACTIONS + (1 - epsilon) * np.eye(NUM_ACTIONS)[policy]
    tot_r = tot_l = 0.0
    for u0 in mdp.initial_states:
        r, l, _ = episode_statistics(mdp, probs, int(u0), horizon)
        tot_r, tot_l = tot_r + r, tot_l + l
    return tot_r / tot_l


def oracle_for_task(task: Task, *, gamma: float = GAMMA, epsilon: float = EPSILON,
                    horizon: int | None = None) -> OracleResult:
    horizon = task.episode_length if horizon is None else horizon
    mdp = product_mdp(task)
    q = value_iteration(mdp, gamma)
    policy = np.argmax(q, axis=-1).astype(np.int32)
    paths = []
    for u0 in mdp.initial_states:
        path = shortest_path(mdp, int(u0))
        if path is None:
            raise ValueError(f"task '{task.name}': no successful episode exists")
        paths.append(path)
    steps = tuple(len(p) for p in paths)
    probs = action_probabilities(q, epsilon)
    stats = [episode_statistics(mdp, probs, int(u0), horizon) for u0 in mdp.initial_states]
    task_eps = tuple(float(s[2]) for s in stats)
    for arr in (policy, q):
        arr.setflags(write=False)
    values = q.max(-1)
    values.setflags(write=False)
    return OracleResult(
        task_name=task.name,
        policy=policy,
        q_values=q,
        values=values,
        optimal_steps=int(sum(steps)),
        optimal_reward_per_step=len(steps) / sum(steps),
        epsilon=epsilon,
        epsilon_reward_per_step=float(np.mean(task_eps)),
        epsilon_renewal_reward_per_step=sum(s[0] for s in stats) / sum(s[1] for s in stats),
        task_optimal_steps=steps,
        task_epsilon_reward_per_step=task_eps,
        optimal_paths=tuple(paths),
        gamma=gamma,
    )


@functools.lru_cache(maxsize=None)
def office_oracle(task_name: str, epsilon: float = EPSILON) -> OracleResult:
    """The (cached) oracle of ``office-t1`` .. ``office-t4`` or ``office``; see the module doc."""
    return oracle_for_task(make_office_task(task_name), epsilon=epsilon)


_GRID_ORACLES: dict[tuple, OracleResult] = {}


def _task_fingerprint(task: Task, epsilon: float) -> tuple:
    """What the oracle depends on: the grid, the compiled RM, the horizon and epsilon."""
    import hashlib

    rm = task.rm
    nxt, bits, start = _grid_tables(task, tuple(rm.props))
    digest = hashlib.sha256()
    for arr in (nxt, bits, rm.next_state, rm.reward_const, rm.reward_weights, rm.is_terminal,
                rm.initial_states):
        arr = np.ascontiguousarray(np.asarray(arr))
        digest.update(str((arr.dtype, arr.shape)).encode())
        digest.update(arr.tobytes())
    return digest.hexdigest(), start, int(task.episode_length), float(epsilon)


def grid_oracle(task: Task, epsilon: float = EPSILON) -> OracleResult:
    """The oracle of any grid task (office grid or a craft map, any RM), cached in-process
    by the task's content (grid, compiled RM, episode length, epsilon)."""
    key = _task_fingerprint(task, epsilon)
    if key not in _GRID_ORACLES:
        _GRID_ORACLES[key] = oracle_for_task(task, epsilon=epsilon)
    return _GRID_ORACLES[key]


# -- the oracle of a run's environment (the training loop's normalisation, `rmjax env show`) --

def is_grid_env(env) -> bool:
    """A product env whose task has an exact oracle (``Task.has_oracle``: the office grid and
    the craft maps)."""
    return bool(getattr(getattr(env, "task", None), "has_oracle", False))


def grid_oracle_of(env):
    """The exact oracle (:func:`grid_oracle`) of a product env on the
    office grid or a craft map, whatever its RM (built-in or a user's file) and options,
    cached per task content; None for other environments or where no successful episode
    exists."""
    if not is_grid_env(env):
        return None
    try:
        return grid_oracle(env.task)
    except ValueError:  # the task cannot be completed: nothing to normalise by
        return None


def reference_rates(env) -> dict | None:
    """Oracle reward rates used to normalise grid-world metrics (None for other tasks): the
    oracle of the env's own task (:func:`grid_oracle_of`), and per task of a round robin
    (``task_*``: one entry per task of the cycle; a single task's one entry equals the
    total)."""
    oracle = grid_oracle_of(env)
    if oracle is None:
        return None
    return {"optimal_reward_per_step": float(oracle.optimal_reward_per_step),
            "epsilon_reward_per_step": float(oracle.epsilon_reward_per_step),
            "task_optimal_reward_per_step": [1.0 / s for s in oracle.task_optimal_steps],
            "task_epsilon_reward_per_step": [float(r) for r in
                                             oracle.task_epsilon_reward_per_step]}
