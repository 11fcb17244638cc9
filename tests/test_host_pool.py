"""The host-environment pool (rmjax.hostenv.pool) on the toy corridor: N environments in
worker processes match each environment stepped alone with the same episode seeds; a killed,
hung or raising worker is restarted and its episodes are dropped and counted; the RM product
of the JAX side (HostProduct) records what the JAX product wrapper records."""

from __future__ import annotations

import functools
import os
import signal

import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.hostenv.pool import HostEnvError, HostEnvPool, episode_seed
from rmjax.hostenv.toy import Corridor, CorridorLabeller

N = 4
LENGTH = 6


def _pool(num_workers=2, seed=7, env_fn=None, **kw):
    env_fn = env_fn or functools.partial(Corridor, LENGTH, 12)
    return HostEnvPool(env_fn, CorridorLabeller(), N, obs_shape=(2 * LENGTH,),
                       obs_dtype=np.float32, num_workers=num_workers, seed=seed, **kw)


def _actions(steps, seed=0):
    return np.random.default_rng(seed).integers(0, 3, (steps, N))


def _single_run(row, actions, seed=7):
    """Environment ``row`` stepped alone, reset with the pool's episode seeds in turn."""
    env, lab = Corridor(LENGTH, 12), CorridorLabeller()
    episode = 0
    obs, info = env.reset(seed=episode_seed(seed, row, episode))
    out = []
    for a in actions[:, row]:
        nxt, r, term, trunc, info2 = env.step(a)
        props, feats, events = lab(info, a, r, info2)
        out.append((obs, nxt, r, term, trunc, props, feats, events))
        info = info2
        obs = nxt
        if term or trunc:
            episode += 1
            obs, info = env.reset(seed=episode_seed(seed, row, episode))
    return out


@pytest.mark.parametrize("workers", [1, 2, 4])
def test_pool_matches_single_envs(workers):
    actions = _actions(60)
    with _pool(workers) as pool:
        obs = pool.obs
        got = []
        for a in actions:
            res = pool.step(a)
            assert not res.dropped.any()
            got.append((obs, res))
            ended = res.terminated | res.truncated
            obs = pool.reset(ended) if ended.any() else res.obs
            assert np.array_equal(obs[~ended], res.obs[~ended])
    assert sum(bool((r.terminated | r.truncated).any()) for _, r in got) > 3  # resets happened
    for row in range(N):
        ref = _single_run(row, actions)
        for t, ((obs_t, res), (o, nxt, r, term, trunc, props, feats, events)) in enumerate(
                zip(got, ref)):
            assert np.array_equal(obs_t[row], o), (row, t)
            assert np.array_equal(res.obs[row], nxt), (row, t)
            assert res.reward[row] == np.float32(r)
            assert (res.terminated[row], res.truncated[row]) == (term, trunc)
            assert np.array_equal(res.props[row], props)
            assert np.array_equal(res.features[row], feats)
            assert np.array_equal(res.events[row], events)


def test_killed_worker_is_restarted_and_its_episodes_dropped():
    with _pool(2) as pool:
        pool.step(np.ones(N, np.int32))
        rows0 = pool.rows_of(0)
        old = pool.pids[0]
        os.kill(old, signal.SIGKILL)
        res = pool.step(np.ones(N, np.int32))
        assert res.dropped.tolist() == [r in rows0 for r in range(N)]
        assert pool.dropped_episodes == len(rows0) and pool.restarts == 1
        assert pool.failures[-1]["reason"] == "dead" and pool.pids[0] != old
        # Dropped rows: zero outputs, their observation is a new episode's first one.
        assert not res.reward[res.dropped].any() and not res.terminated[res.dropped].any()
        for r in rows0:
            env = Corridor(LENGTH, 12)
            first, _ = env.reset(seed=episode_seed(7, r, 1))
            assert np.array_equal(res.obs[r], first)
        for _ in range(20):  # training goes on
            res = pool.step(np.ones(N, np.int32))
            assert not res.dropped.any()
            ended = res.terminated | res.truncated
            if ended.any():
                pool.reset(ended)
        assert pool.counters() == {"worker_restarts": 1, "dropped_episodes": len(rows0)}


