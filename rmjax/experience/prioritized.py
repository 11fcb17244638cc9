"""Prioritized experience replay (Schaul et al. 2016, the proportional variant) in pure JAX,
for CPB and CRM in both replay modes.

It follows OpenAI Baselines' ``PrioritizedReplayBuffer`` (the code the RM paper's DQN ran):
new rows get the largest priority seen, batches are drawn stratified, importance weights
are normalised by the smallest priority, ``beta`` is annealed to 1 over the run
(:meth:`PriorityConfig.beta`). There is one priority per stored (step, RM state) pair, so
CRM's counterfactual rows are prioritized one by one, as in the original. The storage is a
:class:`SumTree` (an array heap with a min-tree beside it), jittable and vmappable. The
formulas, the layout per replay mode and the tree: docs/learners.md, "Module notes:
prioritized".
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from rmjax.experience import replay, schedules
from rmjax.experience.rows import Batch, ground_rows, shape_rewards

_INF = float("inf")


# -- the sum tree -------------------------------------------------------------------------------
@struct.dataclass
class SumTree:
    """Sums and minima over ``num_leaves`` non-negative leaves (see the module doc)."""

    sums: jax.Array  # f32[2C]; node 0 unused
    mins: jax.Array  # f32[2C]: minimum over the positive leaves below (+inf where none)
    num_leaves: int = struct.field(pytree_node=False, default=1)

    @property
    def capacity(self) -> int:
        return self.sums.shape[-1] // 2

    @property
    def depth(self) -> int:
        return int(math.log2(self.capacity))


def tree_init(num_leaves: int) -> SumTree:
    """An empty tree (every leaf 0) over ``num_leaves`` leaves."""
    if num_leaves < 1:
        raise ValueError(f"a sum tree needs at least one leaf, got {num_leaves}")
    capacity = 1 << (num_leaves - 1).bit_length()
    return SumTree(jnp.zeros((2 * capacity,), jnp.float32),
                   jnp.full((2 * capacity,), _INF, jnp.float32), num_leaves)


def tree_set(tree: SumTree, leaves: jax.Array, values: jax.Array,
             write: jax.Array | None = None) -> SumTree:
    """Set ``leaves`` (int, any shape) to ``values`` (``>= 0``; 0 empties a leaf). With
    ``write`` (bool, same shape) only the entries where it is true are written. A leaf given
    twice should get the same value twice (which one wins is otherwise unspecified; the tree
    stays consistent either way)."""
    C = tree.capacity
    pos = jnp.reshape(jnp.asarray(leaves, jnp.int32), (-1,)) + C
    values = jnp.reshape(jnp.asarray(values, jnp.float32), (-1,))
    if write is not None:
        pos = jnp.where(jnp.reshape(write, (-1,)), pos, 0)  # node 0: unused, reset below
    sums = tree.sums.at[pos].set(values)
    mins = tree.mins.at[pos].set(jnp.where(values > 0, values, _INF))
    for _ in range(tree.depth):
        pos = pos // 2
        sums = sums.at[pos].set(sums[2 * pos] + sums[2 * pos + 1])
        mins = mins.at[pos].set(jnp.minimum(mins[2 * pos], mins[2 * pos + 1]))
    return tree.replace(sums=sums.at[0].set(0.0), mins=mins.at[0].set(_INF))


def tree_total(tree: SumTree) -> jax.Array:
    return tree.sums[1]


def tree_min(tree: SumTree) -> jax.Array:
    """The smallest positive leaf (+inf when every leaf is 0)."""
    return tree.mins[1]


def tree_leaves(tree: SumTree, leaves: jax.Array | None = None) -> jax.Array:
    """The values of ``leaves`` (all ``num_leaves`` when ``None``)."""
    C = tree.capacity
    if leaves is None:
        return tree.sums[C:C + tree.num_leaves]
    return tree.sums[C + jnp.asarray(leaves, jnp.int32)]


def tree_find(tree: SumTree, masses: jax.Array) -> jax.Array:
    """For each prefix mass in ``[0, total)``, the leaf ``i`` with ``sum_{k<i} leaf_k <= mass <
    sum_{k<=i} leaf_k`` (Baselines' ``find_prefixsum_idx``). Never returns an empty leaf when
    the tree holds mass: at a node whose right child is empty the descent goes left (float
    rounding could otherwise carry a mass just below the total into an empty subtree)."""
    pos = jnp.ones(jnp.shape(masses), jnp.int32)
    m = jnp.asarray(masses, jnp.float32)
    for _ in range(tree.depth):
        left = 2 * pos
        lsum = tree.sums[left]
        go_left = (m < lsum) | (tree.sums[left + 1] <= 0)
        m = jnp.where(go_left, m, m - lsum)
        pos = jnp.where(go_left, left, left + 1)
    return pos - tree.capacity


def stratified_masses(key: jax.Array, n: int, total: jax.Array) -> jax.Array:
    """``n`` masses, one uniform draw in each of ``n`` equal ranges of ``[0, total)``."""
    u = jax.random.uniform(key, (n,), jnp.float32)
    return (jnp.arange(n, dtype=jnp.float32) + u) * (total / n)


def importance_weights(values: jax.Array, min_value: jax.Array, beta) -> jax.Array:
    """``(value / min_value)^-beta`` (``values`` are leaves ``p^alpha``): Baselines' weight
    ``(N P(i))^-beta`` divided by its maximum over the buffer; 0 for an empty leaf."""
    positive = values > 0
    ratio = values / jnp.where(positive, min_value, 1.0)
    return jnp.where(positive, jnp.power(jnp.where(positive, ratio, 1.0), -beta), 0.0)


# -- priorities of a replay buffer ------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class PriorityConfig:
    """``alpha``, ``beta0`` and ``eps`` as Baselines; ``beta_steps``: the environment steps
    over which beta goes from ``beta0`` to 1 (the run's total; ``None`` or 0: beta = 1)."""

    alpha: float = 0.6
    beta0: float = 0.4
    eps: float = 1e-6
    beta_steps: int | None = None

    def __post_init__(self):
        if not (math.isfinite(self.alpha) and self.alpha >= 0):
            raise ValueError(f"alpha must be >= 0, got {self.alpha}")
        if not 0 <= self.beta0 <= 1:
            raise ValueError(f"beta0 must be in [0, 1], got {self.beta0}")
        if not (math.isfinite(self.eps) and self.eps > 0):
            raise ValueError(f"eps must be > 0 (a zero priority would never be drawn again), "
                             f"got {self.eps}")

    def beta(self, steps) -> jax.Array:
        """``beta0 + (1 - beta0) * min(steps / beta_steps, 1)``."""
        return schedules.linear(self.beta0, 1.0, self.beta_steps or 0)(steps)


@struct.dataclass
class Priorities:
    tree: SumTree
    max_priority: jax.Array  # f32: the largest priority p set so far (1 at the start)
    leaves_per_slot: int = struct.field(pytree_node=False, default=1)


def leaves_per_slot(buffer: replay.ReplayBuffer, num_rm_states: int, algo: str) -> int:
    """U for a ground buffer sampled by CRM (one leaf per (slot, RM state)), else 1."""
    return num_rm_states if (buffer.mode == "ground" and algo == "crm") else 1


def init(buffer: replay.ReplayBuffer, num_rm_states: int, algo: str) -> Priorities:
    """Empty priorities for ``buffer`` (an empty buffer, or ``jax.eval_shape`` of one)."""
    per_slot = leaves_per_slot(buffer, num_rm_states, algo)
    return Priorities(tree_init(buffer.slots * per_slot), jnp.float32(1.0), per_slot)


def add_steps(pri: Priorities, buffer: replay.ReplayBuffer, transitions: dict,
              alpha) -> Priorities:
    """The max priority for the rows ``replay.add_steps(buffer, transitions, ...)`` writes;
    call it with the buffer *before* that add (its write position). Leading axes of
    ``transitions`` as there (e.g. ``[K, N]``)."""
    batch_shape = tuple(jnp.shape(transitions["label"]))
    n = math.prod(batch_shape)
    value = jnp.power(pri.max_priority, alpha)
    slots = buffer.slots
    flat = {k: jnp.reshape(v, (n,) + jnp.shape(v)[len(batch_shape):])
            for k, v in transitions.items() if k == replay.VALID}
    reachable = buffer.crm_reachable_only and replay.VALID in transitions
    real = replay.real_steps(flat)  # replay.add_steps stores only these (None: all)
    if buffer.mode == "ground":
        offsets = (jnp.arange(n, dtype=jnp.int32) if real is None
                   else jnp.cumsum(real.astype(jnp.int32)) - 1)
        slot = (buffer.index + offsets) % slots
        U = pri.leaves_per_slot
        if U == 1:
            tree = tree_set(pri.tree, slot, jnp.full((n,), value), write=real)
        else:
            valid = (flat[replay.VALID] if reachable else jnp.ones((n, U), bool))
            leaves = slot[:, None] * U + jnp.arange(U, dtype=jnp.int32)
            write = None if real is None else jnp.broadcast_to(real[:, None], (n, U))
            tree = tree_set(pri.tree, leaves, jnp.where(valid, value, 0.0), write=write)
        return pri.replace(tree=tree)
    # rows mode: the rows are written contiguously from the write position (replay.add)
    m = n * buffer.rows_per_step
    keep = (replay.crm_rows_kept(flat, real, reachable) if buffer.algo == "crm"
            else real)
    offsets = (jnp.arange(m, dtype=jnp.int32) if keep is None
               else jnp.cumsum(keep.astype(jnp.int32)) - 1)
    leaves = (buffer.index + offsets) % slots
    return pri.replace(tree=tree_set(pri.tree, leaves, jnp.full((m,), value), write=keep))


def rows_at(buffer: replay.ReplayBuffer, leaves: jax.Array, per_slot: int, rm, algo: str,
            shaping_gamma=None) -> Batch:
    """The experience rows of priority ``leaves`` (as :func:`replay.sample` builds them)."""
    slot = leaves // per_slot
    if buffer.mode == "rows":
        batch = jax.tree.map(lambda d: d[slot], buffer.data)
    else:
        g = jax.tree.map(lambda d: d[slot], buffer.data)
        u = g["rm_state"] if algo == "cpb" else (leaves % per_slot).astype(jnp.int32)
        batch = ground_rows(rm, u, g, counterfactual=buffer.algo == "crm")
    if shaping_gamma is not None:
        batch = shape_rewards(batch, rm.potential, shaping_gamma)
    return batch


def sample(pri: Priorities, buffer: replay.ReplayBuffer, key: jax.Array, n: int, rm,
           algo: str, beta, *, shaping_gamma=None) -> tuple[Batch, jax.Array, jax.Array]:
    """``n`` rows drawn proportionally to their priorities (stratified), their
    importance-sampling weights ``f32[n]`` and their leaves ``int32[n]`` (for :func:`update`)."""
    if buffer.mode == "rows" and algo != buffer.algo:
        raise ValueError(f"a rows-mode buffer filled for {buffer.algo!r} cannot serve {algo!r}")
    tree = pri.tree
    leaves = tree_find(tree, stratified_masses(key, n, tree_total(tree)))
    weights = importance_weights(tree_leaves(tree, leaves), tree_min(tree), beta)
    batch = rows_at(buffer, leaves, pri.leaves_per_slot, rm, algo, shaping_gamma)
    return batch, weights, leaves


def update(pri: Priorities, leaves: jax.Array, td_abs: jax.Array, alpha, eps) -> Priorities:
    """New priorities ``|TD| + eps`` for the sampled ``leaves``."""
    p = jnp.reshape(jnp.abs(td_abs), (-1,)).astype(jnp.float32) + eps
    tree = tree_set(pri.tree, leaves, jnp.power(p, alpha))
    return pri.replace(tree=tree, max_priority=jnp.maximum(pri.max_priority, jnp.max(p)))


def spread(pri: Priorities, alpha: float) -> dict:
    """The spread of the stored rows' priorities ``p`` (leaves holding ``p^alpha > 0``):
    ``priority_mean``, ``priority_std``, ``priority_min``, ``priority_max`` (NaN while nothing
    is stored; with ``alpha = 0`` the leaves themselves, as ``p`` cannot be recovered). One
    pass over the leaves, for a once-per-chunk diagnostic."""
    leaves = tree_leaves(pri.tree)
    stored = leaves > 0
    p = jnp.where(stored, leaves, 1.0)
    if alpha > 0:
        p = jnp.power(p, jnp.float32(1.0 / alpha))
    n = jnp.sum(stored)
    mean = jnp.sum(jnp.where(stored, p, 0.0)) / jnp.maximum(n, 1)
    var = jnp.sum(jnp.where(stored, jnp.square(p - mean), 0.0)) / jnp.maximum(n, 1)
    none = n == 0
    nan = jnp.float32(jnp.nan)
    return {"priority_mean": jnp.where(none, nan, mean),
            "priority_std": jnp.where(none, nan, jnp.sqrt(var)),
            "priority_min": jnp.where(none, nan, jnp.min(jnp.where(stored, p, jnp.inf))),
            "priority_max": jnp.where(none, nan, jnp.max(jnp.where(stored, p, -jnp.inf)))}
