"""SiteModels per site, rebuilt when the site's version moves.

Every change to a deployment or survey bumps ``sites.version``; the cache re-reads that one
integer at most every ``recheck_s`` per site, so several workers see each other's edits
within that time, and edits made in this process are seen at once (``invalidate``).
"""

from __future__ import annotations

import threading
import time

from app.deployment import repository as deployment_repository
from app.locating.site_model import SiteModel
from app.storage.db import Database, DatabaseUnavailable
from app.survey import repository as survey_repository


class SiteCache:
    def __init__(self, db: Database, *, wifi_neighbors: int = 3, recheck_s: float = 1.0):
        self._db = db
        self._wifi_neighbors = wifi_neighbors
        self._recheck_s = recheck_s
        self._models: dict[str, tuple[SiteModel, float]] = {}
        self._lock = threading.Lock()

    def get(self, site_id: str) -> SiteModel | None:
        now = time.monotonic()
        cached = self._models.get(site_id)
        if cached is not None and now - cached[1] < self._recheck_s:
            return cached[0]
        with self._lock:
            cached = self._models.get(site_id)
            try:
                loaded = self._load(site_id, cached)
            except DatabaseUnavailable:
                if cached is None:
                    raise
                # Locating on the model we have beats not locating: edits made meanwhile are
                # picked up once the database answers again.
                return cached[0]
            if loaded is None:
                self._models.pop(site_id, None)
                return None
            self._models[site_id] = (loaded, now)
            return loaded

    def _load(self, site_id: str, cached) -> SiteModel | None:
        with self._db.unit_of_work() as session:
            version = deployment_repository.site_version(session, site_id)
            if version is None:
                return None
            if cached is not None and cached[0].version == version:
                return cached[0]
            site = deployment_repository.get_site(session, site_id)
            doc = deployment_repository.load_document(session, site)
            wifi = survey_repository.wifi_fingerprints(session, site_id)
            uwb = survey_repository.uwb_fingerprints(session, site_id)
            own = deployment_repository.site_settings(session, site_id)
        return SiteModel.build(
            doc, version=version, wifi_fingerprints=wifi, uwb_fingerprints=uwb,
            wifi_neighbors=self._wifi_neighbors, method=own["method"], nlos_classifier=own["nlos_classifier"],
        )

    def invalidate(self, site_id: str | None = None) -> None:
        with self._lock:
            if site_id is None:
                self._models.clear()
            else:
                self._models.pop(site_id, None)
