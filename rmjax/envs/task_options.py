"""Options shared by the tasks: ``env_options`` checked into values.

- :func:`check_options`: unknown keys are one-line :class:`UserError`\\ s listing the valid ones.
- :func:`load_rms`: the ``rm`` option, one RM file (a single task) or a list of files (a round
  robin, the next task at every reset), in either format (``.txt``: the original text format,
  ``.rm``: the native one). A name without a path separator that is no file but a built-in
  RM (``craft_t3``) loads the built-in one; a :class:`~rmjax.rm.RewardMachine` is taken as
  it is. Bad paths or malformed files are one-line errors naming the file.
- :func:`check_rm_fits`: every RM only uses propositions the world labels and reward terms
  (features) it provides (the grid and water worlds provide none).
- :func:`task_rm`: all of the above, compiled: what a task factory calls with its ``rm``
  option (every built-in task takes one).
- :func:`map_path`: the ``map`` option, a built-in map number or a path to a map file.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Iterable, Mapping, Sequence

from rmjax import rm as rm_lib
from rmjax.errors import UserError, did_you_mean

ASSETS = pathlib.Path(__file__).resolve().parent / "assets"


def check_options(task: str, options: Mapping, valid: Iterable[str]) -> None:
    valid = sorted(valid)
    for key in options:
        if key not in valid:
            raise UserError(f"environment '{task}': unknown option '{key}'"
                            f"{did_you_mean(key, valid)} (valid options: {', '.join(valid)})")


def _load_one(task: str, entry) -> rm_lib.RewardMachine:
    if isinstance(entry, rm_lib.RewardMachine):
        return entry
    if not isinstance(entry, (str, os.PathLike)) or not str(entry).strip():
        raise UserError(f"environment '{task}': option 'rm': expected a reward machine file "
                        f"path or a list of paths, got {entry!r}")
    path = str(entry)
    if (not os.path.exists(path) and os.sep not in path and "/" not in path
            and pathlib.Path(path).stem in rm_lib.builtin_names()):
        return rm_lib.builtin(path)
    return rm_lib.load(path)  # one-line UserError "path: ..." for a missing/bad file


def load_rms(task: str, option, default: Sequence[str]) -> tuple[list[rm_lib.RewardMachine],
                                                                  list[str]]:
    """The RMs of the ``rm`` option (``None``: the built-ins ``default``) and their sources."""
    if option is None:
        return [rm_lib.builtin(n) for n in default], list(default)
    entries = list(option) if isinstance(option, (list, tuple)) else [option]
    if not entries:
        raise UserError(f"environment '{task}': option 'rm': expected at least one reward "
                        "machine file")
    machines = [_load_one(task, e) for e in entries]
    return machines, [_source(e) for e in entries]


def _source(entry) -> str:
    if isinstance(entry, rm_lib.RewardMachine):
        return entry.path or entry.name
    return str(entry)


def check_rm_fits(task: str, machines: Sequence[rm_lib.RewardMachine], sources: Sequence[str],
                  prop_names: Sequence[str], world: str,
                  features: Sequence[str] = ()) -> None:
    for machine, source in zip(machines, sources):
        missing = sorted(set(machine.props) - set(prop_names))
        if missing:
            raise UserError(f"the reward machine uses propositions {missing} that {world} does "
                            f"not label (its propositions: {' '.join(prop_names)})", path=source)
        unknown = [f for f in machine.feature_names if f not in features]
        if unknown and not features:
            raise UserError(f"the reward machine uses reward terms {list(machine.feature_names)} "
                            f"that {world} does not provide (it provides none: use constant "
                            "rewards)", path=source)
        if unknown:
            raise UserError(f"the reward machine uses reward terms {unknown} that {world} does "
                            f"not provide (it provides: {' '.join(features)})", path=source)


def task_rm(task: str, option, default: Sequence[str], prop_names: Sequence[str], world: str,
            *, features: Sequence[str] = (), gamma_rs: float = 0.9):
    """The compiled RM of a task's ``rm`` option (``None``: the built-ins ``default``; a
    :class:`~rmjax.rm.CompiledRM` is taken as it is), checked against what the world labels
    and provides, and the sources it came from."""
    if isinstance(option, rm_lib.CompiledRM):
        return option, ["<compiled>"]
    machines, sources = load_rms(task, option, default)
    check_rm_fits(task, machines, sources, prop_names, world, features)
    compiled = rm_lib.compile_rm(machines[0] if len(machines) == 1 else machines,
                                 gamma_rs=gamma_rs)
    return compiled, sources


def rm_description(world: str, sources: Sequence[str]) -> str:
    """``"<world>, task <source>"``, or the round robin's size when there are several RMs."""
    if len(sources) == 1:
        return f"{world}, task {sources[0]}"
    return f"{world}, round robin of {len(sources)} tasks (next task at every reset)"


def map_path(task: str, option, kind: str, pattern: str, count: int) -> pathlib.Path:
    """The file of the ``map`` option: ``0 .. count-1`` (``assets/<kind>/<pattern>``) or a path."""
    if isinstance(option, int) and not isinstance(option, bool):
        if not 0 <= option < count:
            raise UserError(f"environment '{task}': option 'map': expected a built-in map "
                            f"number 0..{count - 1} or a map file path, got {option}")
        return ASSETS / kind / pattern.format(option)
    if isinstance(option, (str, os.PathLike)) and str(option).strip():
        text = str(option)
        if text.isdigit():  # "3" from a command line
            return map_path(task, int(text), kind, pattern, count)
        path = pathlib.Path(text)
        if not path.is_file():
            raise UserError("no such map file" if not path.exists() else
                            "is not a file, expected a map file", path=text)
        return path
    raise UserError(f"environment '{task}': option 'map': expected a built-in map number "
                    f"0..{count - 1} or a map file path, got {option!r}")


def episode_length(task: str, options: Mapping, default: int) -> int:
    value = options.get("episode_length", default)
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise UserError(f"environment '{task}': option 'episode_length': expected a positive "
                        f"integer, got {value!r}")
    return value


def gamma_rs(task: str, options: Mapping, default: float) -> float:
    value = options.get("gamma_rs", default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value < 1:
        raise UserError(f"environment '{task}': option 'gamma_rs': expected a number in "
                        f"[0, 1), got {value!r}")
    return float(value)


def time_limit_terminal(task: str, options: Mapping) -> bool:
    value = options.get("time_limit_terminal", False)
    if not isinstance(value, bool):
        raise UserError(f"environment '{task}': option 'time_limit_terminal': expected true or "
                        f"false, got {value!r}")
    return value
