"""SiteModels per site, rebuilt when the site's version moves; survey models trained beside.

Every change to a deployment or survey bumps ``sites.version``; the cache re-reads that one
integer at most every ``recheck_s`` per site, so several workers see each other's edits
within that time, and edits made in this process are seen at once (``invalidate``).

A new version's arrays are built at once (cheap: ingestion validates against them); its
survey models are fitted by the :class:`~app.locating.training.Trainer` in the background,
and until they swap in the previous version's models keep serving wherever the deployment's
geometry is unchanged (a new survey line, a renamed zone), so locating never waits.

The cache reads storage only through ``source`` (``version``, ``site`` and ``survey`` of a
site id, plain data; :class:`app.training.service.DatabaseSource` in the server).
"""

from __future__ import annotations

import threading
import time
from dataclasses import replace
from typing import Protocol

from app.locating.site_model import SiteModel
from app.locating.training import Trainer, TrainedModels, train_site


class SiteSource(Protocol):
    def version(self, site_id: str) -> int | None: ...

    def site(self, site_id: str) -> dict | None:
        """{"version", "deployment" (the file's JSON form), "method", "nlos_classifier"}."""

    def survey(self, site_id: str) -> tuple[list[dict], list[dict]]:
        """(WiFi rows, UWB rows) as ``SiteModel.wifi_survey`` / ``floor_survey`` read them."""

    # Optional (model versions, :mod:`app.training.versions`): a source without them fits
    # every site version itself and keeps nothing.
    # def record_fit(self, site_id, trained) -> int | None   store a fit; its version number
    # def live_version(self, site_id, site_version) -> int | None   the version serving it
    # def load_version(self, site_id, number) -> TrainedModels | None


class SiteCache:
    def __init__(self, source: SiteSource, *, settings, recheck_s: float = 1.0, trainer: Trainer | None = None,
                 unavailable: tuple[type[BaseException], ...] = ()):
        """``settings``: the engine's :class:`~app.locating.engine.EngineSettings`, the same
        object the engine runs with, so every setting reaches the survey models too.
        ``unavailable``: what ``source`` raises when storage cannot be reached; a site already
        cached is then served as it was (locating on the model we have beats not locating; edits
        made meanwhile are picked up once storage answers again)."""
        self._source = source
        self._unavailable = unavailable
        self._settings = settings
        self._recheck_s = recheck_s
        self.trainer = trainer or Trainer()
        self._models: dict[str, tuple[SiteModel, float]] = {}
        self._trained: dict[str, TrainedModels] = {}
        self._lock = threading.Lock()

    def get(self, site_id: str) -> SiteModel | None:
        now = time.monotonic()
        cached = self._models.get(site_id)
        if cached is not None and now - cached[1] < self._recheck_s:
            return cached[0]
        with self._lock:
            cached = self._models.get(site_id)
            try:
                return self._refresh(site_id, cached, now)
            except self._unavailable:
                if cached is None:
                    raise
                return cached[0]

    def _refresh(self, site_id: str, cached, now: float) -> SiteModel | None:
        """Call with the lock held."""
        version = self._source.version(site_id)
        if version is None:
            self._models.pop(site_id, None)
            self._trained.pop(site_id, None)
            return None
        if cached is not None and cached[0].version == version:
            self._models[site_id] = (cached[0], now)
            return cached[0]
        record = self._source.site(site_id)
        if record is None:
            return None
        model = SiteModel.from_deployment(record["deployment"], version=record["version"],
                                          method=record["method"], nlos_classifier=record["nlos_classifier"],
                                          zone_margin_m=record.get("zone_margin_m"),
                                          zone_dwell_s=record.get("zone_dwell_s"),
                                          faul_online_updates=record.get("faul_online_updates"),
                                          faul_online_max_per_zone=record.get("faul_online_max_per_zone"))
        self._models[site_id] = (model, now)
        previous = self._trained.get(site_id)
        methods = self._methods(model)
        if previous is not None and previous.geometry_key == model.geometry_key():
            model.trained = previous  # serves until the new fit swaps in
            if previous.site_version == model.version and methods <= previous.methods:
                return model
        stored = self._live_version(model, previous)
        if stored is not None and stored.geometry_key == model.geometry_key() and methods <= stored.methods:
            model.trained = stored  # fitted (or restored) for this version by some process: serve it
            self._trained[site_id] = stored
            return model
        self._schedule(model, methods)
        return model

    def _live_version(self, model: SiteModel, previous: TrainedModels | None) -> TrainedModels | None:
        """The recorded version that serves ``model``'s site version, if any (reusing the one in
        memory when it is that version)."""
        live_version = getattr(self._source, "live_version", None)
        if live_version is None:
            return None
        number = live_version(model.site_id, model.version)
        if number is None:
            return None
        if previous is not None and previous.number == number:
            return previous
        trained = self._source.load_version(model.site_id, number)
        if trained is not None:
            self.trainer.serving(model.site_id, trained)
        return trained

    def _methods(self, model: SiteModel) -> frozenset[str]:
        return frozenset({self._settings.method, model.method or self._settings.method})

    def _schedule(self, model: SiteModel, methods: frozenset[str]) -> None:
        settings = replace(self._settings, nlos_classifier=model.nlos_classifier or self._settings.nlos_classifier)

        def job() -> TrainedModels:
            wifi, uwb = self._source.survey(model.site_id)
            return train_site(model, wifi, uwb, settings=settings, methods=methods)

        def install(trained: TrainedModels) -> TrainedModels:
            record_fit = getattr(self._source, "record_fit", None)
            if record_fit is not None:
                try:
                    trained = replace(trained, number=record_fit(model.site_id, trained))
                except self._unavailable:  # serve it anyway; the next fit is recorded
                    pass
            model.trained = trained  # one assignment: the engine sees old or new, whole
            with self._lock:
                self._trained[model.site_id] = trained
            return trained

        self.trainer.submit(model, job, install)

    def status(self, site_id: str) -> dict | None:
        """The site's model status (``GET /api/v1/sites/{site_id}/models``), None if unknown."""
        model = self.get(site_id)
        if model is None:
            return None
        out = self.trainer.status(site_id).to_dict(site_id)
        out["site_version"] = model.version
        # Each floor's ranging sigma as this process's engine estimated it (issue 10 item 2).
        out["ranging"] = model.ranging_status()
        if model.nlos_thresholds:  # nlos_classifier "adaptive" (issue 10 item 6)
            out["nlos_threshold"] = model.nlos_threshold_status()
        return out

    def wait_trained(self, site_id: str, timeout_s: float | None = None) -> None:
        """Block until the site's latest training finished (tests, scripts)."""
        self.get(site_id)
        self.trainer.wait(site_id, timeout_s)

    def invalidate(self, site_id: str | None = None) -> None:
        with self._lock:
            if site_id is None:
                self._models.clear()
            else:
                self._models.pop(site_id, None)

    def close(self) -> None:
        self.trainer.shutdown()
