"""A real S3 API on the loopback interface: moto's server, with latency and counters.

:class:`LoopbackS3` is ``moto.server.ThreadedMotoServer`` bound to ``127.0.0.1`` on a
free port, its WSGI app wrapped to sleep ``latency_s`` before answering each request
(a fixed round trip, as an object store across a network has) and to count requests,
methods and response bytes. ``benchmarks/bench_remote.py`` runs it in a child process.

``s3_server`` (session) starts one; ``s3_bucket`` (per test) creates a fresh bucket and
yields a :class:`Bucket` with the storage options a client needs::

    {"endpoint_url": "http://127.0.0.1:PORT", "key": "testing", "secret": "testing"}
"""

from __future__ import annotations

import json
import logging
import os
import time
import uuid
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import pytest

#: What the client needs besides the endpoint; moto accepts any credentials.
CREDENTIALS = {"key": "testing", "secret": "testing"}
_ENV = {
    "AWS_ACCESS_KEY_ID": "testing",
    "AWS_SECRET_ACCESS_KEY": "testing",
    "AWS_DEFAULT_REGION": "us-east-1",
    "NO_PROXY": "127.0.0.1,localhost",
    "no_proxy": "127.0.0.1,localhost",
}


def loopback_environment() -> dict[str, str | None]:
    """Set fake AWS credentials and bypass proxies for loopback; returns the old values."""
    old = {name: os.environ.get(name) for name in _ENV}
    os.environ.update(_ENV)
    for name in ("HTTP_PROXY", "HTTPS_PROXY", "http_proxy", "https_proxy"):
        old.setdefault(name, os.environ.pop(name, None))
    return old


def restore_environment(old: dict[str, str | None]) -> None:
    for name, value in old.items():
        if value is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = value


_METHODS = ("GET", "PUT", "HEAD", "DELETE", "POST")
_LATENCY, _REQUESTS, _BYTES, _FIRST_METHOD = 0, 1, 2, 3


def _counting_app(app: Any, shared: Any) -> Any:
    """``app`` sleeping ``shared[_LATENCY]`` s per request, counting into ``shared``."""

    def counted(body: Iterable[bytes]) -> Iterator[bytes]:
        try:
            for chunk in body:
                with shared.get_lock():
                    shared[_BYTES] += len(chunk)
                yield chunk
        finally:
            close = getattr(body, "close", None)
            if close is not None:
                close()

    def wrapped(environ: dict[str, Any], start_response: Any) -> Iterable[bytes]:
        delay = shared[_LATENCY]
        if delay:
            time.sleep(delay)
        method = environ.get("REQUEST_METHOD", "?")
        with shared.get_lock():
            shared[_REQUESTS] += 1
            if method in _METHODS:
                shared[_FIRST_METHOD + _METHODS.index(method)] += 1
        return counted(app(environ, start_response))

    return wrapped


def _moto_server(shared: Any) -> Any:
    """``moto.server.ThreadedMotoServer`` on 127.0.0.1, a free port, its app wrapped."""
    from moto.server import ThreadedMotoServer

    class _Server(ThreadedMotoServer):
        def _server_entry(self) -> None:  # moto's own, with the WSGI app wrapped
            from moto.moto_server.werkzeug_app import (
                DomainDispatcherApplication,
                MotoRequestHandler,
                create_backend_app,
            )
            from werkzeug.serving import make_server

            app = DomainDispatcherApplication(create_backend_app)
            self._server = make_server(
                self._ip_address, self._port, _counting_app(app, shared), True,
                request_handler=MotoRequestHandler,
            )  # fmt: skip
            self._server_ready_event.set()
            self._server.serve_forever()

    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # no line per request
    return _Server(ip_address="127.0.0.1", port=0, verbose=False)


def _serve_in_child(shared: Any, conn: Any) -> None:
    loopback_environment()
    server = _moto_server(shared)
    server.start()
    conn.send(server.get_host_and_port())
    conn.recv()  # until the parent says stop (or dies)
    server.stop()


