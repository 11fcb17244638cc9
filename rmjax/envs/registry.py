"""Task registry: names -> :class:`~rmjax.envs.base.Task` factories -> product environments.

``make_task(name, **overrides)`` builds the task (environment, labels, features, compiled RM,
episode length); ``make(name, **overrides)`` wraps it in :class:`RMProductEnv`; ``names()``
lists the registered names. Factories are imported lazily, so listing names (or building an
office task) never imports MJX; ``overrides`` are a config's ``env_options``. Each name has
a :class:`TaskEntry`: its factory plus what the rest of the code needs to know about the
task (default learner, run defaults, the report's metric and plots); nothing else looks at
task names. A name may also be an import path to a function returning a :class:`Task`
(``package.module:function`` or ``path/to/file.py:function``); :func:`register` adds one
under a name. The options each task takes and the attributes a user task may declare:
docs/tasks.md, "Module notes: registry".
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import importlib
import importlib.util
import os
import pathlib
import re
import sys
from collections.abc import Mapping
from typing import Any, Callable

from rmjax.envs.base import Task
from rmjax.errors import UserError

TaskFactory = Callable[..., Task]

# Report plots an entry may ask for (rmjax.report.markdown draws them).
REPORT_PLOTS = ("swimmer_path",)
NORMALIZED_METRIC = "normalized_reward_per_step"


@dataclasses.dataclass(frozen=True)
class TaskEntry:
    """A task as the registry knows it.

    - ``factory``: ``factory(*args, **overrides) -> Task``, or ``"module:function"``
      (imported on first use);
    - ``default_learner``: the learner a config without ``learner`` runs (``None``: by the
      task's :func:`action_space`, :func:`rmjax.train.defaults.default_learner`);
    - ``run_defaults``: run settings over the learner's own task defaults
      (:func:`rmjax.train.defaults.task_defaults`), e.g. ``{"stats_window": 400}``;
    - ``learner_defaults``: learner table -> settings merged into that table when the run's
      learner uses it, e.g. ``{"ddpg": {"batch_size": 100}}``;
    - ``report_metric``: the report's ``metric = "auto"`` for this task;
    - ``report_plots``: extra report plots (:data:`REPORT_PLOTS`);
    - ``builtin_rms``: the built-in RMs the task runs by default (``rmjax env show`` prints
      them as written);
    - ``host``: a host-environment task (:mod:`rmjax.hostenv`), run by the host loop
      (:mod:`rmjax.train.host_loop`) instead of the jitted one.
    """

    factory: TaskFactory | str
    args: tuple = ()
    default_learner: str | None = "ddpg"
    run_defaults: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    learner_defaults: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)
    report_metric: str = "reward_per_step"
    report_plots: tuple[str, ...] = ()
    builtin_rms: tuple[str, ...] = ()
    host: bool = False

    def __post_init__(self):
        assert all(p in REPORT_PLOTS for p in self.report_plots), self.report_plots

    def resolve(self) -> TaskFactory:
        """The factory as a callable of the overrides alone."""
        fn = self.factory
        if isinstance(fn, str):
            module, func = fn.split(":")
            fn = getattr(importlib.import_module(module), func)
        args = self.args
        return (lambda **kw: fn(*args, **kw)) if args else fn


# The reward_machines code's ``half_cheetah_environment()`` overrides two Baselines defaults
# for the cheetah tasks (SPEC 2.2): batch 100 and no observation normalisation.
_CHEETAH_DDPG = {"ddpg": {"batch_size": 100, "normalize_obs": False}}
_WATER_DQN = {"dqn": {"dueling": True, "head_hidden": [256]}}
_OFFICE = dict(factory="rmjax.envs.office:make_office_task", default_learner="qlearning",
               report_metric=NORMALIZED_METRIC)

# The built-in tasks; factories resolved on first use.
_LAZY: dict[str, TaskEntry] = {
    "swimmer-circle": TaskEntry("rmjax.envs.swimmer:make_task", report_plots=("swimmer_path",),
                                builtin_rms=("swimmer_circle",)),
    # The original's export averages the cheetah's training curve over the last 100
    # episodes (export_results.py; the continuous learners' default is 10).
    **{f"cheetah-rm{i}": TaskEntry("rmjax.envs.cheetah:make_task", (i,),
                                   learner_defaults=_CHEETAH_DDPG,
                                   run_defaults={"stats_window": 100},
                                   builtin_rms=(f"cheetah_t{i}",)) for i in (1, 2)},
    **{f"office-t{i}": TaskEntry(**_OFFICE, args=(f"office-t{i}",),
                                 builtin_rms=(f"office_t{i}",)) for i in range(1, 5)},
    # SPEC 2.3: the round robin's curves average 400 episodes.
    "office": TaskEntry(**_OFFICE, args=("office",), run_defaults={"stats_window": 400},
                        builtin_rms=tuple(f"office_t{i}" for i in range(1, 5))),
    # SPEC 2.4; options map (0..10 or a map file) and rm (an RM file or a list of files).
    **{name: TaskEntry("rmjax.envs.craft:make_craft_task", (name,), default_learner="qlearning")
       for name in ("craft-m1", "craft-single-m1")},
    # SPEC 2.4: the RM code's deepq, i.e. Baselines' deepq at its defaults under
    # water_environment(): double Q (build_train), dueling heads of one 256-unit layer
    # (build_q_func); the rest of water_environment() is the dqn learner's own task defaults.
    **{name: TaskEntry("rmjax.envs.water:make_water_task", (name,), default_learner="ddqn",
                       learner_defaults=_WATER_DQN)
       for name in ("water-m1", "water-single-m1")},
}
# Tasks added with register().
_FACTORIES: dict[str, TaskEntry] = {}
# Packages above this one that register more built-in tasks, as "module:function" (called once,
# at the first lookup): rmjax.hostenv builds on this registry, so it is named, not imported.
_PROVIDERS: list[str] = ["rmjax.hostenv.tasks:register_builtin"]
# Import-path tasks loaded so far: (path, search dirs) -> entry.
_IMPORTED: dict[tuple, TaskEntry] = {}
_SEARCH_DIRS: list[str] = []


def register(name: str, factory: TaskFactory, *, overwrite: bool = False,
             default_learner: str | None = "ddpg", run_defaults: Mapping | None = None,
             learner_defaults: Mapping | None = None, report_metric: str = "reward_per_step",
             report_plots: tuple[str, ...] = (), host: bool = False) -> None:
    """Register ``factory(**overrides) -> Task`` under ``name``, run by ``default_learner``
    unless a config names another; the other keywords as in :class:`TaskEntry`."""
    _load_providers()
    if is_import_path(name):
        raise ValueError(f"task name '{name}' contains ':' (import paths need no registration)")
    if not overwrite and (name in _FACTORIES or name in _LAZY):
        raise ValueError(f"task '{name}' is already registered")
    _LAZY.pop(name, None)
    _FACTORIES[name] = TaskEntry(factory, default_learner=default_learner,
                                 run_defaults=dict(run_defaults or {}),
                                 learner_defaults=dict(learner_defaults or {}),
                                 report_metric=report_metric, report_plots=tuple(report_plots),
                                 host=host)


def _load_providers() -> None:
    while _PROVIDERS:  # popped first: a provider's register() calls come back here
        module, func = _PROVIDERS.pop(0).split(":")
        getattr(importlib.import_module(module), func)()


def names() -> tuple[str, ...]:
    """Every registered task name, in registration order."""
    _load_providers()
    return tuple(dict.fromkeys([*_LAZY, *_FACTORIES]))


def is_import_path(name: str) -> bool:
    """Whether ``name`` is a user task's import path (``module:function``,
    ``path/file.py:function``) rather than a registered name."""
    return isinstance(name, str) and ":" in name


def _unknown(name: str) -> UserError:
    close = difflib.get_close_matches(str(name), names(), n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    return UserError(f"unknown environment '{name}'{hint}: expected one of {', '.join(names())}"
                     ", or a user task's import path 'package.module:function' or "
                     "'path/to/file.py:function'")


def add_search_dir(path: str | os.PathLike) -> None:
    """Resolve relative import paths of user tasks against ``path`` too (after the current
    directory); the Ray launcher passes the driver's directory to its workers this way."""
    path = str(pathlib.Path(path).resolve())
    if path not in _SEARCH_DIRS:
        _SEARCH_DIRS.append(path)


