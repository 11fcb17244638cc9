"""The ``rmjax`` command line: a thin layer over the library.

Each command group lives in its own module and registers itself on :data:`cli`. User errors
(:class:`rmjax.errors.UserError`, bad options) print one line and exit with status 2.
"""

from __future__ import annotations

import importlib
import sys

import click

from rmjax import __version__
from rmjax.errors import UserError


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, "--version", prog_name="rmjax",
                      message="%(prog)s %(version)s")
def cli() -> None:
    """Reinforcement learning with reward machines in JAX: train, sweep, report, eval."""


# Modules that add commands to `cli` (each defines its click group/commands on import).
COMMAND_MODULES = [
    "rmjax.cli.rm_cmd",
    "rmjax.cli.train_cmd",
    "rmjax.cli.sweep_cmd",
    "rmjax.cli.env_cmd",
    "rmjax.cli.eval_cmd",
    "rmjax.cli.export_cmd",
]

for _name in COMMAND_MODULES:
    importlib.import_module(_name)

if "train" in cli.commands:  # `rmjax train --help` lists the tasks and config keys
    from rmjax.cli.train_help import attach as _attach_train_help

    _attach_train_help(cli.commands["train"])


_NO_ARGS_IS_HELP = getattr(click.exceptions, "NoArgsIsHelpError",
                           getattr(click.exceptions, "NoArgsIsHelp", ()))


def _fail(message: str) -> None:
    click.echo(f"rmjax: error: {message}".replace("\n", " "), err=True)
    sys.exit(2)


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``rmjax`` script."""
    try:
        rv = cli.main(args=argv, prog_name="rmjax", standalone_mode=False)
    except UserError as exc:
        _fail(str(exc))
    except _NO_ARGS_IS_HELP as exc:  # a group called without a subcommand
        click.echo(exc.ctx.get_help() if exc.ctx else str(exc))
        sys.exit(0)
    except click.UsageError as exc:
        cmd = exc.ctx.command_path if exc.ctx else "rmjax"
        _fail(f"{exc.format_message()} (see '{cmd} --help')")
    except click.ClickException as exc:
        _fail(exc.format_message())
    except click.exceptions.Abort:
        _fail("aborted")
    except KeyboardInterrupt:
        click.echo("rmjax: interrupted", err=True)
        sys.exit(130)
    sys.exit(rv if isinstance(rv, int) else 0)
