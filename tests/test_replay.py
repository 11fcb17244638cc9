"""Replay: ring semantics, sizes, and equal sampling distributions of the CRM storage modes."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.experience import replay
from rmjax.experience.rows import counterfactual_rows, real_row
from rmjax.rm.compiled import CompiledRM

U, P, F, O, A = 3, 2, 1, 2, 2


def tiny_rm() -> CompiledRM:
    """3 non-terminal states over 2 propositions, terminal index 3; one reward feature."""
    L = 2 ** P
    nxt = np.array([[0, 1, 0, 2],  # state 0: bit0 -> 1, both bits -> 2
                    [1, 1, 2, 3],  # state 1: bit1 -> 2, both -> terminal
                    [2, 3, 3, 3],  # state 2: any bit -> terminal
                    [3, 3, 3, 3]], np.int32)
    rng = np.random.default_rng(0)
    const = rng.normal(size=(U + 1, L)).astype(np.float32)
    weights = rng.normal(size=(U + 1, L, F)).astype(np.float32)
    const[U], weights[U] = 0, 0
    falls = np.zeros((U + 1, L), bool)
    falls[2, 1] = True
    return CompiledRM(
        next_state=jnp.asarray(nxt), reward_const=jnp.asarray(const),
        reward_weights=jnp.asarray(weights), falls_off=jnp.asarray(falls),
        is_terminal=jnp.asarray([False, False, False, True]),
        potential=jnp.asarray([1.0, 2.0, 3.0, 0.0]), initial_states=jnp.asarray([0], jnp.int32),
        props=("a", "b"), state_names=("0", "1", "2"), feature_names=("control",))


@functools.partial(jax.jit, static_argnames=("batch_shape",))
def synthetic_steps(rm: CompiledRM, start_id, batch_shape=(2, 2), seed=0):
    """Transitions as the product wrapper records them; obs_env[..., 0] is a unique id."""
    n = int(np.prod(batch_shape))
    ks = jax.random.split(jax.random.PRNGKey(seed + start_id), 8)
    ids = (start_id + jnp.arange(n)).astype(jnp.float32).reshape(batch_shape)
    obs = jnp.stack([ids, jax.random.normal(ks[0], batch_shape)], -1)
    label = jax.random.randint(ks[1], batch_shape, 0, 2 ** P)
    features = jax.random.normal(ks[2], batch_shape + (F,))
    env_term = jax.random.bernoulli(ks[3], 0.2, batch_shape)
    rm_state = jax.random.randint(ks[4], batch_shape, 0, U)
    step = rm.step(rm_state, label, features)
    # The wrapper's reachability mask: from a previous label, or all states on a first step.
    prev_label = jax.random.randint(ks[6], (n,), 0, 2 ** P)
    first = jax.random.bernoulli(ks[7], 0.2, (n,))
    valid = (first[:, None] | jax.vmap(rm.reachable)(prev_label)).reshape(batch_shape + (U,))
    transition = {
        "obs_env": obs, "next_obs_env": obs + 0.5, "label": label, "features": features,
        "env_terminated": env_term, "truncated": jnp.zeros(batch_shape, bool),
        "terminated": step.done | env_term, "fell_off": step.fell_off, "rm_state": rm_state,
        "next_rm_state": step.next_state, "crm_valid": valid,
    }
    flat = lambda x: x.reshape((n,) + x.shape[len(batch_shape):])  # noqa: E731
    crm = jax.vmap(lambda lab, f: rm.step_all(lab, f)._asdict())(flat(label), flat(features))
    crm.pop("fell_off")
    crm = jax.tree.map(lambda x: x.reshape(batch_shape + x.shape[1:]), crm)
    actions = jax.random.uniform(ks[5], batch_shape + (A,), minval=-1, maxval=1)
    # The wrapper's real reward, computed as the wrapper does (one scalar step per env).
    reward = jax.vmap(lambda u, lab, f: rm.step(u, lab, f).reward)(
        flat(rm_state), flat(label), flat(features)).reshape(batch_shape)
    return transition, crm, actions, reward


def _example(rm):
    t, _, a, _ = synthetic_steps(rm, 0, batch_shape=(1,))
    return jax.tree.map(lambda x: x[0], t), a[0]


def _make(rm, mode, capacity, algo, reachable_only=True):
    ex_t, ex_a = _example(rm)
    return replay.init(mode, capacity, ex_t, rm, example_action=ex_a, algo=algo,
                       crm_reachable_only=reachable_only)


@functools.partial(jax.jit, static_argnames=("n", "algo"))
def _sample(buf, key, rm, n, algo):
    return replay.sample(buf, key, n, rm, algo)


_num_rows = jax.jit(replay.num_rows, static_argnums=2)


_add_steps = jax.jit(replay.add_steps)


def _truth_table(rm, chunks):
    """Every counterfactual row as numpy arrays ``[id, u, ...]`` and every real row ``[id, ...]``
    (ids are ``0..N-1`` in chunk order)."""
    flat = lambda x: np.asarray(x).reshape((-1,) + np.shape(x)[2:])  # noqa: E731
    cf, real = [], []
    for t, c, a, r in chunks:
        t, c, a, r = (jax.tree.map(flat, x) for x in (t, c, a, r))
        cf.append(jax.vmap(counterfactual_rows)(t, c, a))
        real.append(real_row(t, a, r))
    cat = lambda *xs: np.concatenate([np.asarray(x) for x in xs])  # noqa: E731
    cf, real = jax.tree.map(cat, *cf), jax.tree.map(cat, *real)
    assert (cf.obs_env[:, 0, 0] == np.arange(len(cf.reward))).all()
    return cf, real


def _valid_table(chunks):
    """bool[N, U]: the wrapper's validity mask of every step (ids in chunk order)."""
    return np.concatenate([np.asarray(t["crm_valid"]).reshape(-1, U) for t, _, _, _ in chunks])