def test_hung_worker_is_killed_and_restarted():
    with _pool(2, step_timeout_s=1.0) as pool:
        hung = pool.pids[1]
        os.kill(hung, signal.SIGSTOP)
        res = pool.step(np.zeros(N, np.int32))
        assert res.dropped.tolist() == [r in pool.rows_of(1) for r in range(N)]
        assert pool.failures[-1]["reason"] == "hung" and pool.pids[1] != hung
        assert not pool.step(np.zeros(N, np.int32)).dropped.any()


def test_raising_env_restarts_then_gives_up_with_its_traceback():
    env_fn = functools.partial(Corridor, LENGTH, 12, 0.0, 2)  # raises in an episode's 3rd step
    with _pool(1, env_fn=env_fn, max_consecutive_failures=2) as pool:
        pool.step(np.zeros(N, np.int32))
        pool.step(np.zeros(N, np.int32))
        res = pool.step(np.zeros(N, np.int32))  # raises: restart, episodes dropped
        assert res.dropped.all() and pool.failures[-1]["reason"] == "error"
        assert "failing as asked" in pool.failures[-1]["detail"]
        assert not pool.step(np.zeros(N, np.int32)).dropped.any()  # a good step: count reset
    env_fn = functools.partial(Corridor, LENGTH, 12, 0.0, 0)  # raises in every step
    with _pool(1, env_fn=env_fn, max_consecutive_failures=2) as pool:
        pool.step(np.zeros(N, np.int32))
        pool.step(np.zeros(N, np.int32))
        with pytest.raises(HostEnvError, match="failing as asked"):
            pool.step(np.zeros(N, np.int32))  # the 3rd failure in a row


def test_host_product_records_like_the_product_wrapper():
    import rmjax.envs
    from rmjax.hostenv.task import HostProduct

    task = rmjax.envs.make_task("host-corridor", length=LENGTH, max_steps=12)
    prod = HostProduct(task)
    U = prod.num_rm_states
    assert prod.rm.props == ("coin", "goal") and U == 2
    s = prod.init_state(2)
    obs = jnp.zeros((2, 2 * LENGTH))
    props = jnp.array([[True, False], [False, True]])  # env 0 picks the coin; env 1 at goal
    feats = jnp.array([[-0.01], [1.0]])
    f = jnp.zeros(2, bool)
    events = jnp.zeros((2, 1))
    s, tr, crm, reward, ended = prod.step(s, obs, obs + 1, props, feats, f, f, f, events)
    assert tr["label"].tolist() == [1, 2] and tr["rm_state"].tolist() == [0, 0]
    assert tr["next_rm_state"].tolist() == [1, 0] and s.rm_state.tolist() == [1, 0]
    assert np.allclose(reward, [-0.01, 1.0]) and not ended.any()
    assert crm["next_state"].tolist() == [[1, 1], [0, U]]  # u=1 under 'goal' -> terminal
    assert np.allclose(crm["reward"][1], [1.0, 2.0])
    assert tr["crm_valid"].all()  # first steps
    # env 1 now reaches the goal with the coin (RM terminal); env 0 is dropped by the pool.
    s = s._replace(rm_state=jnp.array([1, 1]))
    dropped = jnp.array([True, False])
    s2, tr, crm, reward, ended = prod.step(s, obs, obs + 1, props, feats, f, f, dropped, events)
    assert ended.tolist() == [True, True]
    assert tr["truncated"].tolist() == [True, False] and tr["terminated"].tolist() == [False, True]
    assert not tr["crm_valid"][0].any() and tr["label"][0] == 0 and reward[0] == 0
    assert np.array_equal(tr["next_obs_env"][0], obs[0])
    assert s2.rm_state.tolist() == [0, 0] and s2.steps.tolist() == [0, 0]