# -- import-path tasks -----------------------------------------------------------------------

_FUNC_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
_MODULE_RE = _FUNC_RE


def _split(name: str) -> tuple[str, str]:
    target, _, func = name.rpartition(":")
    if not target or not _FUNC_RE.match(func):
        raise UserError(f"environment '{name}': expected an import path 'package.module:function'"
                        " or 'path/to/file.py:function'")
    return target, func


def _is_file_target(target: str) -> bool:
    return target.endswith(".py") or "/" in target or os.sep in target


def _candidate_dirs() -> list[pathlib.Path]:
    return [pathlib.Path.cwd(), *(pathlib.Path(d) for d in _SEARCH_DIRS)]


def _import_failed(name: str, what: str, exc: BaseException) -> UserError:
    if isinstance(exc, SyntaxError):
        return UserError(f"syntax error in the task's module: {exc.msg}", path=exc.filename,
                         line=exc.lineno, column=exc.offset)
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return UserError(f"environment '{name}': {what} failed: {type(exc).__name__}: {first}")


def _load_file(name: str, target: str):
    path = pathlib.Path(target).expanduser()
    if not path.is_absolute():
        found = [d / path for d in _candidate_dirs() if (d / path).is_file()]
        path = found[0] if found else pathlib.Path.cwd() / path
    if not path.is_file():
        raise UserError(f"environment '{name}': no such task file" if not path.exists() else
                        f"environment '{name}': not a file", path=target)
    path = path.resolve()
    digest = hashlib.sha256(str(path).encode()).hexdigest()[:12]
    mod_name = f"rmjax_user_task_{re.sub(r'[^A-Za-z0-9_]', '_', path.stem)}_{digest}"
    if mod_name in sys.modules:
        return sys.modules[mod_name]
    if str(path.parent) not in sys.path:  # its neighbours importable, as for a script
        sys.path.append(str(path.parent))
    spec = importlib.util.spec_from_file_location(mod_name, path)
    if spec is None or spec.loader is None:
        raise UserError(f"environment '{name}': cannot load as a Python module", path=target)
    module = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = module
    try:
        spec.loader.exec_module(module)
    except Exception as exc:  # noqa: BLE001 - the user's code: one line, not a traceback
        sys.modules.pop(mod_name, None)
        raise _import_failed(name, f"loading {target}", exc) from None
    return module