class LoopbackS3:
    """moto's threaded S3 server on ``127.0.0.1:<free port>``, ``latency_s`` per request.

    ``start()`` serves from a thread of this process (tests); ``start(process=True)``
    from a child process, so that the server's Python work does not compete with the
    client's for this process's GIL (benchmarks). Counters and the latency live in
    shared memory either way.

    Attributes:
        latency_s: seconds each request waits before it is served (settable live).
        requests, bytes_sent, methods: counters since :meth:`reset_counters`.
    """

    def __init__(self, latency_s: float = 0.0) -> None:
        import multiprocessing

        self._ctx = multiprocessing.get_context("spawn")
        self._shared = self._ctx.Array("d", _FIRST_METHOD + len(_METHODS))
        self.latency_s = latency_s
        self._server: Any = None
        self._child: Any = None
        self._conn: Any = None

    @property
    def latency_s(self) -> float:
        return float(self._shared[_LATENCY])

    @latency_s.setter
    def latency_s(self, value: float) -> None:
        self._shared[_LATENCY] = float(value)

    @property
    def requests(self) -> int:
        return int(self._shared[_REQUESTS])

    @property
    def bytes_sent(self) -> int:
        return int(self._shared[_BYTES])

    @property
    def methods(self) -> Counter[str]:
        counts = self._shared[_FIRST_METHOD:]
        return Counter({m: int(n) for m, n in zip(_METHODS, counts, strict=True) if n})

    def reset_counters(self) -> None:
        with self._shared.get_lock():
            for i in range(_REQUESTS, len(self._shared)):
                self._shared[i] = 0

    def start(self, *, process: bool = False) -> LoopbackS3:
        if process:
            self._conn, child_conn = self._ctx.Pipe()
            self._child = self._ctx.Process(
                target=_serve_in_child, args=(self._shared, child_conn), daemon=True
            )
            self._child.start()
            host, port = self._conn.recv()
        else:
            self._server = _moto_server(self._shared)
            self._server.start()
            host, port = self._server.get_host_and_port()
        self.endpoint_url = f"http://{host}:{port}"
        return self

    def stop(self) -> None:
        if self._server is not None:
            self._server.stop()
            self._server = None
        if self._child is not None:
            self._conn.send("stop")
            self._child.join(timeout=10)
            if self._child.is_alive():
                self._child.terminate()
            self._child = None

    def storage_options(self) -> dict[str, str]:
        return {"endpoint_url": self.endpoint_url, **CREDENTIALS}

    def make_bucket(self, name: str | None = None) -> str:
        import fsspec

        name = name or f"knonik-{uuid.uuid4().hex[:12]}"
        fsspec.filesystem("s3", **self.storage_options()).mkdir(name)
        return name


@dataclass
class Bucket:
    """A fresh bucket on the loopback server."""

    server: LoopbackS3
    name: str

    @property
    def storage_options(self) -> dict[str, str]:
        return self.server.storage_options()

    @property
    def options_json(self) -> str:
        """The storage options as the CLI's ``--storage-options`` takes them."""
        return json.dumps(self.storage_options)

    def url(self, *parts: str) -> str:
        return "/".join([f"s3://{self.name}", *parts])


@pytest.fixture(scope="session")
def s3_server() -> Iterator[LoopbackS3]:
    pytest.importorskip("moto.server", reason="needs moto[server] (the dev extra)")
    pytest.importorskip("s3fs", reason="needs s3fs (the dev extra)")
    old = loopback_environment()
    server = LoopbackS3().start()
    try:
        yield server
    finally:
        server.stop()
        restore_environment(old)


@pytest.fixture
def s3_bucket(s3_server: LoopbackS3) -> Iterator[Bucket]:
    s3_server.latency_s = 0.0
    s3_server.reset_counters()
    yield Bucket(s3_server, s3_server.make_bucket())
    s3_server.latency_s = 0.0
