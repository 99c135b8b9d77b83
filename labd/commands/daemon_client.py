"""The labd REST API's HTTP client, as the CLI's daemon commands use it (httpx).

Its own module so that httpx is imported when a command talks to the daemon, not on every ``labd`` start.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
from collections.abc import Iterator
from typing import Any

import httpx

from labd.cli_common import config_from_args
from labd.core.errors import ConfigError, LabError


class DaemonError(LabError, RuntimeError):
    """The daemon refused a request or could not be reached."""


class Client:
    """A small synchronous client of the labd REST API."""

    def __init__(self, url: str, token: str | None, *, timeout_s: float = 10.0) -> None:
        self.url = url.rstrip("/")
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout_s)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self._http.close()

    def request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        try:
            response = self._http.request(method, path, **kwargs)
        except httpx.TransportError as err:
            raise DaemonError(
                f"cannot reach the daemon at {self.url} ({err}); is `labd serve` running?"
            ) from err
        if response.status_code >= 400:
            raise DaemonError(f"{method} {path}: {response.status_code} {_error_message(response)}")
        return response

    @contextlib.contextmanager
    def stream(self, path: str) -> Iterator[httpx.Response]:
        """A streamed GET (the live stream); a 4xx is returned, not raised, so callers can fall back."""
        try:
            with self._http.stream("GET", path, timeout=httpx.Timeout(10.0, read=None)) as response:
                yield response
        except httpx.TransportError as err:
            raise DaemonError(f"cannot reach the daemon at {self.url} ({err})") from err

    def json(self, method: str, path: str, **kwargs: Any) -> Any:
        return self.request(method, path, **kwargs).json()


def _error_message(response: httpx.Response) -> str:
    try:
        body = response.json()
    except ValueError:
        return response.text.strip()[:500]
    if isinstance(body, dict) and "message" in body:
        return str(body["message"])
    return json.dumps(body)[:500]


def client_from_args(args: argparse.Namespace) -> Client:
    """URL: LABD_URL, else http://api.host:api.port; token: LABD_TOKEN, else api.token_file if readable."""
    url = os.environ.get("LABD_URL")
    token = os.environ.get("LABD_TOKEN")
    if url is None or token is None:
        config = config_from_args(args)
        if url is None:
            host = config.api.host
            host = "127.0.0.1" if host in ("0.0.0.0", "") else host
            url = f"http://[{host}]:{config.api.port}" if ":" in host else f"http://{host}:{config.api.port}"
        if token is None:
            from labd.api.auth import read_token

            try:
                token = read_token(config.api.token_file)
            except ConfigError:
                token = None  # read-only commands may still work when api.public_read is on
    return Client(url, token)
