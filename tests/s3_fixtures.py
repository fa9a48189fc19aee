"""A real S3 server for tests: moto's server mode on 127.0.0.1, one bucket, per-test store URLs.

Everything goes through s3fs and HTTP as it would against AWS or MinIO; nothing is patched.
Skips (with the reason) when moto's server or s3fs is not installed.
"""

from __future__ import annotations

import logging
import os
import socket
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest

BUCKET = "raydata-test"
KEY, SECRET = "testing-key", "testing-secret"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class S3Server:
    endpoint: str
    bucket: str

    @property
    def storage_options(self) -> dict[str, Any]:
        return {"endpoint_url": self.endpoint, "key": KEY, "secret": SECRET}

    @property
    def cli_options(self) -> list[str]:
        """``--storage-option`` arguments reaching this server."""
        out: list[str] = []
        for k, v in self.storage_options.items():
            out += ["--storage-option", f"{k}={v}"]
        return out

    @property
    def env(self) -> dict[str, str]:
        """The standard AWS variables for this server, over a copy of the environment without others."""
        env = {k: v for k, v in os.environ.items() if not k.startswith("AWS_")}
        env.update(AWS_ENDPOINT_URL=self.endpoint, AWS_ACCESS_KEY_ID=KEY, AWS_SECRET_ACCESS_KEY=SECRET,
                   AWS_DEFAULT_REGION="us-east-1", AWS_CONFIG_FILE=os.devnull, AWS_SHARED_CREDENTIALS_FILE=os.devnull,
                   AWS_EC2_METADATA_DISABLED="true")
        return env

    def url(self, name: str = "store.zarr") -> str:
        """A fresh URL in the bucket: a unique prefix per call."""
        return f"s3://{self.bucket}/{uuid.uuid4().hex[:10]}/{name}"


@pytest.fixture(scope="session")
def s3_server() -> Iterator[S3Server]:
    server_mod = pytest.importorskip("moto.server",
                                     reason="moto's server mode is not installed: pip install 'moto[server]'")
    pytest.importorskip("s3fs", reason="s3fs is not installed: pip install 'raydata[s3]'")
    boto3 = pytest.importorskip("boto3")
    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one log line per request otherwise
    port = free_port()
    server = server_mod.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    endpoint = f"http://127.0.0.1:{port}"
    client = boto3.client("s3", endpoint_url=endpoint, aws_access_key_id=KEY, aws_secret_access_key=SECRET,
                          region_name="us-east-1")
    client.create_bucket(Bucket=BUCKET)
    try:
        yield S3Server(endpoint, BUCKET)
    finally:
        server.stop()


@pytest.fixture
def s3_url(s3_server: S3Server) -> str:
    """A fresh ``s3://`` store URL on the local server."""
    return s3_server.url()
