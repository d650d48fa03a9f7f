"""Every query on API keys."""

from __future__ import annotations

from datetime import datetime, timedelta

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from app.storage.models import ApiKey


def by_name(session: Session, name: str) -> ApiKey | None:
    return session.scalar(select(ApiKey).where(ApiKey.name == name))


def by_digest(session: Session, digest: str) -> ApiKey | None:
    return session.scalar(select(ApiKey).where(ApiKey.secret_sha256 == digest))


def list_keys(session: Session, *, site_id: str | None = None) -> list[ApiKey]:
    query = select(ApiKey).order_by(ApiKey.name)
    if site_id is not None:
        query = query.where(ApiKey.site_id == site_id)
    return list(session.scalars(query))


def add(session: Session, key: ApiKey) -> None:
    session.add(key)
    session.flush()


def touch(session: Session, key_id: int, now: datetime, *, every: timedelta) -> None:
    """Record use, at most once per ``every`` (a write per request would cost more than the request)."""
    session.execute(
        update(ApiKey)
        .where(ApiKey.id == key_id)
        .where((ApiKey.last_used_at.is_(None)) | (ApiKey.last_used_at < now - every))
        .values(last_used_at=now)
    )


def count_active(session: Session) -> int:
    return len(session.scalars(select(ApiKey.id).where(ApiKey.revoked_at.is_(None))).all())
