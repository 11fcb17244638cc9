"""Replay buffers for CPB and CRM: a ring buffer pytree sampled uniformly inside jit.

Two storage modes draw from the same distribution: ``rows`` stores the rows a learner trains
on (under CRM a step's U counterfactual rows, as the original code), ``ground`` stores each
ground transition once and rebuilds a row at sample time for a uniformly drawn RM state
(:func:`~rmjax.experience.rows.ground_rows`; 1/U of the memory). Under CRM only reachable
counterfactual rows are kept by default, as the original. :class:`ReplayConfig` counts sizes
per real transition (the original's ``U * capacity`` and ``U * batch``) unless
``scale_with_rm_states=False``; :func:`effective_sizes` gives them. ``sample`` can apply RS
shaping and returns stored row tags. Prioritized replay: :mod:`rmjax.experience.prioritized`.
Why the modes agree, the reachable-row sampling and the size rules: docs/learners.md,
"Module notes: replay".
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rmjax.experience.algorithms import BASES
from rmjax.experience.rows import (TAGS, VALID, Batch, counterfactual_rows, crm_rows_kept,
                                   ground_rows, real_row, real_steps, shape_rewards)
from rmjax.rm.compiled import CompiledRM

MODES = ("rows", "ground")
ALGOS = BASES  # the rows layouts: the real row (cpb) or every RM state's (crm)
GROUND_FIELDS = ("obs_env", "action", "next_obs_env", "label", "features", "env_terminated",
                 "rm_state")
# ground fields: VALID (with crm_reachable_only: bool[U] valid counterfactual rows) and TAGS
# (row tags, see the module doc), both named in rmjax.experience.rows


@dataclasses.dataclass(frozen=True)
class ReplayConfig:
    """Replay settings. ``capacity`` and ``batch_size`` count real transitions (see module doc)."""

    mode: str = "ground"
    capacity: int = 1_000_000
    batch_size: int = 64
    scale_with_rm_states: bool = True
    crm_reachable_only: bool = True  # CRM: keep only reachable counterfactual rows (module doc)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"replay mode must be one of {MODES}, got {self.mode!r}")


def effective_sizes(config: ReplayConfig, num_rm_states: int, algo: str) -> dict[str, int]:
    """``capacity_steps`` (environment steps held), ``slots`` (stored rows: ``U *`` steps in
    ``rows`` mode under CRM, else steps), ``batch_size`` (rows per sampled batch), and
    ``rows_per_step`` (rows stored per environment step)."""
    _check_algo(algo)
    U = num_rm_states
    if algo == "crm":
        if config.scale_with_rm_states:
            steps, batch = config.capacity, U * config.batch_size
        else:
            steps, batch = max(1, config.capacity // U), config.batch_size
    else:
        steps, batch = config.capacity, config.batch_size
    rows_per_step = U if (config.mode == "rows" and algo == "crm") else 1
    return {"capacity_steps": int(steps), "slots": int(steps * rows_per_step),
            "batch_size": int(batch), "rows_per_step": int(rows_per_step)}


@struct.dataclass
class ReplayBuffer:
    data: Any  # Batch (rows mode) or dict of GROUND_FIELDS (ground mode), leaves [slots, ...]
    index: jax.Array  # int32: next slot to write
    size: jax.Array  # int32: filled slots
    mode: str = struct.field(pytree_node=False, default="ground")
    algo: str = struct.field(pytree_node=False, default="crm")
    rows_per_step: int = struct.field(pytree_node=False, default=1)  # at most, in rows mode
    crm_reachable_only: bool = struct.field(pytree_node=False, default=True)

    @property
    def slots(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[0]

    @property
    def capacity_steps(self) -> int:
        return self.slots // self.rows_per_step


def _check_algo(algo: str) -> None:
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {ALGOS}, got {algo!r}")


def _zeros(slots: int, example) -> jax.Array:
    example = jnp.asarray(example) if not hasattr(example, "dtype") else example
    return jnp.zeros((slots,) + tuple(example.shape), example.dtype)


def init(mode: str, capacity: int, example_transition: dict, rm: CompiledRM, *,
         example_action, algo: str = "crm", crm_reachable_only: bool = True,
         tags_example=None) -> ReplayBuffer:
    """Empty buffer holding ``capacity`` environment steps.

    ``example_transition`` is one step's ``info["transition"]`` (no batch axes; arrays or
    ``jax.ShapeDtypeStruct``), ``example_action`` one action. ``algo`` fixes what ``rows``
    mode stores (U counterfactual rows for ``crm``, the real row for ``cpb``); a ``ground``
    buffer serves both (a ground buffer with row tags serves the ``algo`` it was made for).
    ``crm_reachable_only``: see the module doc. ``tags_example``: one row's tags (a pytree,
    no batch axes), or ``None`` for none (module doc).
    """
    if mode not in MODES:
        raise ValueError(f"replay mode must be one of {MODES}, got {mode!r}")
    _check_algo(algo)
    t = example_transition
    if mode == "ground":
        fields = GROUND_FIELDS + ((VALID,) if crm_reachable_only else ())
        data = {k: _zeros(capacity, example_action if k == "action" else t[k]) for k in fields}
        if tags_example is not None:
            per_state = (rm.num_states,) if algo == "crm" else ()
            data[TAGS] = jax.tree.map(
                lambda e: _zeros(capacity, jax.ShapeDtypeStruct(per_state + tuple(e.shape),
                                                                e.dtype)), tags_example)
        rows_per_step = 1
    else:
        rows_per_step = rm.num_states if algo == "crm" else 1
        slots = capacity * rows_per_step
        f32 = jax.ShapeDtypeStruct((), jnp.float32)
        i32 = jax.ShapeDtypeStruct((), jnp.int32)
        data = Batch(
            obs_env=_zeros(slots, t["obs_env"]),
            rm_state=_zeros(slots, i32),
            action=_zeros(slots, example_action),
            reward=_zeros(slots, f32),
            next_obs_env=_zeros(slots, t["next_obs_env"]),
            next_rm_state=_zeros(slots, i32),
            terminal=_zeros(slots, jax.ShapeDtypeStruct((), jnp.bool_)),
            tags=(None if tags_example is None
                  else jax.tree.map(lambda e: _zeros(slots, e), tags_example)),
        )
    return ReplayBuffer(data=data, index=jnp.int32(0), size=jnp.int32(0), mode=mode, algo=algo,
                        rows_per_step=rows_per_step, crm_reachable_only=crm_reachable_only)


def from_config(config: ReplayConfig, algo: str, example_transition: dict,
                example_action, rm: CompiledRM, tags_example=None) -> tuple[ReplayBuffer, int]:
    """``init`` with :func:`effective_sizes`; returns the buffer and the batch size to sample."""
    sizes = effective_sizes(config, rm.num_states, algo)
    buf = init(config.mode, sizes["capacity_steps"], example_transition, rm,
               example_action=example_action, algo=algo,
               crm_reachable_only=config.crm_reachable_only, tags_example=tags_example)
    return buf, sizes["batch_size"]


def add(buffer: ReplayBuffer, rows, keep: jax.Array | None = None) -> ReplayBuffer:
    """Write ``rows`` (same structure as ``buffer.data``, leading size n <= slots) at the ring
    position; n must be a fixed (static) size per call. With ``keep`` (bool[n]) only the kept
    rows are written, contiguously and in order."""
    n = jax.tree.leaves(rows)[0].shape[0]
    slots = buffer.slots
    if n > slots:
        raise ValueError(f"adding {n} rows to a buffer of {slots} slots")
    if keep is None:
        offsets, count = jnp.arange(n, dtype=jnp.int32), n
    else:
        offsets = jnp.cumsum(keep.astype(jnp.int32)) - 1
        count = jnp.sum(keep.astype(jnp.int32))
    idx = (buffer.index + offsets) % slots
    if keep is not None:
        idx = jnp.where(keep, idx, slots)  # out of range: dropped
    data = jax.tree.map(lambda d, r: d.at[idx].set(r.astype(d.dtype), mode="drop"),
                        buffer.data, rows)
    return buffer.replace(data=data, index=((buffer.index + count) % slots).astype(jnp.int32),
                          size=jnp.minimum(buffer.size + count, slots).astype(jnp.int32))


def _flatten_steps(tree, batch_shape: tuple[int, ...]):
    k = len(batch_shape)
    n = int(np.prod(batch_shape)) if batch_shape else 1
    return jax.tree.map(lambda x: jnp.reshape(x, (n,) + jnp.shape(x)[k:]), tree)


def has_tags(buffer: ReplayBuffer) -> bool:
    """Whether ``buffer`` stores row tags (module doc)."""
    return (TAGS in buffer.data) if buffer.mode == "ground" else (buffer.data.tags is not None)


def add_steps(buffer: ReplayBuffer, transitions: dict, crm: dict, actions: jax.Array,
              rm: CompiledRM, tags=None) -> ReplayBuffer:
    """Store a batch of environment steps recorded by the product wrapper.

    ``transitions`` = ``info["transition"]``, ``crm`` = ``info["crm"]``, ``actions`` the actions
    taken, all with the same leading batch axes (e.g. ``[K, num_envs]``; any number, taken
    from ``transitions["label"]``'s shape). Rows are written step-major (step ``i``'s U
    counterfactual rows are contiguous). ``tags`` (a buffer made with ``tags_example``): the
    rows' tags with the same leading axes, plus a trailing ``[U]`` axis (one per RM state)
    when the buffer serves ``crm``.
    """
    if has_tags(buffer) != (tags is not None):
        raise ValueError("row tags must be given exactly when the buffer was made with them")
    batch_shape = tuple(jnp.shape(transitions["label"]))
    t = _flatten_steps(transitions, batch_shape)
    c = _flatten_steps(crm, batch_shape)
    a = _flatten_steps(actions, batch_shape)
    g = None if tags is None else _flatten_steps(tags, batch_shape)
    real = real_steps(t)
    if buffer.mode == "ground":
        rows = {k: (a if k == "action" else t[k]) for k in buffer.data if k != TAGS}
        if g is not None:
            rows[TAGS] = g
        return add(buffer, rows, real)
    if buffer.algo == "crm":
        rows = jax.vmap(counterfactual_rows)(t, c, a)._replace(tags=g)  # [n, U, ...]
        rows = jax.tree.map(lambda x: jnp.reshape(x, (-1,) + x.shape[2:]), rows)
        return add(buffer, rows, crm_rows_kept(t, real, buffer.crm_reachable_only))
    reward = rm.step(t["rm_state"], t["label"], t["features"]).reward
    return add(buffer, real_row(t, a, reward)._replace(tags=g), real)


def uses_row_index(buffer: ReplayBuffer, algo: str) -> bool:
    """Whether ``sample(buffer, ..., algo)`` draws through :func:`row_index`."""
    return buffer.mode == "ground" and algo == "crm" and buffer.crm_reachable_only


def row_index(buffer: ReplayBuffer) -> jax.Array:
    """Ground mode with ``crm_reachable_only``: int32[slots], the number of valid CRM rows in
    the filled slots up to and including each slot. Compute it once when drawing several
    batches from one buffer state (``sample(..., index=...)``)."""
    filled = jnp.arange(buffer.slots) < buffer.size
    per_step = jnp.where(filled, jnp.sum(buffer.data[VALID], axis=-1, dtype=jnp.int32), 0)
    return jnp.cumsum(per_step, dtype=jnp.int32)


def num_rows(buffer: ReplayBuffer, rm: CompiledRM, algo: str, *,
             index: jax.Array | None = None) -> jax.Array:
    """Rows the buffer holds as the rows layout counts them (Baselines' ``memory.nb_entries``)."""
    if buffer.mode == "rows" or algo == "cpb":
        return buffer.size
    if not buffer.crm_reachable_only:
        return buffer.size * rm.num_states
    return (row_index(buffer) if index is None else index)[-1]


def _valid_pairs(buffer: ReplayBuffer, key: jax.Array, n: int, index: jax.Array):
    """``n`` (slot, RM state) pairs uniform over the valid pairs of the filled slots."""
    total = jnp.maximum(index[-1], 1)
    r = jax.random.randint(key, (n,), 0, total, dtype=jnp.int32)
    slot = jnp.searchsorted(index, r, side="right").astype(jnp.int32)
    slot = jnp.minimum(slot, buffer.slots - 1)  # only an empty buffer reaches past the end
    valid = buffer.data[VALID][slot]  # [n, U]
    rank = r - (index[slot] - jnp.sum(valid, axis=-1, dtype=jnp.int32))  # among slot's valid
    u = jnp.argmax(jnp.cumsum(valid, axis=-1, dtype=jnp.int32) > rank[:, None], axis=-1)
    return slot, u.astype(jnp.int32)


def sample(buffer: ReplayBuffer, key: jax.Array, n: int, rm: CompiledRM, algo: str, *,
           shaping_gamma: float | jax.Array | None = None,
           index: jax.Array | None = None) -> Batch:
    """``n`` rows drawn uniformly with replacement (``n`` static). See the module doc.
    ``index``: :func:`row_index` of this buffer state (computed here when needed and absent)."""
    _check_algo(algo)
    if buffer.mode == "rows" and algo != buffer.algo:
        raise ValueError(f"a rows-mode buffer filled for {buffer.algo!r} cannot serve "
                         f"{algo!r}; use ground mode to share one buffer")
    k_idx, k_u = jax.random.split(key)
    if uses_row_index(buffer, algo):
        idx, u = _valid_pairs(buffer, k_idx, n, row_index(buffer) if index is None else index)
    else:
        idx = jax.random.randint(k_idx, (n,), 0, jnp.maximum(buffer.size, 1))
        u = None
    if buffer.mode == "rows":
        batch = jax.tree.map(lambda d: d[idx], buffer.data)
    else:
        g = jax.tree.map(lambda d: d[idx], buffer.data)
        if algo == "cpb":
            u = g["rm_state"]
        elif u is None:
            u = jax.random.randint(k_u, (n,), 0, rm.num_states, dtype=jnp.int32)
        batch = ground_rows(rm, u, g, counterfactual=buffer.algo == "crm")
    if shaping_gamma is not None:
        batch = shape_rewards(batch, rm.potential, shaping_gamma)
    return batch
