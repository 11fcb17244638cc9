"""What tabular HRM (:mod:`rmjax.agents.hrm`) and deep HRM (:mod:`rmjax.agents.hrm_deep`)
share: the options of an RM (one per edge, :func:`rm_options`), every option's experience of
a step (:func:`option_targets`), the controller's step reward (:func:`controller_reward`)
and the epsilon-greedy option choice (:func:`choose_option`). Both learners import this
module, neither the other's.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rmjax.rm.compiled import CompiledRM


class Options(NamedTuple):
    """The options of an RM (static numpy arrays)."""

    u1: np.ndarray  # int32[O]: start state
    u2: np.ndarray  # int32[O]: target state (U: the terminal)
    valid: np.ndarray  # bool[U, O]: the options starting at each RM state


def rm_options(rm: CompiledRM, use_self_loops: bool = False) -> Options:
    """One option per RM edge ``u1 -> u2`` (``u1 != u2`` unless ``use_self_loops``)."""
    ns = np.asarray(rm.next_state)
    fo = np.asarray(rm.falls_off)
    U = rm.num_states
    edges = []
    for u1 in range(U):
        for u2 in sorted({int(ns[u1, l]) for l in range(ns.shape[1]) if not fo[u1, l]}):
            if u2 != u1 or use_self_loops:
                edges.append((u1, u2))
    u1 = np.array([e[0] for e in edges], np.int32)
    u2 = np.array([e[1] for e in edges], np.int32)
    valid = u1[None, :] == np.arange(U)[:, None]
    names = rm.state_names or tuple(str(u) for u in range(U))
    empty = [names[u] for u in range(U) if not valid[u].any()]
    if empty:
        raise ValueError(f"RM state(s) {', '.join(empty)} have no option (no edge to another "
                         "state); use_self_loops = true gives them their self-loops")
    return Options(u1, u2, valid)


def option_targets(transition: dict, rm: CompiledRM, opts: Options, cfg, shaping: bool = False):
    """Every option's experience of one step, shared by tabular and deep HRM: ``(reward,
    done, valid)``, each ``[O]``. ``reward = R(u1, label)`` (RS-shaped under ``shaping``)
    ``+ r_max`` if the option's edge was taken, ``+ r_min`` if it ended any other way;
    ``done`` when the environment terminated or the RM left ``u1``; ``valid``: the step's
    reachable-state filter (``crm_valid``) at ``u1``. ``cfg``: anything with ``gamma``,
    ``r_min`` and ``r_max``."""
    u1, u2 = jnp.asarray(opts.u1), jnp.asarray(opts.u2)
    label = transition["label"]
    un = rm.next_state[u1, label]
    r = rm.reward_of(u1, label, transition["features"])
    env_done = transition["env_terminated"]
    if shaping:
        ended = rm.is_terminal[un] | env_done
        r = r + cfg.gamma * jnp.where(ended, 0.0, rm.potential[un]) - rm.potential[u1]
    done = env_done | (un != u1)
    taken = (u1 != u2) & (un == u2) & ~rm.falls_off[u1, label]
    r = r + jnp.where(taken, cfg.r_max, jnp.where(done, cfg.r_min, 0.0))
    return r.astype(jnp.float32), done, transition["crm_valid"][u1]


def controller_reward(reward, u, un, terminated, rm: CompiledRM, gamma, shaping: bool):
    """The controller's reward for one step ``u -> un``: the real reward, RS-shaped by the
    RM potential under ``shaping`` (``Phi = 0`` after termination)."""
    if not shaping:
        return reward
    pot = rm.potential
    return reward + gamma * jnp.where(terminated, 0.0, pot[un]) - pot[u]


def masked_max(q_rows, valid):
    return jnp.max(jnp.where(valid, q_rows, -jnp.inf), axis=-1)


def choose_option(q_rows, valid, key, epsilon, random_ties=True, random_over_all=False):
    """Epsilon-greedy among the ``valid`` columns of ``q_rows`` (ties random, or the first);
    with ``random_over_all`` the epsilon draw is uniform over all columns, invalid ones
    included (the original dhrm's ``build_act``; the greedy choice stays masked)."""
    k_tie, k_eps, k_rand = jax.random.split(key, 3)
    q = jnp.where(valid, q_rows, -jnp.inf)
    best = valid & (q >= jnp.max(q, axis=-1, keepdims=True))
    if random_ties:
        greedy = jnp.argmax(jnp.where(best, jax.random.uniform(k_tie, q.shape), -1.0), axis=-1)
    else:
        greedy = jnp.argmax(best, axis=-1)
    pool = jnp.ones_like(valid) if random_over_all else valid
    rand = jnp.argmax(jnp.where(pool, jax.random.uniform(k_rand, q.shape), -1.0), axis=-1)
    explore = jax.random.uniform(k_eps, greedy.shape) < epsilon
    return jnp.where(explore, rand, greedy).astype(jnp.int32)
