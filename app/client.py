"""A small client of Locus' REST API for the ``locus`` commands that talk to a running server."""

from __future__ import annotations

import os

import httpx

DEFAULT_URL = "http://127.0.0.1:8000"


class ApiError(Exception):
    """A request the server refused or could not be reached, told in one line."""


class Client:
    """``url`` and a key (``LOCUS_API_KEY`` when none is given) for every request."""

    def __init__(self, url: str = DEFAULT_URL, key: str | None = None, *, timeout_s: float = 30.0):
        self.url = url.rstrip("/")
        key = key or os.environ.get("LOCUS_API_KEY")
        self._http = httpx.Client(base_url=self.url, timeout=timeout_s,
                                  headers={"Authorization": f"Bearer {key}"} if key else {})

    def request(self, method: str, path: str, **kwargs) -> httpx.Response:
        try:
            response = self._http.request(method, path, **kwargs)
        except httpx.HTTPError as exc:
            raise ApiError(f"{self.url}: {exc or type(exc).__name__}") from None
        if response.status_code >= 400:
            try:
                detail = response.json().get("detail", response.text)
            except ValueError:
                detail = response.text[:300]
            raise ApiError(f"{response.status_code} {detail}")
        return response

    def get(self, path: str, **kwargs):
        return self.request("GET", path, **kwargs).json()

    def post(self, path: str, **kwargs):
        return self.request("POST", path, **kwargs).json()

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
