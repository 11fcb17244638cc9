"""Where results live: a local directory, or any fsspec URL (``s3://bucket/prefix``, ...).

:func:`path` turns what the user gave (``--results``, a run directory, ``rmjax plot DIR``,
``rmjax.results.load``) into a ``pathlib.Path`` for a local path or a ``file://`` URL, or
into a :class:`RemotePath` for any other fsspec URL. ``RemotePath`` has the few
``pathlib.Path`` methods the result store uses (``/``, ``name``, ``is_file``, ``is_dir``,
``iterdir``, ``read_bytes``, ``read_text``, ``unlink``, ``mkdir``), so the code that reads
and writes a run directory serves both. A remote file is written by one PUT of the whole
object (:meth:`RemotePath.write_bytes`), which readers see whole or not at all; exclusive
creation (the run locks) is a conditional PUT (``If-None-Match: *``) where the backend has
one. Credentials and endpoints come from fsspec's and the backend's own configuration
(for S3: ``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID``, ``~/.aws/config``, ...).
"""

from __future__ import annotations

import os
import pathlib
import posixpath
from typing import Iterator

from rmjax.errors import UserError

LOCAL_PROTOCOLS = ("file", "local")


def _protocol(text: str) -> str | None:
    head, sep, _ = text.partition("://")
    return head.lower() if sep and head and "/" not in head else None


def is_remote(p) -> bool:
    """Whether ``p`` names a location other than the local file system."""
    if isinstance(p, RemotePath):
        return True
    if isinstance(p, pathlib.PurePath):
        return False
    proto = _protocol(str(p))
    return proto is not None and proto not in LOCAL_PROTOCOLS


def path(p) -> "pathlib.Path | RemotePath":
    """``p`` as a ``pathlib.Path`` (local paths, ``file://`` URLs) or a :class:`RemotePath`."""
    if isinstance(p, (RemotePath, pathlib.Path)):
        return p
    text = os.fspath(p) if isinstance(p, os.PathLike) else str(p)
    proto = _protocol(text)
    if proto is None:
        return pathlib.Path(text)
    if proto in LOCAL_PROTOCOLS:
        return pathlib.Path(text.partition("://")[2])
    return RemotePath.from_url(text)


_FILESYSTEMS: dict[tuple, object] = {}


def _filesystem(protocol: str, url: str):
    import fsspec

    # One instance per protocol and configuration (a test, say, moves AWS_ENDPOINT_URL).
    key = (protocol, tuple(sorted((k, v) for k, v in os.environ.items()
                                  if k.startswith(("AWS_", "FSSPEC_")))))
    if key not in _FILESYSTEMS:
        try:
            cls = fsspec.get_filesystem_class(protocol)
        except (ValueError, ImportError) as exc:
            known = ", ".join(sorted(p for p in fsspec.available_protocols()
                                     if p in ("s3", "gs", "gcs", "az", "abfs", "memory",
                                              "file", "hdfs", "sftp")))
            reason = "unknown protocol" if isinstance(exc, ValueError) else f"needs {exc}"
            raise UserError(f"{url}: {reason} '{protocol}://' (fsspec URLs such as "
                            f"{known}; S3 needs pip install 'rmjax[s3]')") from None
        options = {"skip_instance_cache": True}
        if protocol in ("s3", "s3a"):
            # Several processes write the same objects: never answer from a stale listing.
            options["use_listings_cache"] = False
        _FILESYSTEMS[key] = cls(**options)
    return _FILESYSTEMS[key]


