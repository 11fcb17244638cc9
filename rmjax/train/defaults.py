"""Per-task defaults: what a reproduction of the paper's setting uses unless overridden."""

from __future__ import annotations

from typing import Any

# SPEC 2.1: DDPG, 2 x 256, gamma 0.99, batch 64, Baselines defaults, 50 updates / 100 steps.
_DDPG_TASK = {
    "steps": 3_000_000,
    "steps_per_iteration": 100,
    "updates_per_iteration": 50,
    # Fine enough to show a success around 100k steps (SPEC 2.1), with a greedy evaluation
    # of several episodes at every point (batched, so not several times slower).
    "eval_every": 10_000,
    "eval_episodes": 5,
    "stats_window": 10,
    # The reward_machines code runs Baselines' DDPG with its defaults: adaptive parameter
    # noise 0.2 and observation normalisation.
    "ddpg": {"noise": "adaptive-param_0.2"},
}

# The reward_machines code's ``half_cheetah_environment()`` overrides two Baselines defaults
# for the cheetah tasks (SPEC 2.2): batch 100 and no observation normalisation.
_CHEETAH_DDPG = {"batch_size": 100, "normalize_obs": False}

# SPEC 2.3: tabular Q-learning, lr 0.5, epsilon 0.1, optimistic 2.0, gamma 0.9, 1e5 steps;
# training curves use a running mean over the last 100 episodes (400 for the round robin).
_OFFICE_TASK = {
    "steps": 100_000,
    "steps_per_iteration": 1,
    "updates_per_iteration": 1,
    "eval_points": 50,
    "eval_episodes": 1,
    "stats_window": 100,
    "replay_capacity": 1,
    "qlearning": {},
}


def learner_for(env_name: str) -> str:
    return "qlearning" if env_name.startswith(("office", "craft")) else "ddpg"


def task_defaults(env_name: str) -> dict[str, Any]:
    if learner_for(env_name) == "qlearning":
        out = dict(_OFFICE_TASK)
        if env_name == "office":
            out["stats_window"] = 400
        return out
    out = dict(_DDPG_TASK)
    if env_name.startswith("cheetah"):
        out["ddpg"] = {**out["ddpg"], **_CHEETAH_DDPG}
    return out
