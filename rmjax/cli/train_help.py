"""The epilog of ``rmjax train --help``: the registered tasks and every config key.

Built when the help is shown (not at import: the learner tables' keys come from the learner
modules), from the same sources as the validation: :func:`rmjax.envs.names`,
:class:`rmjax.train.config.TrainConfig` and the learner registry. :func:`attach` hooks it on
the ``train`` command.
"""

from __future__ import annotations

import typing

import click

def _default_text(field) -> str:
    if field.is_required():
        return "required"
    if field.default_factory is not None or field.default is None:
        return ""
    return f"default {field.default!r}" if isinstance(field.default, str) \
        else f"default {field.default}"


def _field_help(field) -> str:
    parts = [field.description or ""]
    if typing.get_origin(field.annotation) is typing.Literal:
        parts.append("one of " + ", ".join(map(str, typing.get_args(field.annotation))))
    parts.append(_default_text(field))
    return "; ".join(p for p in parts if p) or "-"


def task_rows() -> list[tuple[str, str]]:
    from rmjax.envs import registry
    from rmjax.train.defaults import default_learner

    return [(name, f"default learner {default_learner(name)}")
            for name in registry.names()] + [
        ("FILE.py:FUNCTION", "a user task by import path, or package.module:FUNCTION "
                             "(docs/tasks.md)")]


def config_rows() -> list[tuple[str, str]]:
    from rmjax.train.config import TrainConfig

    rows = []
    for name, field in TrainConfig.model_fields.items():
        if name == "env":
            rows.append((name, "the task: one of the Tasks above (required)"))
            continue
        if name == "env_options":
            rows.append((name, "task options table, e.g. --set env_options.episode_length=200, "
                               "--set env_options.rm=my_task.rm (any task, either RM format)"))
            continue
        rows.append((name, _field_help(field)))
    return rows


def learner_rows() -> list[tuple[str, str]]:
    from rmjax.train.config import learner_keys, learner_tables

    rows = []
    for table in learner_tables():
        try:
            keys = learner_keys(table)
        except (ValueError, ImportError):  # a table no registered learner uses (yet)
            continue
        rows.append((table, ", ".join(keys)))
    return rows


def format_train_epilog(ctx: click.Context, formatter: click.HelpFormatter) -> None:
    """``Command.format_epilog`` for ``train``: tasks, config keys, learner tables."""
    with formatter.section("Tasks (ENV; `rmjax env show ENV` for one)"):
        formatter.write_dl(task_rows())
    with formatter.section("Config keys (--set KEY=VALUE, or in experiment files)"):
        formatter.write_dl(config_rows())
    with formatter.section("Learner settings (--set TABLE.KEY=VALUE; docs/learners.md)"):
        formatter.write_dl(learner_rows())


def attach(command: click.Command) -> None:
    """Show the tasks and config keys after ``command``'s options."""
    command.format_epilog = format_train_epilog  # an instance attribute: (ctx, formatter)
