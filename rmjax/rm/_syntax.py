"""Shared helpers of the two RM parsers: turning lark's exceptions into one-line UserErrors."""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping

import lark
from lark.lexer import PatternStr

from rmjax.errors import UserError

_WORD = re.compile(r"[A-Za-z0-9_.+\-]+|'[^'\n]*'?|\"[^\"\n]*\"?|\S")


def snippet(text: str, pos: int) -> str:
    """The word (or character) at ``pos`` of ``text``, for "got ..." in messages."""
    if pos >= len(text) or text[pos] == "\n":
        return "end of line"
    m = _WORD.match(text, pos)
    word = m.group(0) if m else text[pos]
    if word[0] in "'\"" and (len(word) == 1 or word[-1] != word[0]):
        return f"{word!r} (unterminated quote)"
    return repr(word)


def describe_expected(parser: lark.Lark, expected: Iterable[str],
                      names: Mapping[str, str]) -> str:
    """Human text for a set of lark terminal names: ``names`` first, then literal patterns."""
    words: list[str] = []
    for name in sorted(expected):
        if name in names:
            text = names[name]
        else:
            try:
                pattern = parser.get_terminal(name).pattern
            except KeyError:
                continue
            text = repr(pattern.value) if isinstance(pattern, PatternStr) else name.lower()
        if text and text not in words:
            words.append(text)
    if not words:
        return "something else"
    return words[0] if len(words) == 1 else ", ".join(words[:-1]) + " or " + words[-1]


def raise_syntax_error(exc: lark.exceptions.UnexpectedInput, text: str, parser: lark.Lark,
                       names: Mapping[str, str], path: str, *, line_offset: int = 0,
                       column_offset: int = 0, special: Mapping[frozenset, str] = {},
                       end: str = "end of file") -> None:
    """Re-raise a lark parse error as ``path:line:col: expected X, got 'y'``.

    ``special`` maps a set of expected terminal names to a dedicated description (e.g. the
    set of terminals that can start a statement -> "a statement").
    """
    if isinstance(exc, lark.exceptions.UnexpectedToken):
        expected = set(exc.accepts or exc.expected)
        token = exc.token
        if token.type == "$END":
            got, (line, col) = end, _end_position(text)
        else:
            got = "end of line" if token.type == "_NL" else repr(str(token))
            line, col = token.line, token.column
    elif isinstance(exc, lark.exceptions.UnexpectedCharacters):
        expected = set(exc.allowed or ())
        got, line, col = snippet(text, exc.pos_in_stream), exc.line, exc.column
    elif isinstance(exc, lark.exceptions.UnexpectedEOF):
        expected = set(exc.expected)
        got, (line, col) = end, _end_position(text)
    else:  # pragma: no cover - lark has no other UnexpectedInput subclasses
        raise UserError(str(exc).splitlines()[0], path=path) from None
    what = special.get(frozenset(expected - {"$END"})) or \
        describe_expected(parser, expected, names)
    raise UserError(f"expected {what}, got {got}", path=path, line=line + line_offset,
                    column=col + column_offset) from None


def _end_position(text: str) -> tuple[int, int]:
    """(line, column) just after the last character."""
    return text.count("\n") + 1, len(text) - (text.rfind("\n") + 1) + 1


def read_text(path: str) -> str:
    """The file's text, or a UserError saying why it cannot be read."""
    try:
        with open(path, encoding="utf-8") as f:
            return f.read()
    except FileNotFoundError:
        raise UserError("no such file", path=path) from None
    except IsADirectoryError:
        raise UserError("is a directory, expected a reward machine file", path=path) from None
    except UnicodeDecodeError as exc:
        raise UserError(f"not UTF-8 text ({exc.reason})", path=path) from None
    except OSError as exc:
        raise UserError(f"cannot read: {exc.strerror}", path=path) from None
