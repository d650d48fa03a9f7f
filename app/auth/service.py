"""Keys: made, listed, revoked, and checked on every request (through a short cache).

A key is ``locus_`` and 32 random bytes (URL-safe base64). Only its SHA-256 is stored: with a
secret of 256 random bits a slow password hash adds nothing but cost, and a fast one lets a
request be checked with one dictionary lookup once the key is cached.
"""

from __future__ import annotations

import hashlib
import logging
import secrets
import threading
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

from sqlalchemy.orm import Session

from app.auth import repository
from app.auth.schemas import SCOPES, KeyCreated, KeyOut
from app.errors import Conflict, LocusError, NotFound
from app.storage.db import DatabaseUnavailable
from app.storage.models import ApiKey

log = logging.getLogger("locus.auth")
SECRET_PREFIX = "locus_"


class Unauthenticated(LocusError):
    """No key, or a key this server does not know: 401 with ``WWW-Authenticate: Bearer``."""

    def __init__(self, message: str, *, invalid: bool = False):
        challenge = 'Bearer realm="locus"' + (', error="invalid_token"' if invalid else "")
        super().__init__(message, status=401, field="authorization", headers={"WWW-Authenticate": challenge})


class Forbidden(LocusError):
    def __init__(self, message: str, *, field: str | None = None):
        super().__init__(message, status=403, field=field)


@dataclass(frozen=True)
class Principal:
    """Who is asking: a key's name, scope and site (None: every site); ``kind`` says what the
    name is ("key", or "topic" for an MQTT topic bound to its site)."""

    name: str | None
    scope: str
    site_id: str | None
    kind: str = "key"

    @property
    def label(self) -> str:
        return f"{self.kind} {self.name!r}"

    def allows(self, scope: str) -> bool:
        return SCOPES.index(self.scope) >= SCOPES.index(scope)

    def may_use(self, site_id: str | None) -> bool:
        return self.site_id is None or site_id == self.site_id

    def require_site(self, site_id: str | None, *, field: str = "site_id") -> None:
        if not self.may_use(site_id):
            raise Forbidden(f"{self.label} works on site {self.site_id!r} only, not {site_id!r}", field=field)

    def require_scope(self, scope: str) -> None:
        if not self.allows(scope):
            raise Forbidden(f"{self.label} has scope {self.scope!r}; this needs {scope!r}")


#: Everyone, when LOCUS_AUTH=off.
OPEN = Principal(name=None, scope="admin", site_id=None)


def digest(secret: str) -> str:
    return hashlib.sha256(secret.encode("utf-8", errors="surrogatepass")).hexdigest()


def _out(key: ApiKey) -> KeyOut:
    return KeyOut(name=key.name, scope=key.scope, site_id=key.site_id, prefix=key.prefix, created_at=key.created_at,
                  last_used_at=key.last_used_at, revoked_at=key.revoked_at)


def create_key(session: Session, *, name: str, scope: str, site_id: str | None) -> KeyCreated:
    if scope not in SCOPES:
        raise LocusError(f"unknown scope {scope!r}; expected one of {list(SCOPES)}", field="scope")
    if repository.by_name(session, name) is not None:
        raise Conflict(f"a key named {name!r} exists already (names stay taken after revocation)", field="name")
    secret = SECRET_PREFIX + secrets.token_urlsafe(32)
    key = ApiKey(name=name, scope=scope, site_id=site_id, secret_sha256=digest(secret), prefix=secret[:12],
                 created_at=datetime.now(timezone.utc))
    repository.add(session, key)
    return KeyCreated(**_out(key).model_dump(), secret=secret)


def list_keys(session: Session, *, site_id: str | None = None) -> list[KeyOut]:
    return [_out(k) for k in repository.list_keys(session, site_id=site_id)]


def revoke_key(session: Session, name: str, *, site_id: str | None = None) -> KeyOut:
    """Revoke ``name``; with ``site_id`` only a key of that site (a site's admin manages its own)."""
    key = repository.by_name(session, name)
    if key is None or (site_id is not None and key.site_id != site_id):
        raise NotFound(f"no key named {name!r}", field="name")
    if key.revoked_at is None:
        key.revoked_at = datetime.now(timezone.utc)
    return _out(key)


class KeyStore:
    """Checks secrets against the database through a small cache.

    A hit (known or unknown key) is trusted for ``cache_s``; a revocation in this process
    clears the cache at once, and other processes notice within ``cache_s``. When the database
    cannot be reached, a key seen before keeps working on its last known state, so a live
    websocket or a cached reader is not cut off by an outage it does not need the database for.
    Lookups run on their own few threads, never behind request threads waiting on a hung
    database.
    """

    def __init__(self, db, *, cache_s: float = 10.0, max_entries: int = 10_000):
        self._db = db
        self._cache_s = cache_s
        self._max_entries = max_entries
        self._cache: OrderedDict[str, tuple[Principal | None, float]] = OrderedDict()  # digest -> (who, until)
        self._lock = threading.Lock()
        self.executor = ThreadPoolExecutor(max_workers=4, thread_name_prefix="locus-keys")

    def cached(self, secret: str) -> tuple[bool, Principal | None]:
        """(fresh hit, principal) without touching the database."""
        entry = self._cache.get(digest(secret))
        if entry is None or time.monotonic() > entry[1]:
            return False, None
        return True, entry[0]

    def lookup(self, secret: str) -> Principal | None:
        """The key's principal, None for an unknown or revoked key (blocking: call off the loop)."""
        key_digest = digest(secret)
        try:
            with self._db.unit_of_work() as session:
                key = repository.by_digest(session, key_digest)
                principal = None
                if key is not None and key.revoked_at is None:
                    principal = Principal(name=key.name, scope=key.scope, site_id=key.site_id)
                    repository.touch(session, key.id, datetime.now(timezone.utc), every=timedelta(minutes=1))
        except DatabaseUnavailable:
            stale = self._cache.get(key_digest)
            if stale is not None and stale[0] is not None:
                return stale[0]
            raise
        with self._lock:
            self._cache[key_digest] = (principal, time.monotonic() + self._cache_s)
            self._cache.move_to_end(key_digest)
            while len(self._cache) > self._max_entries:
                self._cache.popitem(last=False)
        return principal

    def invalidate(self) -> None:
        with self._lock:
            self._cache.clear()

    def close(self) -> None:
        self.executor.shutdown(wait=False, cancel_futures=True)
