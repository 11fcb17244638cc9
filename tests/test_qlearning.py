"""Tabular Q-learning (rmjax.agents.qlearning): the update rule, acting, and short office runs."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.agents import qlearning as ql
from rmjax.agents.base import Transition
from rmjax.experience import product_index, step_rows
from rmjax.experience.rows import counterfactual_rows, real_row, shape_rewards
from rmjax.envs.office import make_office_task
from rmjax.envs.grid_oracle import greedy_steps, office_oracle, product_mdp
from rmjax.envs.product import RMProductEnv


U = 2  # the tests' tables are over (cell, RM state) pairs, state index cell * U + u


def _rows(s, u, a, r, s2, u2, term):
    i = lambda x: jnp.asarray(x, jnp.int32)  # noqa: E731
    return Transition(obs=i(s) * U + i(u), action=i(a), reward=jnp.asarray(r, jnp.float32),
                      next_obs=i(s2) * U + i(u2), terminal=jnp.asarray(term, bool))


def _q(state):
    """The table as [cell, RM state, action]."""
    return state.q.reshape(-1, U, state.spec.num_actions)


SPEC = ql.TabularSpec(num_states=3 * U, num_actions=4)


def test_update_matches_hand_computation():
    st = ql.init(jax.random.key(0), SPEC)
    assert _q(st).shape == (3, 2, 4) and float(st.q.min()) == float(st.q.max()) == 2.0
    # Bootstrapping row: 2 + 0.5 * (0 + 0.9 * 2 - 2) = 1.9; terminal row: 2 + 0.5 * (1 - 2).
    st1, m = ql.update(st, _rows([0, 1], [0, 1], [1, 3], [0.0, 1.0], [1, 2], [1, 2],
                                 [False, True]))
    q = np.asarray(_q(st1))
    assert q[0, 0, 1] == pytest.approx(1.9) and q[1, 1, 3] == pytest.approx(1.5)
    assert (q != 2.0).sum() == 2 and int(st1.updates) == 2
    # Truncation is not terminal: the target bootstraps (terminal=False).
    # Sequential semantics: a second row on the same entry sees the first's result, and a
    # row bootstrapping from an entry an earlier row changed sees the new value.
    st2, _ = ql.update(st, _rows([0, 0], [0, 0], [1, 1], [0.0, 0.0], [1, 1], [1, 1],
                                 [False, False]))
    assert float(_q(st2)[0, 0, 1]) == pytest.approx(1.9 + 0.5 * (1.8 - 1.9))
    q0 = _q(st).at[1, 1, :].set(1.0).reshape(st.q.shape)
    st3, _ = ql.update(st.replace(q=q0), _rows([1, 0], [1, 0], [0, 2], [0.0, 0.0],
                                               [1, 1], [1, 1], [False, False]))
    # Row 1: Q[1,1,0] = 1 + 0.5 * (0.9 * 1 - 1) = 0.95; row 2 bootstraps from max Q[1,1] = 1
    assert float(_q(st3)[1, 1, 0]) == pytest.approx(0.95)
    assert float(_q(st3)[0, 0, 2]) == pytest.approx(2 + 0.5 * (0.9 - 2))



def test_rows_of_weight_zero_are_not_applied():
    """A host env's dropped step comes with weight 0 (rmjax.experience.Experience.row_weights):
    the table and the count of applied rows are as if its row were absent."""
    st = ql.init(jax.random.key(0), SPEC)
    rows = _rows([0, 1, 0], [0, 1, 0], [1, 3, 2], [0.0, 1.0, 5.0], [1, 2, 0], [1, 2, 0],
                 [False, True, False])
    weighted, m = ql.update(st, rows._replace(weight=jnp.array([1.0, 0.0, 1.0])))
    kept, m_kept = ql.update(st, jax.tree.map(lambda x: x[jnp.array([0, 2])], rows))
    np.testing.assert_array_equal(weighted.q, kept.q)
    assert int(weighted.updates) == 2 and float(_q(weighted)[1, 1, 3]) == 2.0
    assert float(m.td_abs_mean) == pytest.approx(float(m_kept.td_abs_mean))

def test_one_hot_obs_and_parallel_mode_agree_on_distinct_rows():
    rows = _rows([0, 1, 2], [0, 1, 0], [0, 1, 2], [0.0, 1.0, 0.5], [1, 2, 0], [1, 0, 1],
                 [False, True, False])
    # The experience layer's product index from one-hot cells gives the same states.
    one_hot = jax.nn.one_hot(jnp.array([0, 1, 2]), 3)
    np.testing.assert_array_equal(product_index(one_hot, jnp.array([0, 1, 0]), U), rows.obs)
    a, _ = ql.update(ql.init(jax.random.key(0), SPEC), rows)
    par = ql.TabularSpec(num_states=3 * U, num_actions=4, sequential=False)
    c, _ = ql.update(ql.init(jax.random.key(0), par), rows)
    np.testing.assert_allclose(a.q, c.q)


def test_act_epsilon_greedy_and_ties():
    st = ql.init(jax.random.key(0), SPEC)
    st = st.replace(q=st.q.at[0].set(jnp.array([0.0, 3.0, 3.0, 1.0])))
    keys = jax.random.split(jax.random.key(1), 4000)
    greedy = jax.vmap(lambda k: ql.act(st, jnp.int32(0), k, False))(keys)
    counts = np.bincount(np.asarray(greedy), minlength=4)
    assert counts[0] == counts[3] == 0 and min(counts[1], counts[2]) > 1500  # random ties
    explore = jax.vmap(lambda k: ql.act(st, jnp.int32(0), k, True))(keys)
    freq = np.bincount(np.asarray(explore), minlength=4) / 4000
    assert freq[0] == pytest.approx(0.025, abs=0.012) and freq[3] == pytest.approx(0.025, abs=0.012)
    # Batched observations.
    acts = ql.act(st, jnp.array([0, 3, 4]), jax.random.key(2), True)
    assert acts.shape == (3,) and acts.dtype == jnp.int32
    assert ql.greedy_policy(st)[0] == 1 and ql.greedy_policy(st).shape == (3 * U,)


def test_step_rows_uses_experience_builders():
    env = RMProductEnv(make_office_task("office-t3"))
    s = env.step(env.reset(jax.random.key(0)), jnp.int32(0))
    tr, crm = s.info["transition"], s.info["crm"]
    a = jnp.int32(0)
    cpb = step_rows("cpb", tr, crm, a, s.reward, env.rm)
    assert cpb.rm_state.shape == ()
    crm_rows = step_rows("crm", tr, crm, a, s.reward, env.rm)
    assert crm_rows.rm_state.shape == (env.rm.num_states,)
    rs = step_rows("rs", tr, crm, a, s.reward, env.rm, 0.9)
    want = shape_rewards(real_row(tr, a, s.reward), env.rm.potential, 0.9)
    np.testing.assert_allclose(rs.reward, want.reward)
    crs = step_rows("crm-rs", tr, crm, a, s.reward, env.rm, 0.9)
    want = shape_rewards(counterfactual_rows(tr, crm, a), env.rm.potential, 0.9)
    np.testing.assert_allclose(crs.reward, want.reward)
    with pytest.raises(ValueError, match="unknown algorithm"):
        step_rows("hrm", tr, crm, a, s.reward, env.rm)


# -- short training runs on the office world ----------------------------------------------
@functools.lru_cache(maxsize=None)
def _runner(name: str, algorithm: str, steps: int):
    env = RMProductEnv(make_office_task(name))
    U_env = env.num_rm_states
    spec = ql.TabularSpec(num_states=env.env_observation_size * U_env,
                          num_actions=env.unwrapped.num_actions)

    def run(key):
        k_init, k_run = jax.random.split(key)
        qs, es = ql.init(k_init, spec), env.reset(k_init)

        def body(carry, k):
            qs, es = carry
            a = ql.act(qs, product_index(es.info["obs_env"], es.info["rm_state"], U_env), k,
                       True)
            nxt = env.step(es, a)
            rows = step_rows(algorithm, nxt.info["transition"], nxt.info["crm"], a,
                             nxt.reward, env.rm, qs.config.gamma)
            qs, _ = ql.update(qs, Transition(
                obs=product_index(rows.obs_env, rows.rm_state, U_env), action=rows.action,
                reward=rows.reward,
                next_obs=product_index(rows.next_obs_env, rows.next_rm_state, U_env),
                terminal=rows.terminal | (rows.next_rm_state >= U_env)))
            return (qs, nxt), nxt.reward

        (qs, _), rewards = jax.lax.scan(body, (qs, es), jax.random.split(k_run, steps))
        return ql.greedy_policy(qs).reshape(-1, U_env), rewards.sum()

    return jax.jit(jax.vmap(run))


def _greedy_lengths(name, policies):
    mdp = product_mdp(make_office_task(name))
    out = []
    for p in np.asarray(policies):
        steps, reward = greedy_steps(mdp, p, int(mdp.initial_states[0]))
        out.append(steps if reward > 0 else 10**6)
    return np.array(out)


def test_crm_learns_optimal_policy_on_t1_and_beats_cpb():
    keys = jax.random.split(jax.random.key(0), 4)
    steps = 20_000
    pol_crm, ret_crm = _runner("office-t1", "crm", steps)(keys)
    pol_cpb, ret_cpb = _runner("office-t1", "cpb", steps)(keys)
    crm_len = _greedy_lengths("office-t1", pol_crm)
    assert (crm_len == office_oracle("office-t1").optimal_steps).all(), crm_len
    # At this budget CRM finishes far more episodes than CPB and CPB is not yet optimal.
    assert np.median(np.asarray(ret_crm)) > 2 * np.median(np.asarray(ret_cpb))
    assert np.median(_greedy_lengths("office-t1", pol_cpb)) > np.median(crm_len)


def test_vmap_over_hyperparameters():
    cfgs = jax.vmap(lambda lr: ql.QConfig.make(lr=lr))(jnp.array([0.1, 0.5]))
    states = jax.vmap(lambda c: ql.init(jax.random.key(0), SPEC, c))(cfgs)
    rows = _rows([0], [0], [1], [1.0], [1], [1], [True])
    new, _ = jax.vmap(ql.update, in_axes=(0, None))(states, rows)
    np.testing.assert_allclose(new.q[:, 0, 1], [2 + 0.1 * (1 - 2), 2 + 0.5 * (1 - 2)])


@pytest.mark.parametrize("table", [
    {"name": "softmax", "temperature": 0.5},
    {"name": "epsilon-greedy", "epsilon": {"kind": "linear", "start": 1.0, "end": 0.0,
                                           "steps_or_rate": 2}},
    {"name": "shifted-multinomial"}])
def test_configured_exploration_policy_drives_acting(table):
    """qlearning.exploration picks the policy: actions follow its distribution, and the
    per-env acting state carries the schedule's clock and the shifted multinomial baseline."""
    from rmjax.agents import exploration
    from rmjax.agents.base import Sizes

    learner = ql.build({"exploration": table}, Sizes(obs_size=2, action_size=1, num_actions=4))
    state = learner.init(jax.random.key(0))
    q_row = jnp.array([0.0, 1.0, -1.0, 0.5])
    state = state.replace(q=state.q.at[1].set(q_row))
    n = 20_000
    obs = jnp.ones(n, jnp.int32)
    actor = learner.init_actor_state(state, jax.random.key(1), n)
    actions, actor = jax.jit(learner.act, static_argnums=4)(state, obs, actor,
                                                             jax.random.key(2), True)
    freq = np.bincount(np.asarray(actions), minlength=4) / n
    cfg = exploration.ExplorationConfig.from_dict(table)
    if cfg.name == "softmax":
        want = exploration.softmax_probs(q_row, 0.5)
    elif cfg.name == "epsilon-greedy":
        want = exploration.epsilon_greedy_probs(q_row, 1.0)  # step 0 of the schedule
    else:  # the baseline was updated once from 0 before the choice: 0.05 * min Q
        want = exploration.shifted_multinomial_probs(q_row, 0.05 * -1.0)
        np.testing.assert_allclose(actor.baseline, -0.05, rtol=1e-6)
    np.testing.assert_allclose(freq, want, atol=5 * np.sqrt(0.25 / n))
    assert (np.asarray(actor.step) == 1).all()
    if cfg.name == "epsilon-greedy":  # at step 2 the schedule reaches 0: greedy
        _, actor = learner.act(state, obs[:4], jax.tree.map(lambda x: x[:4], actor),
                               jax.random.key(3), True)
        greedy, _ = learner.act(state, obs[:4], actor, jax.random.key(4), True)
        assert (np.asarray(greedy) == 1).all()


