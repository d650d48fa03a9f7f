"""Where the site cache reads a site from: the database, as plain data (the deployment
file's JSON form and survey rows), so ``locating/`` never touches storage or pydantic."""

from __future__ import annotations

from app.deployment import repository as deployment_repository
from app.storage.db import Database
from app.survey import repository as survey_repository
from app.training import versions


class DatabaseSource:
    """``SiteSource`` over the database (each call in its own session)."""

    def __init__(self, db: Database):
        self._db = db

    def version(self, site_id: str) -> int | None:
        with self._db.unit_of_work() as session:
            return deployment_repository.site_version(session, site_id)

    def site(self, site_id: str) -> dict | None:
        with self._db.unit_of_work() as session:
            site = deployment_repository.get_site(session, site_id)
            if site is None:
                return None
            doc = deployment_repository.load_document(session, site)
            own = deployment_repository.site_settings(session, site_id)
            return {"version": site.version, "deployment": doc.dump(), **own}

    def survey(self, site_id: str) -> tuple[list[dict], list[dict]]:
        # A survey of tens of thousands of lines may take longer to read than a request may.
        with self._db.unit_of_work(timeout_s=300.0) as session:
            return (survey_repository.wifi_fingerprints(session, site_id),
                    survey_repository.uwb_fingerprints(session, site_id))

    # Model versions (issue 12): a fit recorded by the process that made it, found by the others.

    def record_fit(self, site_id: str, trained) -> int | None:
        with self._db.unit_of_work(timeout_s=120.0) as session:
            return versions.record(session, site_id, trained)

    def live_version(self, site_id: str, site_version: int) -> int | None:
        with self._db.unit_of_work() as session:
            return versions.live_number(session, site_id, site_version)

    def load_version(self, site_id: str, number: int):
        with self._db.unit_of_work(timeout_s=120.0) as session:
            return versions.load(session, site_id, number)