class RemotePath:
    """A file or directory of an fsspec file system, with the ``pathlib.Path`` methods the
    result store needs. ``str()`` gives the URL."""

    def __init__(self, fs, path: str, protocol: str):
        self.fs, self.path, self.protocol = fs, path.rstrip("/") or path, protocol

    @classmethod
    def from_url(cls, url: str) -> "RemotePath":
        protocol = _protocol(url)
        fs = _filesystem(protocol, url)
        stripped = fs._strip_protocol(url)
        if not stripped or stripped == "/":
            raise UserError(f"{url}: expected {protocol}://<bucket>/<prefix>")
        return cls(fs, stripped, protocol)

    # -- names ---------------------------------------------------------------------------
    def __str__(self) -> str:
        path = self.path.lstrip("/") if self.protocol != "memory" else self.path
        return f"{self.protocol}://{path}"

    def __repr__(self) -> str:
        return f"RemotePath({str(self)!r})"

    def __eq__(self, other) -> bool:
        return isinstance(other, RemotePath) and (self.fs, self.path) == (other.fs, other.path)

    def __lt__(self, other: "RemotePath") -> bool:
        return self.path < other.path

    def __hash__(self) -> int:
        return hash((self.protocol, self.path))

    def __truediv__(self, other) -> "RemotePath":
        return RemotePath(self.fs, posixpath.join(self.path, str(other)), self.protocol)

    @property
    def name(self) -> str:
        return posixpath.basename(self.path)

    @property
    def parent(self) -> "RemotePath":
        return RemotePath(self.fs, posixpath.dirname(self.path), self.protocol)

    def relative_to(self, other: "RemotePath") -> str:
        return posixpath.relpath(self.path, other.path)

    # -- queries -------------------------------------------------------------------------
    def exists(self) -> bool:
        return self.fs.exists(self.path)

    def is_file(self) -> bool:
        return self.fs.isfile(self.path)

    def is_dir(self) -> bool:
        return self.fs.isdir(self.path)

    def iterdir(self) -> Iterator["RemotePath"]:
        try:
            entries = self.fs.ls(self.path, detail=False)
        except FileNotFoundError:
            return iter(())
        own = self.path.rstrip("/")
        return iter([RemotePath(self.fs, e, self.protocol) for e in entries
                     if e.rstrip("/") != own])

    def files(self) -> dict[str, int]:
        """Every file below this directory: path relative to it -> size."""
        try:
            found = self.fs.find(self.path, detail=True)
        except FileNotFoundError:
            return {}
        root = self.path.rstrip("/") + "/"
        return {p[len(root):]: int(info.get("size") or 0) for p, info in found.items()
                if p.startswith(root) and info.get("type", "file") == "file"}

    # -- contents ------------------------------------------------------------------------
    def read_bytes(self) -> bytes:
        return self.fs.cat_file(self.path)

    def read_text(self, encoding: str = "utf-8") -> str:
        return self.read_bytes().decode(encoding)

    def write_bytes(self, data) -> None:
        """The whole object in one PUT: readers see the old object or the new one."""
        self.fs.pipe_file(self.path, bytes(data))

    def write_text(self, text: str, encoding: str = "utf-8") -> None:
        self.write_bytes(text.encode(encoding))

    def create_exclusive(self, data: bytes) -> bool:
        """Write ``data`` only if no object is there yet (a conditional PUT); False if one is."""
        try:
            self.fs.pipe_file(self.path, bytes(data), mode="create")
        except FileExistsError:
            return False
        except TypeError:  # a backend without the mode argument: open for exclusive write
            try:
                with self.fs.open(self.path, "xb") as fh:
                    fh.write(bytes(data))
            except FileExistsError:
                return False
        return True

    def unlink(self, missing_ok: bool = False) -> None:
        try:
            self.fs.rm_file(self.path)
        except FileNotFoundError:
            if not missing_ok:
                raise

    def mkdir(self, parents: bool = False, exist_ok: bool = False) -> None:
        """Nothing to do: an object store has no directories (and a bucket is never created
        here; writing into a missing one fails with a one-line error)."""


def download(remote: RemotePath, local: pathlib.Path, keep=None) -> list[str]:
    """Copy every file below ``remote`` (those whose relative path ``keep`` accepts) into
    ``local``, fetched concurrently; returns their relative paths."""
    rels = [r for r in remote.files() if keep is None or keep(r)]
    local.mkdir(parents=True, exist_ok=True)
    if not rels:
        return []
    data = remote.fs.cat([(remote / r).path for r in rels])
    if not isinstance(data, dict):  # a single path: fsspec returns its bytes
        data = {(remote / rels[0]).path: data}
    for rel in rels:
        target = local / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data[(remote / rel).path])
    return rels


def upload(files: dict[str, bytes], remote: RemotePath) -> None:
    """Put each ``relative path -> bytes`` under ``remote`` (concurrently; each one PUT)."""
    if files:
        remote.fs.pipe({(remote / rel).path: bytes(data) for rel, data in files.items()})


def check_writable(root: RemotePath, option: str) -> RemotePath:
    """Write and remove a small probe object under ``root``; a one-line UserError if that
    fails (no such bucket, no credentials, access denied, no endpoint)."""
    import uuid

    probe = root / f".rmjax-write-test-{uuid.uuid4().hex}"
    try:
        probe.write_bytes(b"rmjax write test\n")
        probe.unlink(missing_ok=True)
    except Exception as exc:  # noqa: BLE001 - botocore's errors are not all OSErrors
        raise remote_error(exc, root, option) from None
    return root


def remote_error(exc: BaseException, root, option: str) -> UserError:
    """The one-line message for an error met reading or writing under the remote ``root``."""
    name = type(exc).__name__
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else name
    if name == "NoCredentialsError" or "Unable to locate credentials" in text:
        reason = ("no credentials (set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY, or "
                  "AWS_PROFILE)")
    elif isinstance(exc, FileNotFoundError) or "NoSuchBucket" in text:
        bucket = str(root).split("://", 1)[-1].split("/", 1)[0]
        reason = f"no such bucket '{bucket}' ({text})"
    elif isinstance(exc, PermissionError):
        reason = f"access denied ({text})"
    elif name in ("EndpointConnectionError", "ConnectTimeoutError", "ClientConnectorError"):
        reason = f"cannot reach the endpoint ({text}; set AWS_ENDPOINT_URL?)"
    else:
        reason = f"{name}: {text}"
    return UserError(f"{option} {root}: cannot write the output there: {reason}")
