"""``rmjax rm ...``: inspect reward machine files (show, transition table, DOT text or a
drawing, check, convert to the native format).

``FILE`` is a path to a ``.txt`` (original format) or ``.rm`` (native) file, or the name of
a built-in RM (``office_t3``, ``swimmer_circle``, ... as listed by ``rmjax.rm.builtin_names``)
when no such file exists.
"""

from __future__ import annotations

import json
import os
import pathlib

import click
from rich.console import Console
from rich.table import Table

from rmjax.cli import cli
from rmjax.errors import UserError
from rmjax.rm import RewardMachine, builtin, builtin_names, load, potentials, transition_rows
from rmjax.rm.draw import ENGINES, IMAGE_FORMATS, draw, to_dot

DOT_SUFFIXES = (".dot", ".gv")


def load_rm_arg(file: str) -> RewardMachine:
    """A file path, or a built-in RM's name when no such file exists."""
    if not os.path.exists(file):
        if file in builtin_names():
            return builtin(file)
        if not pathlib.Path(file).suffix:
            raise UserError(f"no such file or built-in reward machine (built-in: "
                            f"{', '.join(builtin_names())})", path=file)
    return load(file)


def _fmt_number(x: float) -> str:
    return f"{x:g}"


def _state(u) -> str:
    return str(u)


@cli.group("rm")
def rm_group() -> None:
    """Inspect reward machine files (.txt original format, .rm native format)."""


@rm_group.command("show")
@click.argument("file")
@click.option("--gamma", "gamma_rs", type=float, default=0.9, show_default=True,
              help="Discount of the RS value iteration that gives the potentials.")
def show(file: str, gamma_rs: float) -> None:
    """Readable summary: states, propositions, edges, terminal states, RS potentials."""
    rm = load_rm_arg(file)
    phi = potentials(rm, gamma_rs)
    console = Console(soft_wrap=False)
    fmt = {"original": "original text format", "native": "native format"}.get(
        rm.source_format, rm.source_format)
    console.print(f"[bold]{rm.name}[/bold] ({fmt}, {rm.path})")
    matching = ("first matching edge in file order wins" if rm.matching == "first"
                else "guards out of a state are disjoint")
    unmatched = {"fall-off": "falls off (episode ends, reward 0)",
                 "stay": "stays (reward 0)",
                 "error": "impossible (guards cover every label)"}[rm.unmatched]
    info = Table(show_header=False, box=None)
    info.add_row("initial", _state(rm.initial))
    info.add_row("terminal", ", ".join(map(_state, rm.terminal)) or "(none)")
    info.add_row("props", " ".join(rm.props) or "(none)")
    info.add_row("features", " ".join(rm.feature_names) or "(none: constant rewards)")
    info.add_row("matching", matching)
    info.add_row("unmatched label", unmatched)
    console.print(info)

    states = Table(title="States", title_justify="left")
    states.add_column("index", justify="right")
    states.add_column("state")
    states.add_column("role")
    states.add_column(f"Phi (gamma_rs={gamma_rs:g})", justify="right")
    for i, u in enumerate(rm.states):
        states.add_row(str(i), _state(u), "initial" if u == rm.initial else "",
                       f"{phi[u]:.6g}")
    for u in rm.terminal:
        states.add_row(str(len(rm.states)), _state(u), "terminal", "0")
    console.print(states)

    edges = Table(title="Edges", title_justify="left")
    for col in ("line", "from", "to", "guard", "reward"):
        edges.add_column(col, justify="right" if col == "line" else "left")
    for e in rm.edges:
        to = _state(e.target) + (" (terminal)" if rm.is_terminal(e.target) else "")
        reward = e.reward.function or e.reward.to_text()
        if e.reward.function and e.reward.constant:
            reward += f" + {_fmt_number(e.reward.constant)}"
        edges.add_row("" if e.line is None else str(e.line), _state(e.source), to,
                      e.formula_text, reward)
    console.print(edges)


@rm_group.command("table")
@click.argument("file")
@click.option("--json", "as_json", is_flag=True,
              help="Print one JSON object (props, initial, states, terminal, transitions).")
def table(file: str, as_json: bool) -> None:
    """The full transition table: one row per non-terminal state and label."""
    rm = load_rm_arg(file)
    rows = transition_rows(rm)
    if as_json:
        doc = {"props": list(rm.props), "initial": rm.initial, "states": list(rm.states),
               "terminal": list(rm.terminal), "transitions": rows}
        click.echo(json.dumps(doc))
        return
    out = Table(title=f"{rm.name}: transitions (props {' '.join(rm.props) or '(none)'})",
                title_justify="left")
    for col in ("u", "label", "next", "reward", "reward_fn", "done"):
        out.add_column(col)
    for r in rows:
        out.add_row(_state(r["u"]), r["label"] or "-",
                    "fall-off" if r["next"] is None else _state(r["next"]),
                    _fmt_number(r["reward"]), r["reward_fn"] or "", "yes" if r["done"] else "")
    Console(soft_wrap=False).print(out)


@rm_group.command("dot")
@click.argument("file")
@click.option("-o", "--output", type=click.Path(dir_okay=False),
              help="Write to this file: .dot/.gv (DOT text) or a .png/.svg/.pdf drawing. "
                   "Without it, DOT goes to stdout.")
@click.option("--engine", type=click.Choice(ENGINES), default="auto", show_default=True,
              help="Who draws an image: Graphviz's `dot` program, or matplotlib (no system "
                   "program needed); auto: Graphviz where `dot` is on PATH, else matplotlib.")
