"""The algorithm object (rmjax.experience.algorithms) and the run's RS potential: which
drivers take which algorithm, and that RS shapes with the run's ``gamma_rs``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rmjax.envs
from rmjax import rm as rm_lib
from rmjax.errors import UserError
from rmjax.experience import algorithms
from rmjax.train import drivers
from rmjax.train.config import resolve_config


def test_the_names_and_what_each_algorithm_is():
    assert algorithms.NAMES == ("cpb", "crm", "rs", "crm-rs")
    assert [algorithms.get(n).counterfactual for n in algorithms.NAMES] == [0, 1, 0, 1]
    assert [algorithms.get(n).shaped for n in algorithms.NAMES] == [0, 0, 1, 1]
    assert [algorithms.get(n).base for n in algorithms.NAMES] == ["cpb", "crm", "cpb", "crm"]
    with pytest.raises(ValueError, match=r"unknown algorithm 'hrm': expected one of \['cpb'"):
        algorithms.get("hrm")


@pytest.mark.parametrize("driver", ["online", "off-policy", "hierarchical", "on-policy"])
def test_which_drivers_take_which_algorithm(driver):
    real_rows_only = driver in ("hierarchical", "on-policy")
    for name in algorithms.NAMES:
        algo = algorithms.get(name)
        assert algo.accepts(driver) == (not (algo.counterfactual and real_rows_only))
        if algo.accepts(driver):
            algo.check(driver, "some-learner")
        else:
            with pytest.raises(UserError) as exc:
                algo.check(driver, "some-learner")
            assert "\n" not in str(exc.value) and f"--algo {name}" in str(exc.value)
    assert algorithms.default_for(driver) == ("cpb" if real_rows_only else "crm")


def test_abstract_mdp_shaping_takes_the_unshaped_algorithms_only():
    algorithms.get("crm").check(shaping="abstract-mdp")
    with pytest.raises(UserError, match=r"^src: shaping = \"abstract-mdp\" combines with "
                       r"--algo cpb or crm only \(got 'crm-rs'"):
        algorithms.get("crm-rs").check(shaping="abstract-mdp", source="src")


@pytest.fixture(scope="module")
def office_steps():
    """A few office-t3 steps (actions, rewards, what the product wrapper recorded), stacked."""
    env = rmjax.envs.make("office-t3")
    step = jax.jit(env.step)
    state, out = env.reset(jax.random.key(0)), []
    for a in (0, 0, 1, 1, 2, 3, 0, 1):
        state = step(state, jnp.int32(a))
        out.append((jnp.int32(a), state.reward, state.info["transition"], state.info["crm"]))
    return jax.tree.map(lambda *x: jnp.stack(x), *out)


def test_rs_shapes_with_the_runs_gamma_rs(office_steps):
    """``r + gamma * Phi(u') - Phi(u)``, Phi the RM's values under the run's ``gamma_rs``
    (value iteration on the RM as written), whatever the task's own ``gamma_rs`` option."""
    machine = rm_lib.builtin("office_t3")
    actions, reward, tr, crm = office_steps
    gamma = 0.9  # qlearning's discount
    shaped = {}
    for gamma_rs, task_gamma_rs in ((0.5, None), (0.99, None), (0.5, 0.99)):
        values = {"env": "office-t3", "algo": "rs", "learner": "qlearning",
                  "gamma_rs": gamma_rs}
        if task_gamma_rs is not None:
            values["env_options"] = {"gamma_rs": task_gamma_rs}
        cfg = resolve_config(values)
        exp = drivers.driver_setup(cfg, rmjax.envs.make(cfg.env, **cfg.env_options)).exp
        rows = jax.vmap(exp.step_rows)(tr, crm, actions, reward)
        phi = rm_lib.potentials(machine, gamma_rs)
        phi = np.array([phi[int(name)] for name in exp.rm.state_names] + [0.0])  # + terminal
        u, u2 = np.asarray(tr["rm_state"]), np.asarray(tr["next_rm_state"])
        phi_next = np.where(np.asarray(tr["terminated"]), 0.0, phi[u2])
        want = np.asarray(reward) + gamma * phi_next - phi[u]
        np.testing.assert_allclose(rows.reward, want, atol=1e-6)
        shaped[gamma_rs, task_gamma_rs] = np.asarray(rows.reward)
    assert not np.allclose(shaped[0.5, None], shaped[0.99, None])  # the run's gamma_rs acts
    np.testing.assert_array_equal(shaped[0.5, None], shaped[0.5, 0.99])  # the task's does not
