"""Model versions (issue 12): every fit of a site's survey models, stored with what it was
fitted on and its cross-validated figures, one of them live.

A fit is recorded by the process that made it (:meth:`record`), in the transaction that
makes it live: the previous live row loses ``live_for_version`` and the new one gets it, so
every process that next refreshes the site finds exactly one live version. Restoring an
earlier version moves the mark back and bumps the site's version, which is how other
workers learn of it (they re-read one integer per site each ``LOCUS_SITE_CACHE_RECHECK_S``).
A restored version serves until the survey or the deployment changes again; then a new fit
follows as always.

The fitted models themselves are kept (a zlib-compressed pickle, written and read only by
Locus, never from outside) for the newest :data:`KEEP_MODELS` versions and the live one;
older rows keep their figures but can no longer be restored.
"""

from __future__ import annotations

import pickle
import zlib
from dataclasses import replace
from datetime import datetime, timezone

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from app.deployment import repository as deployment_repository
from app.errors import Conflict, NotFound
from app.locating.training import TrainedModels, fit_figures, geometry_digest
from app.storage.models import ModelVersion

#: How many of a site's newest versions keep their fitted models (and so can be restored).
KEEP_MODELS = 5


def dumps(trained: TrainedModels) -> bytes:
    return zlib.compress(pickle.dumps(replace(trained, number=None), protocol=pickle.HIGHEST_PROTOCOL), 6)


def loads(blob: bytes, number: int) -> TrainedModels:
    return replace(pickle.loads(zlib.decompress(blob)), number=number)


def _set_live(session: Session, site_id: str, row: ModelVersion, site_version: int) -> None:
    session.execute(update(ModelVersion).where(ModelVersion.site_id == site_id, ModelVersion.id != row.id,
                                               ModelVersion.live_for_version.is_not(None))
                    .values(live_for_version=None))
    session.flush()
    row.live_for_version = site_version


def record(session: Session, site_id: str, trained: TrainedModels) -> int | None:
    """Store one fit as the site's next version, live if the site is still at the version it
    was fitted for; returns its number (None: the site is gone). A fit of a site version that
    another process has recorded already is not stored twice: that version's number comes back."""
    current = deployment_repository.lock_site(session, site_id)
    if current is None:
        return None
    live = session.execute(select(ModelVersion).where(ModelVersion.site_id == site_id,
                                                      ModelVersion.live_for_version.is_not(None))).scalar_one_or_none()
    if live is not None and live.live_for_version == trained.site_version:
        return live.number
    number = (session.execute(select(func.max(ModelVersion.number)).where(ModelVersion.site_id == site_id))
              .scalar_one() or 0) + 1
    blob = dumps(trained)
    row = ModelVersion(site_id=site_id, number=number, site_version=trained.site_version,
                       geometry=geometry_digest(trained.geometry_key), methods=sorted(trained.methods),
                       survey_lines=dict(trained.survey_lines), figures=fit_figures(trained),
                       fitted_at=datetime.fromtimestamp(trained.fitted_at, timezone.utc), models=blob,
                       models_bytes=len(blob))
    session.add(row)
    session.flush()
    if current == trained.site_version:
        _set_live(session, site_id, row, current)
    _prune(session, site_id)
    return number


def _prune(session: Session, site_id: str) -> None:
    keep = select(ModelVersion.id).where(ModelVersion.site_id == site_id).order_by(
        ModelVersion.number.desc()).limit(KEEP_MODELS).scalar_subquery()
    session.execute(update(ModelVersion).where(ModelVersion.site_id == site_id, ModelVersion.id.not_in(keep),
                                               ModelVersion.live_for_version.is_(None),
                                               ModelVersion.models.is_not(None)).values(models=None))


def live_number(session: Session, site_id: str, site_version: int) -> int | None:
    """The version that serves ``site_version`` of the site, if one was recorded or restored for it."""
    return session.execute(select(ModelVersion.number).where(
        ModelVersion.site_id == site_id, ModelVersion.live_for_version == site_version)).scalar_one_or_none()


def load(session: Session, site_id: str, number: int) -> TrainedModels | None:
    blob = session.execute(select(ModelVersion.models).where(
        ModelVersion.site_id == site_id, ModelVersion.number == number)).scalar_one_or_none()
    return None if blob is None else loads(blob, number)


def describe(row: ModelVersion) -> dict:
    return {"number": row.number, "live": row.live_for_version is not None, "site_version": row.site_version,
            "fitted_at": row.fitted_at.isoformat(),
            "restored_at": row.restored_at.isoformat() if row.restored_at else None,
            "methods": list(row.methods), "survey_lines": dict(row.survey_lines), "figures": row.figures,
            "restorable": row.models is not None, "models_bytes": row.models_bytes}


def _site_or_404(session: Session, site_id: str) -> None:
    if deployment_repository.site_version(session, site_id) is None:
        raise NotFound(f"site {site_id!r} not found")


def list_versions(session: Session, site_id: str) -> list[dict]:
    """Every recorded version of the site, newest first."""
    _site_or_404(session, site_id)
    rows = session.execute(select(ModelVersion).where(ModelVersion.site_id == site_id)
                           .order_by(ModelVersion.number.desc())).scalars()
    return [describe(r) for r in rows]


def get_version(session: Session, site_id: str, number: int) -> dict:
    _site_or_404(session, site_id)
    row = session.execute(select(ModelVersion).where(ModelVersion.site_id == site_id,
                                                     ModelVersion.number == number)).scalar_one_or_none()
    if row is None:
        raise NotFound(f"site {site_id!r} has no model version {number}")
    return describe(row)


def _flatten(figures: dict, prefix: str = "") -> dict:
    out: dict = {}
    for key, value in figures.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, f"{name}."))
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            out[name] = value
    return out


def compare(session: Session, site_id: str, a: int, b: int) -> dict:
    """Two versions side by side: their survey lines and every numeric figure either has,
    with ``b - a`` where both have it."""
    first, second = get_version(session, site_id, a), get_version(session, site_id, b)
    fa, fb = _flatten(first["figures"]), _flatten(second["figures"])
    figures = []
    for key in sorted(set(fa) | set(fb)):
        va, vb = fa.get(key), fb.get(key)
        figures.append({"figure": key, "a": va, "b": vb,
                        "change": None if va is None or vb is None else round(vb - va, 4)})
    return {"site_id": site_id, "a": first, "b": second, "figures": figures}


def restore(session: Session, site_id: str, number: int, geometry: str) -> dict:
    """Make version ``number`` live again. ``geometry``: the digest of the site's anchor layout
    now; a version fitted for another layout cannot serve it (409), nor one whose models
    were pruned (409)."""
    current = deployment_repository.lock_site(session, site_id)
    if current is None:
        raise NotFound(f"site {site_id!r} not found")
    row = session.execute(select(ModelVersion).where(ModelVersion.site_id == site_id,
                                                     ModelVersion.number == number)).scalar_one_or_none()
    if row is None:
        raise NotFound(f"site {site_id!r} has no model version {number}")
    if row.models is None:
        raise Conflict(f"model version {number} is older than the newest {KEEP_MODELS}: its models were not kept")
    if row.geometry != geometry:
        raise Conflict(f"model version {number} was fitted for another anchor layout (anchors, APs, zones or "
                       "LOS-sets changed since); fit the current survey instead")
    deployment_repository.bump_version(session, site_id)
    _set_live(session, site_id, row, current + 1)
    row.restored_at = datetime.now(timezone.utc)
    session.flush()
    return describe(row)
