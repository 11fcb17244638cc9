"""Short fixed-seed runs whose metrics and final parameters were recorded before the learner
seam refactor (issue 10): the learners must give the same results after it.

"The same" is up to float rounding: XLA's code for one program differs between CPUs (the
recording passed bit-identically on the Intel Xeon it was made on; an AMD EPYC with AVX2 rounds
differently) and between LLVM optimisation levels (``RMJAX_TEST_XLA_OPT=1``), so the runs are
compared with :data:`RTOL` / :data:`ATOL`: metric rows value by value (integers exactly), the
parameters through per-array summaries (:func:`summarise`) relative to each array's scale. The
largest gaps seen between those settings: 6e-6 relative in a metric, 1.4e-6 of an array's
scale in the parameters; anything that changes what the code computes moves them by far more.

``python tests/golden_runs.py`` rewrites ``tests/data/golden_runs.json``; only do that when a
change is *meant* to change the numbers, and say so in the commit.
"""

from __future__ import annotations

import json
import pathlib
import sys

import jax
import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
GOLDEN = HERE / "data" / "golden_runs.json"
RTOL, ATOL = 1e-4, 1e-7

# Recorded when tabular CRM applied all U rows: the option pins that (the filter's own test
# is tests/test_qlearning.py).
OFFICE = {"env": "office-t3", "seeds": 2, "steps": 3000, "eval_points": 3,
          "crm_reachable_only": False}
SWIMMER = {"env": "swimmer-circle", "seeds": 2, "steps": 120, "steps_per_iteration": 20,
           "updates_per_iteration": 4, "eval_points": 3, "eval_episodes": 0,
           "replay_capacity": 1000, "ddpg": {"hidden": [16, 16], "batch_size": 8}}
TOY = {"env": "toy-line", "seeds": 2, "steps": 96, "steps_per_iteration": 8,
       "updates_per_iteration": 3, "eval_points": 2, "eval_episodes": 2,
       "replay_capacity": 64, "ddpg": {"hidden": [4], "batch_size": 4}}

CASES = {
    **{f"office-t3/{a}": dict(OFFICE, algo=a) for a in ("cpb", "crm", "rs", "crm-rs")},
    "swimmer/crm": dict(SWIMMER, algo="crm"),
    "swimmer/rs": dict(SWIMMER, algo="rs"),
    "toy/crm-rs-rows": dict(TOY, algo="crm-rs", replay_mode="rows",
                            ddpg={**TOY["ddpg"], "noise": "normal_0.3"}),
    "toy/crm-ground": dict(TOY, algo="crm"),
}


def learner_arrays(carry) -> list[np.ndarray]:
    """The learned parameters in the run's final carry (the Q-table, or DDPG's networks)."""
    state = carry.learner
    state = getattr(state, "learner", state)  # the seam's (learner, experience) pair
    if isinstance(state, tuple):
        state = state[0]
    if hasattr(state, "q"):
        trees = [state.q]
    else:
        trees = [state.actor_params, state.critic_params]
    return [np.asarray(x) for t in trees for x in jax.tree.leaves(t)]


def summarise(arrays) -> list[list[float]]:
    """Per array: its shape's size, sum, sum of ``|x|`` and its projection on a fixed random
    sign vector (a change in any element moves the last)."""
    out = []
    for a in arrays:
        x = np.asarray(a, np.float64).ravel()
        signs = np.random.default_rng(x.size).choice([-1.0, 1.0], x.size)
        out.append([float(x.size), float(x.sum()), float(np.abs(x).sum()), float(signs @ x)])
    return out


# Columns added after the recording (the report's normalise = "best"; tests/test_round_robin.py)
LATER_COLUMNS = ("best_reward_per_step", "reward_per_step_share_t")


def comparable(rows):
    return [{k: ("nan" if v != v else v) for k, v in r.items()
             if k != "wall_time_s" and not k.startswith(LATER_COLUMNS)} for r in rows]


def assert_matches(got: dict, want: dict) -> None:
    """``got`` is ``want`` up to :data:`RTOL` / :data:`ATOL` (integers and strings exactly)."""
    assert len(got["rows"]) == len(want["rows"])
    for g, w in zip(got["rows"], want["rows"]):
        assert sorted(g) == sorted(w), (sorted(g), sorted(w))
        exact = {k: v for k, v in w.items() if not isinstance(v, float)}
        assert {k: g[k] for k in exact} == exact
        close = sorted(k for k, v in w.items() if isinstance(v, float))
        np.testing.assert_allclose([g[k] for k in close], [w[k] for k in close],
                                   rtol=RTOL, atol=ATOL, err_msg=f"{close} at {exact}")
    # Parameters: every summary within RTOL of the array's scale (its sum of |x|), since a sum
    # or a projection can cancel to near zero.
    g, w = np.array(got["params"]), np.array(want["params"])
    assert g.shape == w.shape and (g[:, 0] == w[:, 0]).all(), "parameter shapes"
    scale = RTOL * w[:, 2:3] + ATOL
    assert (np.abs(g[:, 1:] - w[:, 1:]) <= scale).all(), (
        f"parameter summaries (size, sum, sum |x|, projection) differ beyond {RTOL} of sum |x|:"
        f" got {g.tolist()}, recorded {w.tolist()}")


def run_case(name: str) -> dict:
    from rmjax.train.config import merge, resolve_config
    from rmjax.train.defaults import task_defaults
    from rmjax.train.loop import make_train
    from rmjax.train.run import train

    values = dict(CASES[name])
    env = None
    if values["env"] == "toy-line":
        sys.path.insert(0, str(HERE))
        from test_product_wrapper import make_toy

        env = make_toy(episode_length=6)
        cfg = resolve_config(merge(task_defaults("swimmer-circle"), values))
    else:
        cfg = resolve_config(merge(task_defaults(values["env"]), values))
    result = train(cfg, trainer=make_train(cfg, env))
    return {"rows": comparable(result.rows), "params": summarise(learner_arrays(result.carry))}


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    import conftest  # noqa: F401  (same JAX settings as the suite)

    out = {name: run_case(name) for name in CASES}
    GOLDEN.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")
    print(f"wrote {GOLDEN}")