def _load_module(name: str, target: str):
    if not _MODULE_RE.match(target):
        raise UserError(f"environment '{name}': '{target}' is neither a module name nor a "
                        "path to a .py file")
    for attempt in range(2):
        try:
            return importlib.import_module(target)
        except ModuleNotFoundError as exc:
            missing = exc.name or ""
            if not (target == missing or target.startswith(missing + ".")):
                raise _import_failed(name, f"importing {target}", exc) from None
            added = [str(d) for d in _candidate_dirs() if str(d) not in sys.path]
            if attempt or not added:
                raise UserError(f"environment '{name}': cannot import module '{target}': "
                                f"no module named '{missing}' (is it installed or on "
                                "PYTHONPATH? a file can be named as 'path/to/file.py:"
                                "function')") from None
            sys.path.extend(added)  # as `python -m` searches the current directory
            importlib.invalidate_caches()
        except Exception as exc:  # noqa: BLE001 - the user's code: one line, not a traceback
            raise _import_failed(name, f"importing {target}", exc) from None
    raise AssertionError("unreachable")  # pragma: no cover


def _check_meta(name: str, fn, attr: str, kind: type, default):
    value = getattr(fn, attr, default)
    if value is None or isinstance(value, kind):
        return value if value is not None else default
    raise UserError(f"environment '{name}': attribute '{attr}' of the task function must be "
                    f"a {kind.__name__}, got {value!r}")