def _assert_rows_equal(batch, want):
    """Integers and booleans exactly; floats to 1 ulp-ish (XLA may fuse c + w*f into an FMA
    in one program and not in another)."""
    for name, got in batch._asdict().items():
        exp = getattr(want, name)
        if exp is None and got is None:  # no row tags
            continue
        if np.issubdtype(exp.dtype, np.floating):
            np.testing.assert_allclose(np.asarray(got), exp, rtol=1e-6, atol=1e-7, err_msg=name)
        else:
            np.testing.assert_array_equal(np.asarray(got), exp, err_msg=name)


def _ids(batch):
    return np.asarray(batch.obs_env[:, 0]).astype(int)


def test_ring_wraps_and_size_saturates():
    rm = tiny_rm()
    buf = _make(rm, "ground", 6, "crm")
    assert buf.slots == 6 and buf.capacity_steps == 6
    ids_in = []
    for start in (0, 4, 8):  # 3 adds of 4 steps into 6 slots
        t, c, a, _ = synthetic_steps(rm, start)
        buf = _add_steps(buf, t, c, a, rm)
        ids_in.append(int(buf.size))
    assert ids_in == [4, 6, 6] and int(buf.index) == 12 % 6
    np.testing.assert_array_equal(np.sort(np.asarray(buf.data["obs_env"][:, 0])),
                                  [6, 7, 8, 9, 10, 11])
    rows = _make(rm, "rows", 6, "crm", reachable_only=False)
    assert rows.slots == 6 * U and rows.rows_per_step == U
    for start in (0, 4, 8):
        t, c, a, _ = synthetic_steps(rm, start)
        rows = _add_steps(rows, t, c, a, rm)
    assert int(rows.size) == 18 and int(rows.index) == (12 * U) % 18
    ids = np.asarray(rows.data.obs_env[:, 0]).reshape(6, U)
    assert (ids == ids[:, :1]).all()  # each step's U rows stay together
    np.testing.assert_array_equal(np.sort(ids[:, 0]), [6, 7, 8, 9, 10, 11])


def test_rows_mode_stores_only_reachable_rows_contiguously():
    rm = tiny_rm()
    chunks = [synthetic_steps(rm, s) for s in (0, 4, 8)]
    valid = _valid_table(chunks)
    assert 0 < valid.sum() < valid.size  # the synthetic masks drop some rows
    table, _ = _truth_table(rm, chunks)
    buf = _make(rm, "rows", 12, "crm")
    for t, c, a, _ in chunks:
        buf = _add_steps(buf, t, c, a, rm)
    n = int(valid.sum())
    assert int(buf.size) == n and int(buf.index) == n
    ids, us = np.nonzero(valid)  # step-major, as the original appends them
    stored = jax.tree.map(lambda x: np.asarray(x)[:n], buf.data)
    _assert_rows_equal(stored, jax.tree.map(lambda x: x[ids, us], table))


def test_sampling_stays_inside_filled_part():
    rm = tiny_rm()
    for reachable_only in (False, True):
        buf = _make(rm, "ground", 100, "crm", reachable_only)
        t, c, a, _ = synthetic_steps(rm, 0, batch_shape=(5,))
        buf = _add_steps(buf, t, c, a, rm)
        b = _sample(buf, jax.random.PRNGKey(0), rm, n=2000, algo="crm")
        ids, us = _ids(b), np.asarray(b.rm_state)
        assert set(ids.tolist()) == {0, 1, 2, 3, 4}
        valid = np.asarray(t["crm_valid"]) if reachable_only else np.ones((5, U), bool)
        assert set(zip(ids.tolist(), us.tolist())) == set(zip(*np.nonzero(valid)))


