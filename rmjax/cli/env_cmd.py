"""``rmjax env ...``: list the registered environments and show one (sizes, episode, RM)."""

from __future__ import annotations

import os

import click
import numpy as np
from rich.console import Console
from rich.table import Table

from rmjax.cli import cli

@cli.group("env")
def env_group() -> None:
    """Inspect the registered environments (tasks = environment + reward machine)."""


@env_group.command("list")
def list_command() -> None:
    """The registered environment names."""
    import rmjax.envs

    for name in rmjax.envs.names():
        click.echo(name)


def _fmt(x: float) -> str:
    return f"{x:g}"


def compact_rm_table(rm) -> Table:
    """Edges of a compiled RM: one row per (state, next state, reward) with its label count."""
    import numpy as np

    ns = np.asarray(rm.next_state)
    rc = np.asarray(rm.reward_const)
    rw = np.asarray(rm.reward_weights)
    fo = np.asarray(rm.falls_off)
    U, L = rm.num_states, rm.num_labels
    names = list(rm.state_names) + ["(terminal)"]
    t = Table(title="RM transitions (compiled)", title_justify="left")
    for col in ("from", "to", "reward", "labels"):
        t.add_column(col)
    for u in range(U):
        groups: dict[tuple, list[int]] = {}
        for lab in range(L):
            terms = [_fmt(rc[u, lab])] if rc[u, lab] or not rw[u, lab].any() else []
            terms += [f"{_fmt(w)}*{f}" for w, f in zip(rw[u, lab], rm.feature_names) if w]
            to = "fall-off" if fo[u, lab] else names[int(ns[u, lab])]
            groups.setdefault((to, " + ".join(terms)), []).append(lab)
        for (to, reward), labs in groups.items():
            t.add_row(names[u], to, reward, f"{len(labs)} of {L}")
    return t


def _show_rm(console: Console, name: str, task, rm_option=None) -> None:
    from rmjax.envs import registry

    # The RM file(s) the task runs (the built-in ones, or the rm option's), for the readable
    # edge table.
    if rm_option is None:
        sources = registry.entry(name).builtin_rms
    else:
        entries = rm_option if isinstance(rm_option, (list, tuple)) else [rm_option]
        sources = [str(e) for e in entries] if all(
            isinstance(e, (str, os.PathLike)) for e in entries) else ()
    try:
        from rmjax.cli import rm_cmd
    except ImportError:  # pragma: no cover
        rm_cmd = None
    show = getattr(rm_cmd, "show", None)
    if sources and show is not None and getattr(show, "callback", None) is not None:
        for src in sources:
            show.callback(src, 0.9)
        return
    console.print(f"props: {' '.join(task.rm.props) or '(none)'}")
    console.print(compact_rm_table(task.rm))


def _env_options(pairs) -> dict:
    """``--set env_options.KEY=VALUE`` pairs as the task's options (other keys: an error)."""
    from rmjax.errors import UserError
    from rmjax.train.config import parse_set_options

    values = parse_set_options(pairs)
    other = sorted(k for k in values if k != "env_options")
    if other:
        raise UserError(f"--set: key '{other[0]}': env show takes task options only "
                        "(--set env_options.KEY=VALUE, e.g. env_options.rm=my_task.rm)")
    options = values.get("env_options", {})
    if not isinstance(options, dict):
        raise UserError("--set: env_options is a table: --set env_options.KEY=VALUE")
    return options


@env_group.command("show")
@click.argument("name")
@click.option("--set", "overrides", multiple=True, metavar="env_options.KEY=VALUE",
              help="a task option, e.g. --set env_options.rm=my_task.rm (repeatable): the "
                   "task as a run with these options makes it")
def show_command(name: str, overrides) -> None:
    """Observation / action sizes, episode length, labels and the reward machine of NAME
    (a registered task or an import path 'package.module:function' / 'file.py:function')."""
    import rmjax.envs
    from rmjax.envs import registry
    from rmjax.hostenv import is_host_task

    registry.check(name)
    options = _env_options(overrides)
    if is_host_task(name):
        _show_host_task(name, options)
        return
    env = rmjax.envs.make(name, **options)  # a user RM that does not fit: one-line error
    task = env.task
    console, info = _title_and_table(task)
    info.add_row("observation (env)", str(env.env_observation_size))
    info.add_row("observation (env + RM one-hot)",
                 f"{env.observation_size} (= {env.env_observation_size} + "
                 f"{env.num_rm_states})")
    info.add_row("action size", str(env.action_size))
    info.add_row("episode length", str(task.episode_length))
    info.add_row("base env", f"{type(env.unwrapped).__name__} (backend {env.backend})")
    info.add_row("propositions (labels)", " ".join(task.prop_names) or "(none)")
    _rm_rows(info, task.rm)
    info.add_row("tasks (round robin)", str(int(task.rm.initial_states.shape[0])))
    from rmjax.envs.grid_oracle import grid_oracle_of

    oracle = grid_oracle_of(env)  # the grid worlds' exact oracle, else None
    if oracle is not None:
        info.add_row("oracle: optimal steps", str(oracle.optimal_steps))
        info.add_row("oracle: optimal reward / step", f"{oracle.optimal_reward_per_step:.6g}")
    console.print(info)
    _show_rm(console, name, task, options.get("rm"))


def _title_and_table(task) -> tuple[Console, Table]:
    """The task's title line, printed, and the empty facts table that follows it."""
    console = Console(soft_wrap=False)
    console.print(f"[bold]{task.name}[/bold]" + (f": {task.description}" if task.description
                                                    else ""))
    return console, Table(show_header=False, box=None)


def _rm_rows(info: Table, rm) -> None:
    info.add_row("RM states", f"{rm.num_states} ({', '.join(rm.state_names)}) "
                 "+ 1 absorbing terminal")
    info.add_row("RM props", " ".join(rm.props) or "(none)")
    info.add_row("reward features", " ".join(rm.feature_names) or "(none)")


def _show_host_task(name: str, options: dict) -> None:
    """``rmjax env show`` for a host-environment task (ViZDoom: docs/host_envs.md)."""
    import rmjax.envs
    from rmjax.train.defaults import task_defaults

    task = rmjax.envs.make_task(name, **options)
    lab = task.labeller
    console, info = _title_and_table(task)
    obs = f"{task.obs_shape[0]} values, {np.dtype(task.obs_dtype).name}"
    if task.frame_shape is not None:
        H, W, C = task.frame_shape
        obs += f" ({C} stacked {W} x {H} grey frames)"
    info.add_row("observation (env)", obs)
    info.add_row("actions", f"{task.num_actions} (discrete)")
    info.add_row("episode length", str(task.episode_length))
    info.add_row("base env", "host environment in worker processes (the host loop)")
    info.add_row("labeller propositions", " ".join(lab.prop_names) or "(none)")
    info.add_row("labeller reward terms", " ".join(lab.feature_names) or "(none)")
    info.add_row("labeller events", " ".join(lab.event_names) or "(none)")
    _rm_rows(info, task.rm)
    defaults = task_defaults(name)
    learner = rmjax.envs.registry.entry(name).default_learner or "qlearning"
    info.add_row("default learner", f"{learner} ({defaults.get('num_envs', 1)} environments "
                 "per seed)")
    console.print(info)
    _show_rm(console, name, task, options.get("rm"))