def _import_entry(name: str) -> TaskEntry:
    key = (name, str(pathlib.Path.cwd()), tuple(_SEARCH_DIRS))
    if key in _IMPORTED:
        return _IMPORTED[key]
    target, func = _split(name)
    module = _load_file(name, target) if _is_file_target(target) else _load_module(name, target)
    fn = module
    for part in func.split("."):
        if not hasattr(fn, part):
            raise UserError(f"environment '{name}': module '{target}' has no attribute "
                            f"'{func}'")
        fn = getattr(fn, part)
    if not callable(fn):
        raise UserError(f"environment '{name}': '{func}' is not a function (expected one "
                        "returning a rmjax.envs.Task)")
    learner_defaults = _check_meta(name, fn, "learner_defaults", dict, {})
    if not all(isinstance(v, dict) for v in learner_defaults.values()):
        raise UserError(f"environment '{name}': attribute 'learner_defaults' must map learner "
                        "tables to dicts of settings")
    entry = TaskEntry(
        fn,
        default_learner=_check_meta(name, fn, "default_learner", str, None),
        run_defaults=dict(_check_meta(name, fn, "run_defaults", dict, {})),
        learner_defaults={k: dict(v) for k, v in learner_defaults.items()},
        report_metric=_check_meta(name, fn, "report_metric", str, "reward_per_step"),
    )
    _IMPORTED[key] = entry
    return entry


# -- lookups ---------------------------------------------------------------------------------

def entry(name: str) -> TaskEntry:
    """The :class:`TaskEntry` of a registered name or an import path (loading the user's
    module); unknown names and bad import paths raise :class:`UserError`."""
    if not isinstance(name, str):
        raise UserError(f"environment: expected a task name or import path, got {name!r}")
    _load_providers()
    if name in _FACTORIES:
        return _FACTORIES[name]
    if name in _LAZY:
        return _LAZY[name]
    if is_import_path(name):
        return _import_entry(name)
    raise _unknown(name)


def entry_or_default(name: str) -> TaskEntry:
    """:func:`entry`, or a plain entry when the task cannot be looked up (a report of runs
    of a task whose module is not importable here)."""
    try:
        return entry(name)
    except UserError:
        return TaskEntry(factory="", default_learner=None)


def is_host(name: str) -> bool:
    """Whether registered task ``name`` is a host-environment task (False for import paths
    and unknown names)."""
    if is_import_path(name):
        return False
    try:
        return entry(name).host
    except UserError:
        return False


def check(name: str) -> None:
    """Raise the one-line :class:`UserError` of an unknown name or a bad import path."""
    entry(name)


_ACTION_SPACES: dict[tuple, str] = {}


def action_space(name: str) -> str:
    """``"discrete"`` when task ``name``'s base env has ``num_actions``, else
    ``"continuous"`` (builds the task once; the learner registry's ``default_for`` maps it to
    the learner of a task that declares none)."""
    key = (name, id(entry(name)))
    if key not in _ACTION_SPACES:
        task = make_task(name)
        env = getattr(task.env, "unwrapped", task.env)
        _ACTION_SPACES[key] = ("discrete" if (hasattr(env, "num_actions")
                                              or getattr(task, "num_actions", 0))
                               else "continuous")
    return _ACTION_SPACES[key]


def report_metric(name: str) -> str:
    """The report's ``auto`` metric for task ``name`` (``reward_per_step`` when the task
    cannot be looked up)."""
    return entry_or_default(name).report_metric


def _factory(name: str) -> TaskFactory:
    return entry(name).resolve()


def make_task(name: str, **overrides) -> Task:
    """The task registered as ``name`` (or at import path ``name``); unknown names raise
    :class:`UserError`."""
    factory = _factory(name)
    try:
        task = factory(**overrides)
    except TypeError as exc:
        if overrides and "unexpected keyword" in str(exc):
            raise UserError(f"environment '{name}': {exc}") from None
        raise
    if not isinstance(task, Task):
        raise UserError(f"environment '{name}': the task function returned "
                        f"{type(task).__name__}, expected a rmjax.envs.Task")
    return task


def make(name: str, **overrides):
    """The product environment (env x RM) of task ``name``."""
    from rmjax.envs.product import RMProductEnv

    return RMProductEnv(make_task(name, **overrides))
