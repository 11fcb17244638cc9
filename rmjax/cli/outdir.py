"""Output paths the user gives (``--out``, ``--results``): checked before any work, and every
``OSError`` met writing under them reported as a one-line error (exit status 2).

:func:`prepare_output_dir` creates the directory and writes (then removes) a small probe
file in it, so that a path under a file, a read-only directory or a full disk fails before
anything is compiled or trained. :func:`output_errors` turns the errors of later writes (a
disk that fills during a run) into the same message; errors about other paths pass through.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import tempfile

from rmjax.errors import output_error

PROBE_BYTES = b"rmjax write test\n"


def prepare_output_dir(path: str | os.PathLike, option: str) -> pathlib.Path:
    """``path`` created (with its parents) and known writable, or a one-line UserError. An
    fsspec URL (``s3://bucket/prefix``) gets a probe object written and removed."""
    from rmjax import storage

    if storage.is_remote(path):
        return storage.check_writable(storage.path(path), option)
    path = pathlib.Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".rmjax-write-test-")
        try:
            os.write(fd, PROBE_BYTES)
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        err = output_error(exc, path, option, name_file=False)  # not the probe's name
        if err is None:
            raise
        raise err from None
    return path


@contextlib.contextmanager
def output_errors(path: str | os.PathLike, option: str):
    """Report an ``OSError`` about ``path`` (or a full disk) as the one-line UserError."""
    try:
        yield
    except OSError as exc:
        err = output_error(exc, path, option)
        if err is None:
            raise
        raise err from None
