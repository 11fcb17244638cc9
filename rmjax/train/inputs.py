"""A run keeps the files it was trained on: RM files, map files and a task's source file.

When a run starts, :func:`snapshot` copies every user file its config names into
``<run>/inputs/`` and records each one's path and SHA-256 in ``<run>/inputs.json``;
:func:`localize` then points the config's ``env_options`` at the copies, which the run (and
later ``rmjax eval``, ``export`` and resumes) uses from then on, wherever it is started from
and whatever happens to the originals. Resuming a run, or :func:`verify` before it, refuses
with a one-line error when an original still exists but no longer matches its copy.

A task given as ``path/to/file.py:function`` has its file copied and checked the same way; its
code is still imported from the original (its neighbours may be imported too), or from the
copy once the original is gone. Built-in RMs and maps are part of the package and are not
copied; :func:`rm_identity` names and hashes them all the same for ``rmjax.results.load``.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import shutil

from rmjax import storage
from rmjax.errors import UserError
from rmjax.store.checkpoint import atomic_write_text

INPUTS_DIR = "inputs"
MANIFEST = "inputs.json"


def sha256(path: str | os.PathLike) -> str:
    return hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()


def _rm_entries(options: dict) -> list:
    rm = options.get("rm")
    if rm is None:
        return []
    return list(rm) if isinstance(rm, (list, tuple)) else [rm]


def _rm_key(options: dict, i: int) -> str:
    """The manifest key of the ``i``-th RM entry: ``env_options.rm``, or ``env_options.rm[i]``
    in a round robin's list."""
    listed = isinstance(options.get("rm"), (list, tuple))
    return f"env_options.rm[{i}]" if listed else "env_options.rm"


def _is_user_file(value) -> bool:
    return isinstance(value, (str, os.PathLike)) and os.path.isfile(value)


def file_refs(config) -> list[tuple[str, str]]:
    """``(key, path)`` of every user file ``config`` names: ``env_options.rm`` (one file or a
    round robin's list), ``env_options.map``, and a task's ``file.py`` in ``env``."""
    options = dict(config.env_options or {})
    refs = []
    entries = _rm_entries(options)
    for i, entry in enumerate(entries):
        if _is_user_file(entry):
            refs.append((_rm_key(options, i), str(entry)))
    if _is_user_file(options.get("map")):
        refs.append(("env_options.map", str(options["map"])))
    target = str(config.env).rsplit(":", 1)[0] if ":" in str(config.env) else ""
    if target.endswith(".py") and os.path.isfile(target):
        refs.append(("env", target))
    return refs


def read_manifest(run_dir: str | os.PathLike) -> list[dict] | None:
    path = storage.path(run_dir) / MANIFEST
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())["files"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UserError(f"{path}: not a run's inputs record ({exc})") from None


def _check(entry: dict, run_dir: pathlib.Path) -> None:
    """The original of ``entry`` may be gone; if it is there it must match the copy."""
    for candidate in dict.fromkeys((entry["source"], entry["absolute"])):
        if os.path.isfile(candidate):
            if sha256(candidate) != entry["sha256"]:
                raise UserError(
                    f"{candidate}: changed since the run in {run_dir} started ({entry['key']}; "
                    f"it was trained on the copy {run_dir / entry['stored']}); restore the "
                    "file, or train into another output directory")
            return


def verify(run_dir: str | os.PathLike) -> list[dict] | None:
    """The stored inputs of the run in ``run_dir`` (``None`` for a new or older run), after
    checking that no original still present has changed (one-line :class:`UserError`)."""
    run_dir = storage.path(run_dir)
    files = read_manifest(run_dir)
    for entry in files or ():
        _check(entry, run_dir)
    return files


def snapshot(run_dir: str | os.PathLike, config) -> list[dict]:
    """Copy the user files of ``config`` into ``run_dir`` (first start), or check them against
    the copies (a resume); returns the manifest's entries."""
    run_dir = pathlib.Path(run_dir)
    stored = verify(run_dir)
    if stored is not None:
        return stored
    files = []
    for i, (key, source) in enumerate(file_refs(config)):
        rel = pathlib.Path(INPUTS_DIR) / str(i) / pathlib.Path(source).name
        target = run_dir / rel
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source, target)
        except OSError as exc:
            raise UserError(f"cannot copy {source} into the run directory: "
                            f"{exc.strerror or exc}", path=str(target)) from None
        files.append({"key": key, "source": source, "absolute": str(pathlib.Path(source).resolve()),
                      "stored": rel.as_posix(), "sha256": sha256(target)})
    atomic_write_text(run_dir / MANIFEST, json.dumps({"files": files}, indent=2) + "\n")
    return files


def localize(config, run_dir: str | os.PathLike, files: list[dict] | None = None):
    """``config`` (a ``TrainConfig`` or its dict) with its RM and map files replaced by the
    run's copies (and a task file by its copy once the original is gone); unchanged for a run
    without stored inputs."""
    run_dir = pathlib.Path(run_dir)
    files = read_manifest(run_dir) if files is None else files
    if not files:
        return config
    as_dict = isinstance(config, dict)
    env = config.get("env") if as_dict else config.env
    options = dict((config.get("env_options") if as_dict else config.env_options) or {})
    copies = {e["key"]: str((run_dir / e["stored"]).resolve()) for e in files}
    if "rm" in options:
        rm = [copies.get(_rm_key(options, i), e) for i, e in enumerate(_rm_entries(options))]
        options["rm"] = rm if isinstance(options["rm"], (list, tuple)) else rm[0]
    if "env_options.map" in copies:
        options["map"] = copies["env_options.map"]
    update = {"env_options": options}
    if "env" in copies:
        target, _, function = str(env).rpartition(":")
        if not os.path.isfile(target):
            update["env"] = f"{copies['env']}:{function}"
    return {**config, **update} if as_dict else config.model_copy(update=update)


def rm_identity(config_record: dict, files: list[dict] | None) -> tuple[str | None, str | None]:
    """``(rm, rm_hash)`` of a stored run: the RM files' names (or the built-ins' names, the
    task's own when the config names none), ``+``-joined for a round robin, and the SHA-256 of
    their contents in order (one hash for one RM)."""
    from rmjax import rm as rm_lib
    from rmjax.envs import registry

    cfg = config_record.get("config", config_record)
    options = dict(cfg.get("env_options") or {})
    entries = _rm_entries(options)
    by_key = {e["key"]: e for e in files or ()}
    names, hashes = [], []
    if not entries:
        try:
            entries = list(registry.entry(cfg.get("env", "")).builtin_rms)
        except UserError:
            entries = []
    for i, entry in enumerate(entries):
        stored = by_key.get(_rm_key(options, i))
        if stored is not None:
            names.append(pathlib.Path(stored["source"]).name)
            hashes.append(stored["sha256"])
            continue
        name = str(entry)
        names.append(pathlib.Path(name).name)
        try:
            hashes.append(sha256(rm_lib.builtin_path(name)))
        except UserError:  # neither stored nor built-in (a run older than inputs.json)
            hashes.append(None)
    if not names:
        return None, None
    if any(h is None for h in hashes):
        return "+".join(names), None
    digest = hashes[0] if len(hashes) == 1 else hashlib.sha256("".join(hashes).encode()).hexdigest()
    return "+".join(names), digest
