"""Exploration policies (rmjax.agents.exploration): schedules, exact distributions, their
validity for any finite Q, and that the samplers draw from them (fixed keys: deterministic)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.agents import exploration as ex

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings, strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

F32_MAX = float(np.finfo(np.float32).max)


# --- schedules -------------------------------------------------------------------------------


def test_schedules_exact_values():
    steps = jnp.array([0, 1, 5, 10, 20, -3])
    np.testing.assert_allclose(ex.constant(0.3)(steps), [0.3] * 6, rtol=1e-7)
    np.testing.assert_allclose(jax.vmap(ex.linear(1.0, 0.1, 10))(steps),
                               [1.0, 0.91, 0.55, 0.1, 0.1, 1.0], rtol=1e-6)
    np.testing.assert_allclose(ex.linear(1.0, 0.1, 0)(steps), [0.1] * 6, rtol=1e-7)
    # end + (start - end) * decay ** t
    np.testing.assert_allclose(jax.jit(ex.exponential(1.0, 0.1, 0.5))(steps),
                               [1.0, 0.55, 0.1 + 0.9 / 32, 0.1 + 0.9 / 1024,
                                0.1 + 0.9 / 2**20, 1.0], rtol=1e-6)
    assert float(ex.exponential(2.0, 1.0, 0.0)(0)) == 2.0
    assert float(ex.exponential(2.0, 1.0, 0.0)(1)) == 1.0
    assert ex.linear(1.0, 0.0, 4)(jnp.int32(2)).dtype == jnp.float32
    # From a config table, as TOML would give it; numbers are leaves (vmappable for sweeps).
    cfg = ex.ScheduleConfig(**{"kind": "linear", "start": 1.0, "end": 0.0, "steps_or_rate": 4})
    assert float(jax.jit(ex.make_schedule(cfg))(3)) == pytest.approx(0.25)
    assert float(ex.make_schedule(0.2)(7)) == pytest.approx(0.2)
    assert float(ex.make_schedule({"kind": "exponential", "start": 1.0, "end": 0.0,
                                   "steps_or_rate": 0.5})(3)) == pytest.approx(0.125)
    starts = jnp.array([1.0, 0.5])
    out = jax.vmap(lambda c: ex.make_schedule(c)(2))(
        ex.ScheduleConfig("linear", starts, jnp.zeros(2), jnp.full(2, 4.0)))
    np.testing.assert_allclose(out, [0.5, 0.25])


@pytest.mark.parametrize("table, match", [
    ({"kind": "cosine"}, "valid kinds: constant, linear, exponential"),
    ({"kind": "linear", "start": 1.0}, "needs steps_or_rate"),
    ({"kind": "exponential", "start": 1.0, "steps_or_rate": 1.5}, r"in \[0, 1\]"),
    ({"kind": "constant", "value": 1.0}, "valid fields: kind, start, end, steps_or_rate"),
])
def test_schedule_config_errors(table, match):
    with pytest.raises(ValueError, match=match):
        ex.make_schedule(table)


# --- exact distributions ---------------------------------------------------------------------


_PROBS = {
    "epsilon-greedy": jax.jit(ex.epsilon_greedy_probs),
    "softmax": jax.jit(ex.softmax_probs),
    "shifted-multinomial": jax.jit(ex.shifted_multinomial_probs),
}


def test_probs_exact_small_examples():
    q = jnp.array([1.0, 3.0, 3.0, 0.0])
    np.testing.assert_allclose(_PROBS["epsilon-greedy"](q, 0.2), [0.05, 0.45, 0.45, 0.05],
                               rtol=1e-6)
    np.testing.assert_allclose(ex.greedy_probs(q), [0, 0.5, 0.5, 0])
    np.testing.assert_allclose(_PROBS["epsilon-greedy"](q, 1.0), [0.25] * 4)
    # exp(Q / T) normalised: Q = T * log([1, 2, 4]) gives [1, 2, 4] / 7.
    np.testing.assert_allclose(_PROBS["softmax"](jnp.log(jnp.array([1.0, 2.0, 4.0])), 1.0),
                               np.array([1, 2, 4]) / 7, rtol=1e-6)
    np.testing.assert_allclose(_PROBS["softmax"](2.0 * jnp.log(jnp.array([1.0, 3.0])), 2.0),
                               [0.25, 0.75], rtol=1e-6)
    np.testing.assert_allclose(_PROBS["softmax"](jnp.array([5.0, 5.0]), 0.01), [0.5, 0.5])
    # Shifted multinomial: Q - min(baseline, min Q), normalised.
    q = jnp.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_allclose(_PROBS["shifted-multinomial"](q), np.array([0, 1, 2, 3]) / 6,
                               rtol=1e-6)
    np.testing.assert_allclose(_PROBS["shifted-multinomial"](q, 0.0),
                               np.array([1, 2, 3, 4]) / 10, rtol=1e-6)
    np.testing.assert_allclose(_PROBS["shifted-multinomial"](q, 5.0),  # baseline above min Q
                               np.array([0, 1, 2, 3]) / 6, rtol=1e-6)
    np.testing.assert_allclose(_PROBS["shifted-multinomial"](jnp.array([-3.0, -1.0, -2.0])),
                               np.array([0, 2, 1]) / 3, rtol=1e-6)
    np.testing.assert_allclose(_PROBS["shifted-multinomial"](jnp.full(3, -7.0)), [1 / 3] * 3)
    np.testing.assert_allclose(_PROBS["shifted-multinomial"](jnp.full(3, -7.0), -8.0),
                               [1 / 3] * 3)
    # Leading batch dims with one parameter per row.
    qb = jnp.stack([q, -q])
    np.testing.assert_allclose(_PROBS["shifted-multinomial"](qb, jnp.array([0.0, -5.0])),
                               [np.array([1, 2, 3, 4]) / 10, np.array([4, 3, 2, 1]) / 10],
                               rtol=1e-6)
    np.testing.assert_allclose(_PROBS["epsilon-greedy"](qb[None], jnp.array([[0.0, 1.0]])),
                               [[[0, 0, 0, 1], [0.25] * 4]])


def test_update_average_minimum():
    # The original agent: m <- 0.95 m + 0.05 min Q, from 0, updated before the choice.
    avg = ex.update_average_minimum(0.0, jnp.array([2.0, -4.0, 1.0]))
    assert float(avg) == pytest.approx(-0.2)
    avg = ex.update_average_minimum(jnp.array([1.0, 0.0]), jnp.array([[3.0, 5.0], [-1.0, 0.0]]),
                                    0.5)
    np.testing.assert_allclose(avg, [2.0, -0.5])


# --- validity for any finite Q ---------------------------------------------------------------



TRICKY_Q = [
    [0.0], [2.0, 2.0, 2.0, 2.0], [-5.0, -5.0], [-1.0, -2.0, -3.0], [0.0, 0.0, 1e-30],
    [1e30, -1e30, 0.0], [F32_MAX, -F32_MAX, 0.0, 1.0], [F32_MAX] * 3, [-F32_MAX] * 2,
    [F32_MAX, F32_MAX * 0.999], [1e-40, 0.0, -1e-40], [1.0, 1.0 + 1e-7, 1.0 - 1e-7],
]
PARAMS = {"epsilon-greedy": [0.0, 0.1, 1.0], "softmax": [1e-30, 1e-3, 1.0, 1e3, 1e30],
          "shifted-multinomial": [None, 0.0, -1e30, 1e30, F32_MAX, -F32_MAX]}


def _check_valid(p, q):
    p, q = np.asarray(p, np.float64), np.asarray(q)
    assert p.shape == q.shape
    assert np.all(np.isfinite(p)) and np.all(p >= 0), p
    np.testing.assert_allclose(p.sum(-1), 1.0, atol=1e-5)


@pytest.mark.parametrize("name", ex.POLICIES)
def test_probs_valid_on_tricky_q(name):
    for q in TRICKY_Q:
        q = jnp.asarray(q, jnp.float32)
        for param in PARAMS[name]:
            p = _PROBS[name](q) if param is None else _PROBS[name](q, param)
            _check_valid(p, q)


_finite = st.floats(width=32, allow_nan=False, allow_infinity=False)
# Few distinct values per row, so ties and all-equal rows are common; one fixed shape (one
# compilation per function; other action counts are in TRICKY_Q).
_mixed = st.one_of(_finite, st.floats(-10, 10, width=32), st.sampled_from([0.0, 1.0, -1.0]))
_q = hnp.arrays(np.float32, (3, 4), elements=_mixed)


@settings(max_examples=50, deadline=None, derandomize=True)
@given(q=_q, eps=st.floats(0, 1), log_t=st.floats(-30, 30),
       baseline=st.one_of(st.none(), _finite))
def test_probs_valid_for_any_finite_q(q, eps, log_t, baseline):
    qj = jnp.asarray(q)
    p_eps = _PROBS["epsilon-greedy"](qj, eps)
    p_soft = _PROBS["softmax"](qj, 10.0 ** log_t)
    p_shift = (_PROBS["shifted-multinomial"](qj) if baseline is None
               else _PROBS["shifted-multinomial"](qj, baseline))
    for p in (p_eps, p_soft, p_shift):
        _check_valid(p, q)
    # Every maximal action keeps at least the probability of any other action; softmax and
    # the shifted multinomial are monotone in Q.
    for p in (np.asarray(p_soft), np.asarray(p_shift)):
        higher = q[:, :, None] > q[:, None, :]
        assert np.all(p[:, :, None] >= p[:, None, :] - 1e-6, where=higher)
    flushed = np.where(np.abs(q) < np.finfo(np.float32).tiny, 0.0, q)  # XLA flushes subnormals
    best = flushed >= flushed.max(-1, keepdims=True)
    expected = np.where(best, (1 - eps) / best.sum(-1, keepdims=True), 0.0) + eps / q.shape[-1]
    np.testing.assert_allclose(p_eps, expected, rtol=1e-5, atol=1e-6)


# --- the samplers draw from the distributions ------------------------------------------------

N = 20_000
Q_SAMPLE = jnp.array([1.0, 3.0, 3.0, 0.0, -2.0])


def _assert_matches(actions, probs, n_sigma=5.0):
    """Empirical frequencies within ``n_sigma`` binomial standard errors of ``probs``;
    zero-probability actions never drawn."""
    actions, probs = np.asarray(actions).ravel(), np.asarray(probs, np.float64)
    assert actions.dtype == np.int32 and actions.size == N
    freq = np.bincount(actions, minlength=probs.size) / N
    assert freq.size == probs.size
    sigma = np.sqrt(probs * (1 - probs) / N)
    assert np.all(freq[probs == 0] == 0), (freq, probs)
    assert np.all(np.abs(freq - probs) <= n_sigma * sigma + 1e-12), (freq, probs, sigma)


SAMPLERS = [
    ("epsilon-greedy", ex.epsilon_greedy, 0.3),
    ("epsilon-greedy", ex.epsilon_greedy, 0.0),  # uniform among the tied maxima
    ("softmax", ex.softmax, 1.5),
    ("shifted-multinomial", ex.shifted_multinomial, None),  # the minimum is never drawn
    ("shifted-multinomial", ex.shifted_multinomial, -1.0),
]


@pytest.mark.parametrize("name, sample, param", SAMPLERS)
def test_sampling_matches_probs(name, sample, param):
    probs = (_PROBS[name](Q_SAMPLE) if param is None else _PROBS[name](Q_SAMPLE, param))
    keys = jax.random.split(jax.random.key(1), N)
    if param is None:
        one = jax.jit(jax.vmap(lambda k: sample(Q_SAMPLE, k)))
        batched = sample(jnp.broadcast_to(Q_SAMPLE, (N // 100, 100, 5)), jax.random.key(2))
    else:
        one = jax.jit(jax.vmap(lambda k: sample(Q_SAMPLE, k, param)))
        batched = sample(jnp.broadcast_to(Q_SAMPLE, (N // 100, 100, 5)), jax.random.key(2),
                         param)
    _assert_matches(one(keys), probs)  # one row, many keys (vmapped)
    assert batched.shape == (N // 100, 100)
    _assert_matches(batched, probs)  # leading batch dims, one key: independent rows


def test_select_samples_scheduled_parameter_and_greedy():
    keys = jax.random.split(jax.random.key(3), N)
    eps = {"kind": "linear", "start": 1.0, "end": 0.0, "steps_or_rate": 100}
    select = jax.jit(ex.make_policy("epsilon-greedy", epsilon=eps))
    act = jax.vmap(select, in_axes=(None, 0, None, None))
    _assert_matches(act(Q_SAMPLE, keys, 70, True), ex.epsilon_greedy_probs(Q_SAMPLE, 0.3))
    greedy = ex.greedy_probs(Q_SAMPLE)
    _assert_matches(act(Q_SAMPLE, keys, 70, False), greedy)
    soft = jax.jit(ex.make_policy({"name": "softmax", "temperature": 1.5}))
    _assert_matches(jax.vmap(soft, in_axes=(None, 0, None, None))(Q_SAMPLE, keys, 0, True),
                    ex.softmax_probs(Q_SAMPLE, 1.5))


def test_select_explore_traced_and_greedy_agrees_across_policies():
    q = jnp.array([[0.0, 2.0, 2.0], [5.0, -1.0, 5.0], [1.0, 0.0, -1.0]])
    key = jax.random.key(4)
    greedy = {}
    for name in ex.POLICIES:
        select = ex.make_policy(name)
        traced = jax.jit(select)(q, key, jnp.int32(5), jnp.bool_(False), jnp.zeros(3))
        assert traced.shape == (3,) and traced.dtype == jnp.int32
        np.testing.assert_array_equal(traced, select(q, key, 5, False))
        greedy[name] = np.asarray(traced)
        explored = jax.jit(select)(q, key, 5, jnp.bool_(True))
        assert explored.shape == (3,) and np.all((explored >= 0) & (explored < 3))
    assert greedy["softmax"].tolist() == greedy["epsilon-greedy"].tolist() \
        == greedy["shifted-multinomial"].tolist()
    assert greedy["softmax"][2] == 0 and greedy["softmax"][0] in (1, 2)
    # epsilon-greedy's greedy part is argmax_random_ties on the first of three keys
    # (the key use of rmjax.agents.qlearning.act).
    np.testing.assert_array_equal(ex.epsilon_greedy(q, key, 0.0),
                                  ex.argmax_random_ties(q, jax.random.split(key, 3)[0]))


def test_config_and_errors():
    cfg = ex.ExplorationConfig.from_dict({"name": "softmax", "schedule": 2.0})
    assert cfg.name == "softmax" and float(ex.parameter_schedule(cfg)(0)) == 2.0
    assert float(ex.parameter_schedule(ex.ExplorationConfig())(0)) == pytest.approx(0.1)
    assert ex.parameter_schedule(ex.ExplorationConfig("shifted-multinomial")) is None
    assert ex.make_policy(cfg).config == cfg
    cases = [
        (lambda: ex.make_policy("boltzmann"),
         "valid policies: epsilon-greedy, softmax, shifted-multinomial"),
        (lambda: ex.ExplorationConfig.from_dict({"name": "q-greedy"}), "valid policies"),
        (lambda: ex.make_policy("softmax", epsilon=0.1),
         "valid fields: name, schedule, baseline_decay, temperature"),
        (lambda: ex.make_policy("shifted-multinomial", schedule=0.5), "no parameter"),
        (lambda: ex.make_policy("epsilon-greedy", epsilon=1.5), r"epsilon must be in \[0, 1\]"),
        (lambda: ex.make_policy("softmax", temperature={"kind": "linear", "start": 1.0,
                                                        "end": 0.0, "steps_or_rate": 9}),
         "temperature must be > 0"),
        (lambda: ex.make_policy("epsilon-greedy", epsilon={"kind": "step"}), "valid kinds"),
        (lambda: ex.make_policy("epsilon-greedy", epsilon=0.1, schedule=0.2), "not both"),
        (lambda: ex.make_policy(ex.ExplorationConfig("softmax"), temperature=1.0),
         "keyword parameters"),
        (lambda: ex.make_policy("shifted-multinomial", baseline_decay=2.0), "baseline_decay"),
    ]
    for build, match in cases:
        with pytest.raises(ValueError, match=match):
            build()
