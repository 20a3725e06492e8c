"""Storage fixtures: one `storage` fixture over every backend, and a real S3-compatible server
(moto in server mode, in its own process, on loopback) that the S3 backend talks HTTP to."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.photos.storage import Storage, storage_from_url
from tests.support.servers import moto_s3

S3_REGION = "us-east-1"
_SERVER_START_TIMEOUT_S = 30.0


@pytest.fixture(scope="session")
def s3_endpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """`http://127.0.0.1:<port>` of a moto S3 server process started for this test session."""
    log_path = tmp_path_factory.mktemp("moto") / "server.log"
    with moto_s3(log_path, timeout_s=_SERVER_START_TIMEOUT_S) as endpoint:
        yield endpoint


@pytest.fixture
def aws_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Dummy credentials and no ambient AWS config, proxies or instance metadata: boto3 can
    reach nothing but the loopback server."""
    for name in list(os.environ):
        if name.startswith("AWS_") or name == "STORAGE_S3_ENDPOINT_URL":
            monkeypatch.delenv(name)
    for name in ("HTTP_PROXY", "HTTPS_PROXY", "http_proxy", "https_proxy", "ALL_PROXY"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("NO_PROXY", "127.0.0.1,localhost")
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "test")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "test")
    monkeypatch.setenv("AWS_DEFAULT_REGION", S3_REGION)
    monkeypatch.setenv("AWS_CONFIG_FILE", str(tmp_path / "no-aws-config"))
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", str(tmp_path / "no-aws-credentials"))
    monkeypatch.setenv("AWS_EC2_METADATA_DISABLED", "true")


@pytest.fixture
def s3_bucket(s3_endpoint: str, aws_env: None) -> str:
    """A fresh, empty bucket on the loopback server."""
    import boto3

    name = f"avreg-test-{uuid.uuid4().hex[:12]}"
    client = boto3.session.Session().client("s3", endpoint_url=s3_endpoint, region_name=S3_REGION)
    client.create_bucket(Bucket=name)
    client.close()
    return name


@pytest.fixture
def s3_url(s3_endpoint: str, s3_bucket: str) -> str:
    return f"s3://{s3_bucket}/site-root?endpoint_url={s3_endpoint}&region={S3_REGION}"


@pytest.fixture(params=["memory", "local", "s3"])
def storage(request: pytest.FixtureRequest, tmp_path: Path) -> Storage:
    """Each backend in turn, made the way the app makes it: from a STORAGE_URL."""
    if request.param == "memory":
        return storage_from_url("memory://")
    if request.param == "local":
        return storage_from_url((tmp_path / "instance" / "photos").as_uri())
    return storage_from_url(request.getfixturevalue("s3_url"))
