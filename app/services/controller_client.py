"""The web server's requests to the controller, each signed (``app.signing``): the controller
takes commands from nobody else."""

from __future__ import annotations

import json
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any
from urllib.parse import urlsplit

import httpx

from app import signing

# One TLS context for every request: httpx builds one per call otherwise (loading the CA
# bundle), ~20-35 ms of CPU on the web server per proxied controller call, also over plain
# http. The same defaults as ``verify=True``.
_TLS = httpx.create_ssl_context()


class ControllerClient:
    def __init__(self, base_url: str, secret: str) -> None:
        self.base = base_url.rstrip("/")
        self.secret = secret

    def _headers(self, method: str, path: str, body: bytes) -> dict[str, str]:
        # The controller checks the signature against the path it sees, so a base URL with a
        # prefix signs the full path.
        full = urlsplit(self.base).path + urlsplit(path).path
        headers = {signing.HEADER: signing.sign_request(self.secret, method, full, body)}
        if body:
            headers["Content-Type"] = "application/json"
        return headers

    def post(self, path: str, payload: Any = None, timeout: float = 5) -> httpx.Response:
        body = b"" if payload is None else json.dumps(payload).encode()
        return httpx.post(
            self.base + path, content=body, headers=self._headers("POST", path, body),
            timeout=timeout, verify=_TLS,
        )  # fmt: skip

    def get(self, path: str, timeout: float = 2) -> httpx.Response:
        return httpx.get(
            self.base + path, headers=self._headers("GET", path, b""), timeout=timeout, verify=_TLS
        )

    @asynccontextmanager
    async def stream(self, path: str) -> AsyncIterator[httpx.Response]:
        async with (
            httpx.AsyncClient(timeout=None, verify=_TLS) as client,
            client.stream("GET", self.base + path, headers=self._headers("GET", path, b"")) as r,
        ):
            yield r
