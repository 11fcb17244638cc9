"""Short fixed-seed runs whose metrics and final parameters were recorded before the learner
seam refactor (issue 10): the learners must give bit-identical results after it.

``python tests/golden_runs.py`` rewrites ``tests/data/golden_runs.json`` (with
``RMJAX_TEST_XLA_OPT=1``: ``golden_runs_xla_opt.json``); only do that when a
change is *meant* to change the numbers, and say so in the commit.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import sys

import jax
import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
# Bit-exact results depend on XLA's LLVM optimisation level (conftest.py compiles the suite
# unoptimised): one recording per setting, both from the same code.
GOLDEN = HERE / "data" / ("golden_runs_xla_opt.json" if os.environ.get("RMJAX_TEST_XLA_OPT") == "1"
                          else "golden_runs.json")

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


def digest(arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def comparable(rows):
    return [{k: ("nan" if v != v else v) for k, v in r.items() if k != "wall_time_s"}
            for r in rows]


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
    return {"rows": comparable(result.rows), "params": digest(learner_arrays(result.carry))}


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    import conftest  # noqa: F401  (same JAX settings as the suite)

    out = {name: run_case(name) for name in CASES}
    GOLDEN.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")
    print(f"wrote {GOLDEN}")
