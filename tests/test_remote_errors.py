"""Object-store failures as library errors: missing buckets, refused credentials, no server.

Against moto's S3 server on 127.0.0.1 (``tests/s3_fixtures.py``); refused credentials
turn on moto's IAM checks for one test through its ``/moto-api/reset-auth`` endpoint.
"""

from __future__ import annotations

import re
import socket
import urllib.request
from collections.abc import Iterator

import numpy as np
import pytest

from knonik_torchrl.errors import (
    EpisodeNotFoundError,
    KnonikError,
    ObjectStoreAccessError,
    ObjectStoreConnectionError,
    StorageURLError,
)
from knonik_torchrl.format import Dataset, DatasetWriter
from knonik_torchrl.format.remote import FsspecFileSystem

ARRAYS = {"actions": np.arange(12, dtype=np.float32).reshape(6, 2)}


def _buckets(options) -> set[str]:
    import fsspec

    return {b.rstrip("/") for b in fsspec.filesystem("s3", **options).ls("", refresh=True)}


def test_a_writer_never_creates_a_missing_bucket(s3_server):
    opts = s3_server.storage_options()
    url = "s3://knonik-no-such-bucket/ds"
    with pytest.raises(StorageURLError, match=re.escape(
            f"{url}/episodes: bucket 'knonik-no-such-bucket' does not exist at endpoint_url "
            f"{opts['endpoint_url']}; Knonik never creates buckets: create the bucket first "
            "(e.g. `aws s3 mb s3://knonik-no-such-bucket`")):
        with DatasetWriter(url, preset="lossless-fast", storage_options=opts) as w:
            w.add_episode(ARRAYS)
    assert "knonik-no-such-bucket" not in _buckets(opts)
    with pytest.raises(StorageURLError, match=re.escape(
            f"{url}/manifest.json: bucket 'knonik-no-such-bucket' does not exist")):
        Dataset(url, storage_options=opts)


def test_a_missing_prefix_in_an_existing_bucket_is_still_not_found(s3_bucket):
    opts = s3_bucket.storage_options
    with pytest.raises(EpisodeNotFoundError, match=re.escape(
            f"{s3_bucket.url('nothing')}: no manifest.json")):
        Dataset(s3_bucket.url("nothing"), storage_options=opts)
    fs, root = FsspecFileSystem.for_url(s3_bucket.url("nothing"), opts)
    with pytest.raises(FileNotFoundError, match=re.escape(f"{root}/x.knk: no such object")):
        fs.size(f"{root}/x.knk")
    with DatasetWriter(s3_bucket.url("ds"), preset="lossless-fast", storage_options=opts) as w:
        w.add_episode(ARRAYS)  # an existing bucket: the writer works as before
    assert np.array_equal(Dataset(s3_bucket.url("ds"), storage_options=opts)
                          .read_episode(0)["actions"], ARRAYS["actions"])  # fmt: skip


@pytest.fixture
def refusing(s3_bucket) -> Iterator:
    """``s3_bucket`` with moto's IAM checks on: the tests' credentials are unknown to it."""
    def reset_auth(count: str) -> None:
        request = urllib.request.Request(f"{s3_bucket.server.endpoint_url}/moto-api/reset-auth",
                                         data=count.encode(), method="POST",
                                         headers={"Content-Type": "text/plain"})  # fmt: skip
        urllib.request.urlopen(request, timeout=10).read()

    reset_auth("0")
    try:
        yield s3_bucket
    finally:
        reset_auth("inf")


def test_refused_credentials_name_the_url_endpoint_and_fix(refusing):
    opts, url = refusing.storage_options, refusing.url("ds")
    message = (f"{url}/manifest.json: the store refused access (PermissionError: The AWS "
               "Access Key Id you provided does not exist in our records.) at endpoint_url "
               f"{opts['endpoint_url']}; check the credentials (storage_options key/secret")
    with pytest.raises(ObjectStoreAccessError, match=re.escape(message)) as got:
        Dataset(url, storage_options=opts)
    assert isinstance(got.value, PermissionError) and isinstance(got.value, KnonikError)
    with pytest.raises(ObjectStoreAccessError, match=re.escape(f"{url}/")):
        with DatasetWriter(url, preset="lossless-fast", storage_options=opts) as w:
            w.add_episode(ARRAYS)


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_an_unreachable_endpoint_names_it_and_the_fix(s3_server):
    endpoint = f"http://127.0.0.1:{_closed_port()}"
    opts = {**s3_server.storage_options(), "endpoint_url": endpoint,
            "config_kwargs": {"retries": {"max_attempts": 1}, "connect_timeout": 2}}
    with pytest.raises(ObjectStoreConnectionError, match=re.escape(
            f"s3://knonik-any/ds/manifest.json: cannot reach endpoint_url {endpoint} "
            "(EndpointConnectionError: ")) as got:
        Dataset("s3://knonik-any/ds", storage_options=opts)
    assert isinstance(got.value, ConnectionError)
    assert "that the server is running and reachable from this machine" in str(got.value)


def test_an_option_the_client_refuses_at_its_first_request_names_the_url(s3_bucket):
    """s3fs builds its session lazily: the option is refused by the first request."""
    url = s3_bucket.url("ds")
    with pytest.raises(StorageURLError, match=re.escape(
            f"{url}/manifest.json: storage options ['bogus', 'endpoint_url',")) as got:
        Dataset(url, storage_options={**s3_bucket.storage_options, "bogus": 1})
    assert "are not accepted by the store's client (TypeError: " in str(got.value)


def test_verify_raises_store_errors_instead_of_reporting_corrupt_data(
    s3_server, tmp_path, monkeypatch, capsys
):
    from knonik_torchrl.cli import main
    from knonik_torchrl.format.inspect import verify_path

    endpoint = f"http://127.0.0.1:{_closed_port()}"
    opts = {**s3_server.storage_options(), "endpoint_url": endpoint,
            "config_kwargs": {"retries": {"max_attempts": 1}, "connect_timeout": 2}}
    with pytest.raises(ObjectStoreConnectionError):
        verify_path("s3://knonik-any/ds", storage_options=opts)
    import json

    assert main(["verify", "s3://knonik-any/ds", "--storage-options", json.dumps(opts)]) == 2
    assert "CORRUPT" not in capsys.readouterr().out
    with DatasetWriter(tmp_path / "ds", preset="lossless-fast") as w:  # a store failing mid-run
        for _ in range(3):
            w.add_episode(ARRAYS)

    def unreachable(self, i, deep=False):
        if i == 1:
            raise ObjectStoreConnectionError(f"{self.path}: cannot reach the store")

    monkeypatch.setattr(Dataset, "verify_episode", unreachable)
    with pytest.raises(ObjectStoreConnectionError, match="cannot reach the store"):
        verify_path(tmp_path / "ds")


def test_closing_a_storage_stops_its_datasets_fetch_threads(s3_bucket):
    import threading

    from knonik_torchrl.storages import KnonikStorage

    url = s3_bucket.url("ds")
    with DatasetWriter(url, preset="lossless-fast", storage_options=s3_bucket.storage_options) as w:
        for _ in range(2):
            w.add_episode(ARRAYS)
    storage = KnonikStorage(url, cache="ram", storage_options=s3_bucket.storage_options)
    storage.dataset.prefetch([0, 1], keys=["actions"])
    assert storage.dataset._prefetcher is not None
    storage.close()
    assert storage.dataset._prefetcher is None  # its pool shut down, its bytes dropped
    for t in threading.enumerate():
        if t.name.startswith("knonik-fetch"):
            t.join(timeout=5)
            assert not t.is_alive()