def test_unknown_exploration_policy_is_a_one_line_error():
    from rmjax.errors import UserError
    from rmjax.train.config import resolve_config
    from rmjax.train.loop import make_train

    cfg = resolve_config({"env": "office-t3", "steps": 10,
                          "qlearning": {"exploration": {"name": "boltzman"}}})
    with pytest.raises(UserError, match="qlearning: .*boltzman.*softmax"):
        make_train(cfg)


@pytest.mark.parametrize("reachable_only", [True, False])
def test_tabular_crm_applies_only_the_reachable_rows_by_default(reachable_only):
    """The online driver under CRM: with crm_reachable_only (the default, as the original
    wrapper's valid_states) the row of RM state u is applied only where crm_valid holds;
    without it, all U rows."""
    from rmjax.train.config import resolve_config
    from rmjax.train.drivers import make_learner

    cfg = resolve_config({"env": "office-t3", "algo": "crm", "seeds": 1, "steps": 100,
                          "crm_reachable_only": reachable_only})
    env = RMProductEnv(make_office_task("office-t3"))
    adapter = make_learner(cfg, env)
    U_env = env.num_rm_states
    state = adapter.init(jax.random.key(0))
    es = env.reset(jax.random.key(1))
    nxt = env.step(es, jnp.int32(1))
    mask = jnp.arange(U_env) % 2 == 0  # rows 0, 2, ... valid
    tr = dict(nxt.info["transition"], crm_valid=mask)
    lead = lambda x: jnp.asarray(x)[None, None]  # noqa: E731  [K=1, N=1, ...]
    steps = {"transition": jax.tree.map(lead, tr), "crm": jax.tree.map(lead, nxt.info["crm"]),
             "action": lead(jnp.int32(1)), "reward": lead(nxt.reward)}
    new, _ = adapter.learn(state, steps, jax.random.key(2))
    q0, q1 = np.asarray(state.q), np.asarray(new.q)
    cell = int(np.argmax(np.asarray(tr["obs_env"])))
    changed = [bool((q0[cell * U_env + u] != q1[cell * U_env + u]).any()) for u in range(U_env)]
    want = [bool(m) for m in mask] if reachable_only else [True] * U_env
    assert changed == want
