"""Prioritized replay: the sum tree, proportional (stratified) sampling, importance-sampling
weights as Baselines computes them, and one priority per stored (step, RM state) pair under
CRM in both replay modes (only valid pairs drawn, new rows at the max priority)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.experience import prioritized as per
from rmjax.experience import replay
import test_replay
from test_replay import U, _add_steps, _make, _truth_table, _valid_table, synthetic_steps, \
    tiny_rm


def _numpy_tree(leaves: np.ndarray, capacity: int):
    """Reference sums and minima of a heap over ``leaves`` (padded with zeros)."""
    sums = np.zeros(2 * capacity, np.float64)
    mins = np.full(2 * capacity, np.inf)
    sums[capacity:capacity + len(leaves)] = leaves
    mins[capacity:capacity + len(leaves)] = np.where(leaves > 0, leaves, np.inf)
    for i in range(capacity - 1, 0, -1):
        sums[i] = sums[2 * i] + sums[2 * i + 1]
        mins[i] = min(mins[2 * i], mins[2 * i + 1])
    return sums, mins


_set = jax.jit(per.tree_set)
_find = jax.jit(per.tree_find)


def test_tree_sums_minima_and_batched_updates():
    rng = np.random.default_rng(0)
    tree = per.tree_init(13)
    assert tree.capacity == 16 and tree.depth == 4 and tree.num_leaves == 13
    want = np.zeros(13)
    for _ in range(6):
        idx = rng.integers(0, 13, size=7)
        vals = rng.uniform(0, 3, size=7) * (rng.uniform(size=7) > 0.2)  # some zeros
        # duplicates get one value (the tree's contract); a masked-out entry writes nothing
        vals = np.array([vals[list(idx).index(i)] for i in idx], np.float32)
        write = rng.uniform(size=7) > 0.25
        tree = _set(tree, jnp.asarray(idx), jnp.asarray(vals), jnp.asarray(write))
        for i, v, w in zip(idx, vals, write):
            if w:
                want[i] = v
        sums, mins = _numpy_tree(want, 16)
        np.testing.assert_allclose(np.asarray(tree.sums)[1:], sums[1:], rtol=1e-5)
        np.testing.assert_array_equal(np.asarray(tree.mins)[1:], mins[1:].astype(np.float32))
        np.testing.assert_allclose(np.asarray(per.tree_leaves(tree)), want, rtol=1e-6)
        assert float(tree.sums[0]) == 0 and np.isinf(float(tree.mins[0]))
    one = _set(per.tree_init(1), jnp.array([0]), jnp.array([2.5]))
    assert one.depth == 0 and float(per.tree_total(one)) == 2.5 == float(per.tree_min(one))


def test_tree_find_prefix_sums_and_never_an_empty_leaf():
    tree = _set(per.tree_init(6), jnp.arange(6), jnp.array([1.0, 0.0, 2.0, 3.0, 0.0, 0.0]))
    masses = jnp.array([0.0, 0.999, 1.0, 2.9, 3.0, 5.99, 6.0, 7.5])
    np.testing.assert_array_equal(np.asarray(_find(tree, masses)), [0, 0, 2, 2, 3, 3, 3, 3])
    empty = per.tree_init(5)
    assert int(_find(empty, jnp.array([0.0]))[0]) == 0
    assert np.isinf(float(per.tree_min(empty))) and float(per.tree_total(empty)) == 0


def test_sampling_is_proportional_to_priority():
    rng = np.random.default_rng(1)
    priorities = rng.uniform(0.05, 2.0, size=37) * (rng.uniform(size=37) > 0.3)
    alpha = 0.6
    tree = _set(per.tree_init(37), jnp.arange(37), jnp.asarray(priorities ** alpha, jnp.float32))
    n = 4096

    @jax.jit
    def draw(key):
        return per.tree_find(tree, per.stratified_masses(key, n, per.tree_total(tree)))

    leaves = np.concatenate([np.asarray(draw(k)) for k in jax.random.split(jax.random.PRNGKey(3), 10)])
    total = len(leaves)
    p = priorities ** alpha / np.sum(priorities ** alpha)
    counts = np.bincount(leaves, minlength=37)
    assert counts[p == 0].sum() == 0  # empty leaves are never drawn
    # Stratified draws vary less than independent ones: the binomial bound is conservative.
    sigma = np.sqrt(total * p * (1 - p))
    assert np.all(np.abs(counts - total * p) <= 5 * sigma + 1), (counts, total * p)


def test_importance_weights_as_baselines():
    rng = np.random.default_rng(2)
    prio = rng.uniform(0.1, 3.0, size=9)
    alpha, beta = 0.7, 0.55
    leaves = prio ** alpha
    tree = _set(per.tree_init(9), jnp.arange(9), jnp.asarray(leaves, jnp.float32))
    idx = np.array([0, 3, 3, 8, 5])
    got = per.importance_weights(per.tree_leaves(tree, jnp.asarray(idx)), per.tree_min(tree), beta)
    # Baselines' PrioritizedReplayBuffer.sample: (N P(i))^-beta / (N P_min)^-beta
    N, P = len(prio), leaves / leaves.sum()
    want = (N * P[idx]) ** -beta / (N * P.min()) ** -beta
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5)
    assert np.all(np.asarray(got) <= 1.0 + 1e-6)
    assert float(per.importance_weights(jnp.float32(0.0), jnp.float32(np.inf), beta)) == 0.0


def test_beta_anneals_linearly_to_one():
    cfg = per.PriorityConfig(alpha=0.6, beta0=0.4, eps=1e-6, beta_steps=1000)
    np.testing.assert_allclose([float(cfg.beta(t)) for t in (0, 250, 1000, 5000)],
                               [0.4, 0.55, 1.0, 1.0], rtol=1e-6)
    for bad in ({"alpha": -1.0}, {"beta0": 1.5}, {"eps": 0.0}):
        with pytest.raises(ValueError):
            per.PriorityConfig(**bad)


# -- priorities of a CRM replay, per (step, RM state) pair ---------------------------------------
@functools.partial(jax.jit, static_argnames=("n", "algo"))
def _sample(pri, buf, key, rm, n, algo, beta=0.5):
    return per.sample(pri, buf, key, n, rm, algo, beta)


_add_pri = jax.jit(per.add_steps)
_update = jax.jit(per.update)


def _fill(mode, capacity, chunks, rm, algo="crm", reachable_only=True):
    buf = _make(rm, mode, capacity, algo, reachable_only)
    pri = per.init(buf, U, algo)
    for t, c, a, _ in chunks:
        pri = _add_pri(pri, buf, t, 0.6)  # before the add: where the rows go
        buf = _add_steps(buf, t, c, a, rm)
    return buf, pri


def _pair_of_leaf(buf, pri):
    """(step id, RM state) held by every leaf (rows: from the stored row)."""
    if pri.leaves_per_slot == U:
        ids = np.asarray(buf.data["obs_env"][:, 0]).astype(int)
        return {(s * U + u): (ids[s], u) for s in range(buf.slots) for u in range(U)}
    data = buf.data if buf.mode == "ground" else buf.data._asdict()  # ground CPB: one leaf
    ids = np.asarray(data["obs_env"][:, 0]).astype(int)
    us = np.asarray(data["rm_state"])
    return {i: (ids[i], us[i]) for i in range(buf.slots)}


@pytest.mark.parametrize("wrap", [False, True])
@pytest.mark.parametrize("mode", ["ground", "rows"])
def test_crm_priorities_cover_exactly_the_stored_valid_pairs(mode, wrap):
    rm = tiny_rm()
    capacity = 10 if wrap else 12
    chunks = [synthetic_steps(rm, s) for s in (0, 4, 8)]  # 12 steps, ids 0..11
    valid = _valid_table(chunks)
    pairs = list(zip(*np.nonzero(valid)))
    held = {"ground": [(i, u) for i, u in pairs if i >= 12 - capacity],
            "rows": pairs[-U * capacity:]}[mode]
    buf, pri = _fill(mode, capacity, chunks, rm)
    assert pri.leaves_per_slot == (U if mode == "ground" else 1)
    assert pri.tree.num_leaves == capacity * U
    leaves = np.asarray(per.tree_leaves(pri.tree))
    owner = _pair_of_leaf(buf, pri)
    positive = sorted(owner[i] for i in np.flatnonzero(leaves > 0))
    assert positive == sorted((int(i), int(u)) for i, u in held)  # one leaf per pair
    np.testing.assert_allclose(leaves[leaves > 0], 1.0)  # new rows: max priority (1)^alpha

    # Give every pair its own priority; draws must follow them, over valid pairs only.
    rng = np.random.default_rng(4)
    live = np.flatnonzero(leaves > 0)
    prio = rng.uniform(0.1, 2.0, size=len(live)).astype(np.float32)
    pri = _update(pri, jnp.asarray(live), jnp.asarray(prio - 1e-6), 0.6, 1e-6)
    n = 8192
    batch, weights, drawn = _sample(pri, buf, jax.random.PRNGKey(5), rm, n=n, algo="crm")
    drawn = np.asarray(drawn)
    table, _ = _truth_table(rm, chunks)
    ids, us = np.asarray(batch.obs_env[:, 0]).astype(int), np.asarray(batch.rm_state)
    assert all(owner[leaf] == (i, u) for leaf, i, u in zip(drawn, ids, us))
    assert set(zip(ids.tolist(), us.tolist())) <= set((int(i), int(u)) for i, u in held)
    np.testing.assert_allclose(np.asarray(batch.reward), np.asarray(table.reward)[ids, us],
                               rtol=1e-6, atol=1e-7)
    p = prio ** 0.6 / np.sum(prio ** 0.6)
    counts = np.array([np.sum(drawn == leaf) for leaf in live])
    assert np.all(np.abs(counts - n * p) <= 5 * np.sqrt(n * p * (1 - p)) + 1)
    w_want = (prio[np.searchsorted(live, drawn)] ** 0.6 / np.min(prio ** 0.6)) ** -0.5
    np.testing.assert_allclose(np.asarray(weights), w_want, rtol=1e-4)
    assert float(pri.max_priority) == pytest.approx(float(prio.max()), rel=1e-5)

    # New steps enter at the max priority so far; their invalid pairs stay at 0.
    more = synthetic_steps(rm, 12, batch_shape=(2,))
    pri2 = _add_pri(pri, buf, more[0], 0.6)
    buf2 = _add_steps(buf, *more[:3], rm)
    leaves2 = np.asarray(per.tree_leaves(pri2.tree))
    owner2 = _pair_of_leaf(buf2, pri2)
    new_valid = {(12 + k, u) for k in range(2) for u in range(U)
                 if np.asarray(more[0]["crm_valid"])[k, u]}
    new_leaves = [i for i, pair in owner2.items() if pair[0] >= 12 and leaves2[i] > 0]
    assert {owner2[i] for i in new_leaves} == new_valid
    np.testing.assert_allclose(leaves2[new_leaves], float(prio.max()) ** 0.6, rtol=1e-5)


def test_ground_crm_without_the_filter_and_cpb_keep_one_leaf_per_pair_or_step():
    rm = tiny_rm()
    chunks = [synthetic_steps(rm, s) for s in (0, 4)]
    buf, pri = _fill("ground", 8, chunks, rm, reachable_only=False)
    assert np.all(np.asarray(per.tree_leaves(pri.tree)) == 1.0)  # all 8 x U pairs
    _, real = _truth_table(rm, chunks)
    for mode in replay.MODES:
        buf, pri = _fill(mode, 8, chunks, rm, algo="cpb")
        assert pri.leaves_per_slot == 1 and pri.tree.num_leaves == 8
        batch, w, _ = _sample(pri, buf, jax.random.PRNGKey(6), rm, n=64, algo="cpb")
        ids = np.asarray(batch.obs_env[:, 0]).astype(int)
        np.testing.assert_array_equal(np.asarray(batch.rm_state), np.asarray(real.rm_state)[ids])
        np.testing.assert_allclose(np.asarray(w), 1.0)


# -- a host environment's dropped steps (a failed worker: no real transition) ------------------
def _with_dropped(chunk, dropped):
    """``chunk`` with the steps at flat positions ``dropped`` marked as the host task marks a
    dropped step: no valid counterfactual row."""
    t, c, a, r = chunk
    valid = np.asarray(t["crm_valid"]).copy()
    shape = valid.shape
    valid = valid.reshape(-1, U)
    valid[list(dropped)] = False
    return dict(t, crm_valid=jnp.asarray(valid.reshape(shape))), c, a, r


@pytest.mark.parametrize("algo,reachable_only", [("cpb", True), ("crm", True), ("crm", False)])
@pytest.mark.parametrize("mode", ["ground", "rows"])
def test_dropped_steps_are_neither_stored_nor_given_priority(mode, algo, reachable_only):
    rm = tiny_rm()
    chunks = [_with_dropped(synthetic_steps(rm, 0), [1]),
              _with_dropped(synthetic_steps(rm, 4), [0, 3])]  # ids 1, 4 and 7 dropped
    buf, pri = _fill(mode, 16, chunks, rm, algo=algo, reachable_only=reachable_only)
    real_ids = [i for i in range(8) if i not in (1, 4, 7)]
    data = buf.data["obs_env"] if mode == "ground" else buf.data.obs_env
    stored = np.asarray(data[: int(buf.size), 0]).astype(int)
    assert sorted(set(stored.tolist())) == real_ids
    leaves = np.asarray(per.tree_leaves(pri.tree))
    owner = _pair_of_leaf(buf, pri)
    live_ids = {owner[i][0] for i in np.flatnonzero(leaves > 0)}
    assert live_ids == set(real_ids)  # priority exactly where a real step's rows are
    if not (algo == "crm" and mode == "rows"):  # one slot per real step
        assert int(buf.size) == len(real_ids)
    batch, _, _ = _sample(pri, buf, jax.random.PRNGKey(7), rm, n=256, algo=algo)
    assert set(np.asarray(batch.obs_env[:, 0]).astype(int).tolist()) <= set(real_ids)
    plain = test_replay._sample(buf, jax.random.PRNGKey(8), rm, n=256, algo=algo)
    assert set(np.asarray(plain.obs_env[:, 0]).astype(int).tolist()) <= set(real_ids)


@pytest.mark.parametrize("algo", ["cpb", "crm", "rs"])
def test_online_rows_of_dropped_steps_have_weight_zero(algo):
    """What the online and on-policy drivers give the learner with each step's rows
    (rmjax.experience.Experience.row_weights): 0 on a dropped step's rows, 1 elsewhere."""
    from rmjax import experience

    rm = tiny_rm()
    t, c, a, r = _with_dropped(synthetic_steps(rm, 0), [1, 2])
    exp = experience.make(algo, experience.run_rm(rm, 0.9), obs_kind="index", gamma=0.9)
    w = np.asarray(exp.row_weights(t))
    lead = np.asarray(t["crm_valid"]).shape[:-1]
    real = np.ones(int(np.prod(lead)))
    real[[1, 2]] = 0
    real = real.reshape(lead)
    want = np.broadcast_to(real[..., None], lead + (U,)) if algo == "crm" else real
    np.testing.assert_array_equal(w, want)
    rows = jax.vmap(jax.vmap(exp.step_rows))(t, c, a, r) if len(lead) == 2 else \
        jax.vmap(exp.step_rows)(t, c, a, r)
    assert np.shape(rows.reward) == w.shape
    assert exp.row_weights({k: v for k, v in t.items() if k != "crm_valid"}) is None
