"""A real S3 API for tests: moto's standalone server on 127.0.0.1 and a free port.

Use the ``moto_s3`` fixture from any test module (``from moto_s3 import moto_s3  # noqa:
F401``). It starts one ``moto.server.ThreadedMotoServer`` per module and points the standard
variables (``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID``, ...) at it, so s3fs in the test process
and in every subprocess it starts (``rmjax sweep``, Ray workers) talks to it; rmjax itself
is given nothing but ``s3://`` URLs. ``moto_s3.bucket()`` creates a fresh bucket.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import pathlib
import socket

import pytest

_names = itertools.count()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclasses.dataclass
class MotoS3:
    endpoint: str

    def client(self):
        import boto3

        return boto3.client("s3", endpoint_url=self.endpoint)

    def bucket(self, stem: str = "rmjax") -> str:
        """A new, empty bucket's name."""
        name = f"{stem}-{os.getpid()}-{next(_names)}"
        self.client().create_bucket(Bucket=name)
        return name

    def keys(self, bucket: str, prefix: str = "") -> list[str]:
        pages = self.client().get_paginator("list_objects_v2").paginate(Bucket=bucket,
                                                                       Prefix=prefix)
        return sorted(o["Key"] for p in pages for o in p.get("Contents", []))

    def download(self, url: str, local: pathlib.Path) -> pathlib.Path:
        """Copy everything under ``url`` into ``local`` with fsspec (a new s3fs instance)."""
        import fsspec

        fs, root = fsspec.core.url_to_fs(url, skip_instance_cache=True,
                                         use_listings_cache=False)
        local.mkdir(parents=True, exist_ok=True)
        for key in fs.find(root):
            target = local / key[len(root.rstrip("/")) + 1:]
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(fs.cat_file(key))
        return local


@pytest.fixture(scope="module")
def moto_s3():
    from moto.server import ThreadedMotoServer

    port = _free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    endpoint = f"http://127.0.0.1:{port}"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("AWS_ENDPOINT_URL", endpoint)
        mp.setenv("AWS_ACCESS_KEY_ID", "testing")
        mp.setenv("AWS_SECRET_ACCESS_KEY", "testing")
        mp.setenv("AWS_DEFAULT_REGION", "us-east-1")
        mp.setenv("AWS_EC2_METADATA_DISABLED", "true")
        mp.delenv("AWS_PROFILE", raising=False)
        try:
            yield MotoS3(endpoint)
        finally:
            server.stop()
