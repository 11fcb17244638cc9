"""Per-task defaults: what a reproduction of the paper's setting uses unless overridden.

A run's settings start from its learner's defaults (``LearnerSpec.task_defaults``, in the
learner's file), then the task's own adjustments, which its registry entry carries
(:class:`rmjax.envs.registry.TaskEntry`: ``learner_defaults`` for the learner's table, e.g.
the cheetah's DDPG batch, and ``run_defaults``, e.g. the office round robin's
``stats_window``). The learner is ``config.learner``, or the one the task declares
(:func:`default_learner`). For a task given by import path the defaults
also name that learner (``learner``), so that every layer runs the one the task declares.
"""

from __future__ import annotations

from typing import Any

from rmjax.train.config import merge


def default_learner(env_name: str) -> str:
    """The learner task ``env_name`` declares, else the registry's default for its action
    space (an import-path task that declares none: built once to find it)."""
    from rmjax.agents import registry
    from rmjax.envs import registry as tasks

    declared = tasks.entry(env_name).default_learner
    return declared if declared is not None else registry.default_for(
        tasks.action_space(env_name))


def task_learner(env_name: str | None):
    """The spec of task ``env_name``'s own learner, or None (no task, or one that cannot be
    looked up): what a learner family (HRM) picks its member by."""
    from rmjax.agents import registry

    if not env_name:
        return None
    try:
        return registry.get(default_learner(env_name))
    except Exception:  # noqa: BLE001 - an unknown task: the family decides by action space
        return None


def learner_name(config) -> str:
    """The learner a config runs: its ``learner`` key, else the task's default."""
    return config.learner or default_learner(config.env)


def task_defaults(env_name: str, learner: str | None = None) -> dict[str, Any]:
    """Run settings for ``env_name`` with ``learner`` (default: the task's learner)."""
    from rmjax.agents import registry
    from rmjax.envs import registry as tasks

    entry = tasks.entry(env_name)
    declared = learner is None
    learner = learner or default_learner(env_name)
    try:
        spec = registry.get(learner)
    except KeyError:
        return {}  # resolve_config reports the unknown learner
    if spec.variant is not None:  # a family (HRM): the member for this task's default kind
        spec = spec.variant(task_learner(env_name), None, {})
    out = merge(spec.task_defaults, {})
    if spec.name != learner or spec.option_defaults:
        out[spec.table] = {**spec.option_defaults, **out.get(spec.table, {})}
    out.setdefault(spec.table, {})
    if spec.table in entry.learner_defaults:
        out[spec.table] = {**out[spec.table], **entry.learner_defaults[spec.table]}
    out = merge(out, dict(entry.run_defaults))
    if declared and tasks.is_import_path(env_name):
        out["learner"] = learner
    return out


def default_algo(env_name: str, learner: str | None = None) -> str:
    """The algorithm a run gets when it names none: ``crm``, or ``cpb`` when its learner
    (``learner``, else the task's own) is one that CRM does not combine with: an on-policy
    (PPO) or hierarchical (HRM) learner (:func:`rmjax.experience.algorithms.default_for`)."""
    from rmjax.agents import registry
    from rmjax.experience import algorithms

    try:
        driver = registry.get(learner or default_learner(env_name)).driver
    except KeyError:  # an unknown learner: resolve_config reports it
        driver = None
    return algorithms.default_for(driver)



def resolve_like_cli(env: str, *, algo: str | None = None, learner: str | None = None,
                     seeds: int = 1, steps: int | None = None, overrides: dict | None = None,
                     source: str = "--set"):
    """The config ``rmjax train ENV --algo ALGO --learner L --seeds N --steps S --set ...``
    resolves to: the task's defaults for its (or ``learner``'s) learner, then these values,
    then ``overrides`` (nested dicts or dotted keys, as ``--set`` gives them)."""
    from rmjax.train.config import merge, resolve_config

    overrides = dict(overrides or {})
    if learner is not None:
        overrides["learner"] = learner
    named = overrides.get("learner")
    named = named if isinstance(named, str) else None
    values = merge(task_defaults(env, named), {
        "env": env, "algo": algo or default_algo(env, named), "seeds": seeds})
    if steps is not None:
        values["steps"] = steps
    return resolve_config(merge(values, overrides), source=source)
