"""User-facing errors: bad files, configs and arguments.

Every error a user can cause is raised as a :class:`UserError` whose message is one line
naming where the problem is (file, line and column, or config key) and what was expected.
The CLI prints it as ``rmjax: error: <message>`` and exits with status 2; no traceback.
"""

from __future__ import annotations


class UserError(Exception):
    """A problem with the user's input, reported as one line without a traceback."""

    def __init__(self, message: str, *, path: str | None = None, line: int | None = None,
                 column: int | None = None):
        self.path, self.line, self.column = path, line, column
        where = ""
        if path is not None:
            where = str(path)
            if line is not None:
                where += f":{line}"
                if column is not None:
                    where += f":{column}"
            where += ": "
        self.bare_message = message
        super().__init__((where + message).replace("\n", " "))


def did_you_mean(word: str, choices) -> str:
    """`` (did you mean 'x'?)`` for the closest of ``choices`` to ``word``, or ``""``."""
    import difflib

    close = difflib.get_close_matches(str(word), [str(c) for c in choices], n=1)
    return f" (did you mean '{close[0]}'?)" if close else ""


# A write that fails for these reasons fails for the whole output path, whichever file it was.
_DISK_ERRNOS = {"ENOSPC", "EDQUOT", "EROFS", "EFBIG"}


def _under(name, root) -> bool:
    import os

    try:
        name, root = os.path.abspath(os.fsdecode(name)), os.path.abspath(os.fsdecode(root))
    except (TypeError, ValueError):
        return False
    return name == root or name.startswith(root.rstrip(os.sep) + os.sep) \
        or root.startswith(name.rstrip(os.sep) + os.sep)  # an ancestor of root (mkdir)


def _file_ancestor(path) -> str | None:
    """The nearest existing ancestor of ``path`` (itself included) that is not a directory."""
    import pathlib

    for p in [pathlib.Path(path), *pathlib.Path(path).parents]:
        if p.exists():
            return None if p.is_dir() else str(p)
    return None


def output_error(exc: OSError, root, option: str, *, name_file: bool = True) -> UserError | None:
    """The one-line :class:`UserError` for ``exc``, met writing under the output path ``root``
    that the user gave as ``option`` (``--out``); ``None`` when it concerns another path.
    ``name_file``: say which file it was writing."""
    import errno
    import os

    code = errno.errorcode.get(exc.errno or 0, "")
    names = [n for n in (exc.filename, exc.filename2) if n is not None]
    if not (any(_under(n, root) for n in names) or (not names and code in _DISK_ERRNOS)):
        return None
    blocker = _file_ancestor(root) if code in ("ENOTDIR", "EEXIST") else None
    if blocker is not None:
        reason = f"'{blocker}' is a file, not a directory"
    elif code in ("EACCES", "EPERM"):
        reason = "permission denied"
    elif code == "EROFS":
        reason = "read-only file system"
    elif code in ("ENOSPC", "EDQUOT"):
        reason = "no space left on the device"
    else:
        reason = exc.strerror or str(exc)
    where = ""
    if name_file and names and os.path.abspath(os.fsdecode(names[0])) != os.path.abspath(os.fsdecode(root)):
        where = f" (writing {os.fsdecode(names[0])})"
    return UserError(f"{option} {root}: cannot write the output there: {reason}{where}")
