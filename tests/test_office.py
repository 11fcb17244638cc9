"""The office world (SPEC 2.3): layout, labels, tasks and the exact oracle."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.envs import office
from rmjax.envs.office import (DOWN, LEFT, NUM_CELLS, RIGHT, UP, cell_of, make_office_task,
                               transition_table, xy_of)
from rmjax.envs.grid_oracle import (episode_statistics, greedy_steps, office_oracle,
                                      policy_reward_per_step, product_mdp)
from rmjax.envs.product import RMProductEnv

SINGLE = ("office-t1", "office-t2", "office-t3", "office-t4")
EXPECTED_STEPS = {"office-t1": 15, "office-t2": 29, "office-t3": 29, "office-t4": 30}


# -- layout -------------------------------------------------------------------------------
def _expected_open_borders() -> set[frozenset]:
    """Every open room-border crossing, written out from SPEC 2.3."""
    doors = set()
    for y in (1, 7):  # horizontally adjacent rooms
        for x in (2, 5, 8):
            doors.add(frozenset({(x, y), (x + 1, y)}))
    for x in (1, 4, 7, 10):  # middle <-> top
        doors.add(frozenset({(x, 5), (x, 6)}))
    for x in (1, 10):  # bottom <-> middle
        doors.add(frozenset({(x, 2), (x, 3)}))
    return doors


def test_doors_exactly_where_spec_says():
    table = transition_table()
    moves = {UP: (0, 1), RIGHT: (1, 0), DOWN: (0, -1), LEFT: (-1, 0)}
    open_borders = set()
    for cell in range(NUM_CELLS):
        x, y = xy_of(cell)
        for a, (dx, dy) in moves.items():
            nx, ny = x + dx, y + dy
            inside = 0 <= nx < 12 and 0 <= ny < 9
            dest = xy_of(int(table[cell, a]))
            if not inside:
                assert dest == (x, y), f"outer wall open at {(x, y)} action {a}"
                continue
            crosses = (x // 3 != nx // 3) or (y // 3 != ny // 3)
            if not crosses:
                assert dest == (nx, ny), f"blocked inside a room at {(x, y)} action {a}"
            elif dest == (nx, ny):
                open_borders.add(frozenset({(x, y), (nx, ny)}))
            else:
                assert dest == (x, y)
    assert open_borders == _expected_open_borders()
    # Doors are two-way (each crossing seen from both sides).
    assert len(open_borders) == 6 + 4 + 2


def test_objects_and_labels():
    labels = office.label_table()
    where = {p: sorted(xy_of(c) for c in np.flatnonzero(labels[:, i]))
             for i, p in enumerate(office.PROP_NAMES)}
    assert where == {
        "a": [(1, 1)], "b": [(1, 7)], "c": [(10, 7)], "d": [(10, 1)], "e": [(7, 4)],
        "f": [(3, 6), (8, 2)], "g": [(4, 4)],
        "n": sorted([(4, 1), (7, 1), (4, 7), (7, 7), (1, 4), (10, 4)]),
    }
    assert labels.sum(1).max() == 1  # at most one object per cell


def test_env_conventions_and_walls():
    env = office.OfficeEnv()
    s = env.reset(jax.random.key(0))
    assert int(s.pipeline_state) == cell_of(2, 1)
    assert s.obs.shape == (NUM_CELLS,) and s.obs.dtype == jnp.float32
    assert int(jnp.argmax(s.obs)) == cell_of(2, 1) and float(s.obs.sum()) == 1.0
    assert env.observation_size == NUM_CELLS and env.num_actions == 4 and env.action_size == 1
    step = jax.jit(env.step)
    s1 = step(s, jnp.int32(UP))
    assert xy_of(int(s1.pipeline_state)) == (2, 2)
    s2 = step(s1, jnp.int32(UP))  # wall between the bottom and middle rows at x = 2
    assert xy_of(int(s2.pipeline_state)) == (2, 2)
    s3 = step(step(s, jnp.int32(DOWN)), jnp.int32(DOWN))  # outer wall
    assert xy_of(int(s3.pipeline_state)) == (2, 0)
    s4 = step(s, jnp.array([RIGHT], jnp.int32))  # door at y = 1; shape-[1] action accepted
    assert xy_of(int(s4.pipeline_state)) == (3, 1)


# -- tasks through the product wrapper ----------------------------------------------------
@pytest.fixture(scope="module")
def products():
    return {name: RMProductEnv(make_office_task(name)) for name in SINGLE + ("office",)}


def _replay(env: RMProductEnv, actions):
    """Run ``actions`` through the product env in one scan; per-step (reward, done, info)."""
    def body(state, a):
        nxt = env.step(state, a)
        return nxt, (nxt.reward, nxt.done, nxt.info["transition"]["fell_off"],
                     nxt.info["task_index"], nxt.info["truncation"])

    _, out = jax.jit(lambda acts: jax.lax.scan(body, env.reset(jax.random.key(1)), acts))(
        jnp.asarray(actions, jnp.int32))
    return [np.asarray(x) for x in out]


def test_make_office_task():
    task = make_office_task("office-t3")
    assert task.episode_length == 1000 and task.prop_names == office.PROP_NAMES
    assert task.feature_fn(None, None, None) == {}
    rr = make_office_task("office")
    assert rr.rm.initial_states.shape == (4,)
    with pytest.raises(Exception, match="unknown office task"):
        make_office_task("office-t9")


@pytest.mark.parametrize("name", SINGLE)
def test_oracle_path_completes_task(products, name):
    o = office_oracle(name)
    assert o.optimal_steps == EXPECTED_STEPS[name]
    assert o.optimal_reward_per_step == pytest.approx(1 / EXPECTED_STEPS[name])
    (path,) = o.optimal_paths
    assert len(path) == o.optimal_steps
    reward, done, fell, _, trunc = _replay(products[name], path)
    assert reward[-1] == 1.0 and reward[:-1].sum() == 0.0
    assert done[-1] == 1.0 and done[:-1].sum() == 0.0
    assert not fell.any() and not trunc.any()
    # The greedy policy of Q* also takes the shortest route.
    mdp = product_mdp(products[name].task)
    assert greedy_steps(mdp, o.policy, int(mdp.initial_states[0])) == (o.optimal_steps, 1.0)


def test_round_robin_cycles_the_tasks(products):
    o = office_oracle("office")
    assert o.task_optimal_steps == (15, 29, 29, 30) and o.optimal_steps == 103
    assert o.optimal_reward_per_step == pytest.approx(4 / 103)
    actions = [a for path in o.optimal_paths for a in path]
    reward, done, _, task_index, _ = _replay(products["office"], actions)
    ends = np.cumsum(o.task_optimal_steps) - 1
    assert np.flatnonzero(done).tolist() == ends.tolist()
    assert np.flatnonzero(reward).tolist() == ends.tolist() and reward.sum() == 4.0
    assert task_index[ends].tolist() == [1, 2, 3, 0]  # the next task after each reset


def test_plant_ends_episode_with_zero_reward(products):
    # Start (2,1) -> right through the door to (3,1) -> right onto the plant at (4,1).
    reward, done, fell, _, _ = _replay(products["office-t1"], [RIGHT, RIGHT])
    assert done.tolist() == [0.0, 1.0] and reward.tolist() == [0.0, 0.0]
    assert fell.tolist() == [False, True]


def test_time_limit_truncates(products):
    reward, done, fell, _, trunc = _replay(products["office-t1"], [UP, DOWN] * 500)
    assert done.sum() == 1.0 and done[-1] == 1.0 and trunc[-1] == 1.0 and trunc.sum() == 1.0
    assert reward.sum() == 0.0 and not fell.any()


# -- the epsilon-greedy normaliser (b) ----------------------------------------------------
def test_oracle_numbers():
    ratios = {}
    for name in SINGLE + ("office",):
        o = office_oracle(name)
        ratios[name] = o.epsilon_reward_per_step / o.optimal_reward_per_step
        assert 0 < o.epsilon_reward_per_step < o.epsilon_renewal_reward_per_step
        assert o.epsilon_renewal_reward_per_step < o.optimal_reward_per_step
        assert o.policy.shape == (NUM_CELLS, make_office_task(name).rm.num_states)
    assert ratios["office-t3"] == pytest.approx(0.646, abs=0.005)  # SPEC: "about 0.65"
    # Regression values (exact computation, see docs/worlds.md, "Module notes: grid_oracle").
    assert office_oracle("office-t1").epsilon_reward_per_step == pytest.approx(0.0525282, rel=1e-5)
    assert office_oracle("office-t3").epsilon_reward_per_step == pytest.approx(0.0222817, rel=1e-5)
    rr = office_oracle("office")
    assert rr.epsilon_reward_per_step == pytest.approx(np.mean(rr.task_epsilon_reward_per_step))
    assert office_oracle("office") is rr  # cached


def test_epsilon_statistics_match_simulation():
    """Monte Carlo check of the exact E[R], E[L], E[R/L] on t1 (epsilon-greedy Q*)."""
    o = office_oracle("office-t1")
    mdp = product_mdp(make_office_task("office-t1"))
    u0 = int(mdp.initial_states[0])
    from rmjax.envs.grid_oracle import action_probabilities

    probs = action_probabilities(o.q_values, 0.1)
    exp_r, exp_l, exp_ratio = episode_statistics(mdp, probs, u0)
    assert exp_ratio == pytest.approx(o.epsilon_reward_per_step)
    rng = np.random.default_rng(0)
    n = 20000
    c = np.full(n, office.START_CELL)
    u = np.full(n, u0)
    alive = np.ones(n, bool)
    length = np.zeros(n)
    rew = np.zeros(n)
    cum = probs.cumsum(-1)
    for t in range(1, 1001):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        a = (rng.random(idx.size)[:, None] > cum[c[idx], u[idx]]).sum(-1)
        rew[idx] += mdp.reward[c[idx], u[idx], a]
        ended = mdp.done[c[idx], u[idx], a]
        length[idx] = t
        c[idx], u[idx] = mdp.next_cell[c[idx], a], mdp.next_u[c[idx], u[idx], a]
        alive[idx[ended]] = False
    assert rew.mean() == pytest.approx(exp_r, abs=0.01)
    assert length.mean() == pytest.approx(exp_l, rel=0.02)
    assert (rew / length).mean() == pytest.approx(exp_ratio, rel=0.03)
    # epsilon = 0: the deterministic optimum.
    assert episode_statistics(mdp, o.policy, u0) == pytest.approx((1.0, 15.0, 1 / 15))
    assert policy_reward_per_step("office-t1", o.policy) == pytest.approx(1 / 15)