@pytest.mark.parametrize("reachable_only", [True, False])
@pytest.mark.parametrize("wrap", [False, True])
def test_crm_storage_modes_sample_the_same_rows(wrap, reachable_only):
    rm = tiny_rm()
    capacity = 10 if wrap else 12
    chunks = [synthetic_steps(rm, s) for s in (0, 4, 8)]  # 12 steps, ids 0..11
    valid = _valid_table(chunks) if reachable_only else np.ones((12, U), bool)
    pairs = list(zip(*np.nonzero(valid)))  # the rows the original stores, in order
    # What each layout holds: ground the last `capacity` steps' valid pairs, rows the last
    # U * capacity stored rows (the same until the ring wraps).
    held = {"ground": [(i, u) for i, u in pairs if i >= 12 - capacity],
            "rows": pairs[-U * capacity:]}
    if not wrap:
        assert held["ground"] == held["rows"] == pairs
    bufs = {m: _make(rm, m, capacity, "crm", reachable_only) for m in replay.MODES}
    for t, c, a, _ in chunks:
        bufs = {m: _add_steps(b, t, c, a, rm) for m, b in bufs.items()}
    table, _ = _truth_table(rm, chunks)
    n = 24000
    for mode, buf in bufs.items():
        cells = held[mode]
        assert int(_num_rows(buf, rm, "crm")) == len(cells), mode
        batch = _sample(buf, jax.random.PRNGKey(1), rm, n=n, algo="crm")
        ids, us = _ids(batch), np.asarray(batch.rm_state)
        _assert_rows_equal(batch, jax.tree.map(lambda x: x[ids, us], table))
        counts = np.zeros((12, U), int)
        np.add.at(counts, (ids, us), 1)
        assert set(zip(*np.nonzero(counts))) == set(cells), mode
        counts = np.array([counts[cell] for cell in cells])
        expected = n / len(cells)
        chi2 = float(np.sum((counts - expected) ** 2 / expected))
        # dof = len(cells) - 1 <= 35; p(chi2 > 80) < 1e-6
        assert chi2 < 80, (mode, chi2)


def test_cpb_ground_sampling_returns_the_real_rows():
    rm = tiny_rm()
    chunks = [synthetic_steps(rm, s) for s in (0, 4)]
    _, real = _truth_table(rm, chunks)
    for mode in replay.MODES:
        buf = _make(rm, mode, 8, "cpb")
        for t, c, a, _ in chunks:
            buf = _add_steps(buf, t, c, a, rm)
        assert buf.slots == 8
        batch = _sample(buf, jax.random.PRNGKey(2), rm, n=400, algo="cpb")
        _assert_rows_equal(batch, jax.tree.map(lambda x: x[_ids(batch)], real))
        assert set(_ids(batch).tolist()) == set(range(8))


def test_rows_buffer_refuses_other_algo_and_shaping_flag():
    rm = tiny_rm()
    buf = _make(rm, "rows", 4, "crm")
    with pytest.raises(ValueError):
        replay.sample(buf, jax.random.PRNGKey(0), 8, rm, "cpb")
    t, c, a, _ = synthetic_steps(rm, 0)
    g = _add_steps(_make(rm, "ground", 4, "crm"), t, c, a, rm)
    sample = jax.jit(replay.sample, static_argnums=(2, 4), static_argnames=("shaping_gamma",))
    plain = sample(g, jax.random.PRNGKey(0), 64, rm, "crm")
    shaped = sample(g, jax.random.PRNGKey(0), 64, rm, "crm", shaping_gamma=0.9)
    phi = rm.potential
    want = plain.reward + 0.9 * jnp.where(plain.terminal, 0.0, phi[plain.next_rm_state]) \
        - phi[plain.rm_state]
    np.testing.assert_allclose(shaped.reward, want, rtol=1e-6)


def test_effective_sizes():
    cfg = replay.ReplayConfig(mode="rows", capacity=1000, batch_size=64)
    assert replay.effective_sizes(cfg, 4, "crm") == {
        "capacity_steps": 1000, "slots": 4000, "batch_size": 256, "rows_per_step": 4}
    assert replay.effective_sizes(cfg, 4, "cpb")["batch_size"] == 64
    unscaled = replay.ReplayConfig(mode="ground", capacity=1000, batch_size=64,
                                   scale_with_rm_states=False)
    assert replay.effective_sizes(unscaled, 4, "crm") == {
        "capacity_steps": 250, "slots": 250, "batch_size": 64, "rows_per_step": 1}
    rm = tiny_rm()
    ex_t, ex_a = _example(rm)
    buf, batch = replay.from_config(cfg, "crm", ex_t, ex_a, rm)
    assert buf.slots == 1000 * U and batch == 64 * U
