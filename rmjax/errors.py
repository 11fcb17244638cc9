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
