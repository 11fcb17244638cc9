"""Per-task defaults: what a reproduction of the paper's setting uses unless overridden.

A run's settings start from its learner's defaults (``LearnerSpec.task_defaults``, in the
learner's file), then the task's own adjustments below. The learner is ``config.learner``, or
the one the task declares (:func:`rmjax.envs.registry.default_learner`).
"""

from __future__ import annotations

from typing import Any

from rmjax.train.config import merge

# The reward_machines code's ``half_cheetah_environment()`` overrides two Baselines defaults
# for the cheetah tasks (SPEC 2.2): batch 100 and no observation normalisation.
_CHEETAH_DDPG = {"batch_size": 100, "normalize_obs": False}


def default_learner(env_name: str) -> str:
    from rmjax.envs.registry import default_learner as task_default

    return task_default(env_name)


def learner_name(config) -> str:
    """The learner a config runs: its ``learner`` key, else the task's default."""
    return config.learner or default_learner(config.env)


def task_defaults(env_name: str, learner: str | None = None) -> dict[str, Any]:
    """Run settings for ``env_name`` with ``learner`` (default: the task's learner)."""
    from rmjax.agents import registry

    learner = learner or default_learner(env_name)
    try:
        spec = registry.get(learner)
    except KeyError:
        return {}  # resolve_config reports the unknown learner
    out = merge(spec.task_defaults, {})
    if spec.name != learner or spec.option_defaults:
        out[spec.table] = {**spec.option_defaults, **out.get(spec.table, {})}
    out.setdefault(spec.table, {})
    if env_name.startswith("cheetah") and spec.table == "ddpg":
        out["ddpg"] = {**out["ddpg"], **_CHEETAH_DDPG}
    if env_name == "office":  # SPEC 2.3: the round robin's curves average 400 episodes
        out["stats_window"] = 400
    return out