def dot(file: str, output: str | None, engine: str) -> None:
    """The RM as Graphviz DOT text, or drawn as an image (no Graphviz needed)."""
    rm = load_rm_arg(file)
    if output is None:
        click.echo(to_dot(rm), nl=False)
        return
    suffix = pathlib.Path(output).suffix.lower()
    if suffix in DOT_SUFFIXES:
        _write(output, to_dot(rm))
        return
    if suffix.lstrip(".") not in IMAGE_FORMATS:
        raise UserError(f"unknown output type {suffix or '(none)'!r}: expected .dot, .gv, "
                        + ", ".join("." + f for f in IMAGE_FORMATS), path=output)
    used = draw(rm, output, engine=engine)
    click.echo(f"wrote {output} ({used})", err=True)


def _write(path: str, text: str) -> None:
    try:
        with open(path, "w", encoding="utf-8") as f:
            f.write(text)
    except OSError as exc:
        raise UserError(f"cannot write: {exc.strerror}", path=path) from None


def task_fit_lines(env_name: str, rm: RewardMachine) -> list[str]:
    """``rm`` as the ``rm`` option of task ``env_name``: a one-line UserError where the task
    does not label its propositions or provide its reward terms; else what the task makes of
    it (for the grid tasks, the exact oracle's optimal steps)."""
    import rmjax.envs
    from rmjax.envs import registry
    from rmjax.hostenv import is_host_task

    registry.check(env_name)
    task = rmjax.envs.make_task(env_name, rm=rm)  # the props/features check of every task
    lines = [f"  task {env_name}: the RM fits (propositions it labels: "
             f"{' '.join(task.prop_names) or '(none)'})"]
    if is_host_task(env_name):
        return lines
    from rmjax.envs.grid_oracle import grid_oracle_of, is_grid_env

    env = rmjax.envs.make(env_name, rm=rm)
    if not is_grid_env(env):  # the exact oracle is the grid worlds'
        return lines
    oracle = grid_oracle_of(env)
    if oracle is None:
        lines.append("  oracle: no episode on this grid is rewarded (the RM's reward cannot "
                     "be reached)")
    else:
        lines.append(f"  oracle: optimal steps {oracle.optimal_steps}, optimal reward / step "
                     f"{oracle.optimal_reward_per_step:.6g}")
    return lines


@rm_group.command("check")
@click.argument("file")
@click.option("--strict", is_flag=True, help="Exit with status 1 when there are warnings.")
@click.option("--env", "env_name", default=None, metavar="TASK",
              help="Also check FILE as TASK's reward machine (env_options.rm): its "
                   "propositions and reward terms; the grid tasks print the oracle's optimal "
                   "steps.")
def check(file: str, strict: bool, env_name: str | None) -> None:
    """Validate FILE: its size (states, propositions, edges) and any warnings (unreachable
    states, dead ends, unused propositions, edges never taken). A malformed file, or with
    --env one that does not fit the task, is a one-line error (exit status 2)."""
    from rmjax.rm.lint import lint

    rm = load_rm_arg(file)
    fit = task_fit_lines(env_name, rm) if env_name is not None else []
    result = lint(rm)
    fmt = {"original": "original text format", "native": "native format"}.get(
        rm.source_format, rm.source_format)
    click.echo(f"{rm.path or file}: ok ({fmt}, rm {rm.name})")
    click.echo(f"  states: {result.num_states} non-terminal (initial {rm.initial}), "
               f"{result.num_terminal} terminal"
               + (f" ({', '.join(map(str, rm.terminal))})" if rm.terminal else ""))
    click.echo(f"  propositions: {result.num_props}"
               + (f" ({' '.join(rm.props)}); {result.num_labels} labels" if rm.props else ""))
    click.echo(f"  edges: {result.num_edges}")
    click.echo(f"  reward features: {' '.join(rm.feature_names) or 'none (constant rewards)'}")
    for line in fit:
        click.echo(line)
    if not result.warnings:
        click.echo("  no warnings")
        return
    for w in result.warnings:
        click.echo(f"warning: {w}")
    if strict:
        raise SystemExit(1)


@rm_group.command("convert")
@click.argument("file")
@click.option("--to", "fmt", type=click.Choice(["native"]), default="native", show_default=True,
              help="Target format (native: the .rm format of docs/rm_format.md).")
@click.option("-o", "--output", type=click.Path(dir_okay=False),
              help="Write to this .rm file (default: stdout).")
def convert(file: str, fmt: str, output: str | None) -> None:
    """Write FILE (either format, or a built-in name) in the native format; the result
    compiles to the same transition and reward tables."""
    import numpy as np

    from rmjax.rm import compile_tables, parse_native, to_native_text

    rm = load_rm_arg(file)
    text = to_native_text(rm)
    again = parse_native(text, output or "<converted>")
    a, b = compile_tables(rm), compile_tables(again)
    same = a.props == b.props and all(
        np.array_equal(getattr(a, f), getattr(b, f))
        for f in ("next_state", "reward_const", "reward_weights", "falls_off"))
    if not same:  # pragma: no cover - to_native_text guarantees it
        raise UserError("the native text does not reproduce the RM's tables (please report "
                        "this as a bug)", path=file)
    if output is None:
        click.echo(text, nl=False)
        return
    if pathlib.Path(output).suffix != ".rm":
        raise UserError("the native format's files end in .rm (rmjax.rm.load picks the "
                        "parser by extension)", path=output)
    _write(output, text)
    click.echo(f"wrote {output}", err=True)
