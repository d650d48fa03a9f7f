"""Every setting of the server, read once from ``LOCUS_*`` environment variables."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

#: How a range is judged LOS/NLOS (LOCUS_NLOS_CLASSIFIER, ``locus eval --nlos-classifier``): the core's vocabulary.
from app.estimation.methods import METHODS, NLOS_CLASSIFIERS  # noqa: E402


class Settings(BaseSettings):
    """Server settings. Each field is the environment variable ``LOCUS_<NAME>``."""

    model_config = SettingsConfigDict(env_prefix="LOCUS_", extra="ignore")

    database_url: str = Field(
        default_factory=lambda: f"sqlite:///{Path.cwd() / 'locus.db'}",
        description="SQLAlchemy URL; SQLite file in the working directory by default.",
    )
    host: str = Field(default="127.0.0.1", description="Address `locus serve` binds to.")
    port: int = Field(default=8000, ge=1, le=65535, description="Port `locus serve` listens on.")
    workers: int = Field(default=1, ge=1, description="uvicorn worker processes for `locus serve`.")
    redis_url: str | None = Field(
        default=None,
        description="redis://... to fan positions out between several workers; unset = in-process.",
    )
    broker_url: str | None = Field(
        default=None,
        description="nats://host:4222: a durable log (NATS JetStream) between ingestion and locating, partitioned "
                    "by tag, so several processes and hosts share the work (`locus serve --role ingest`, "
                    "`locus locate`) and fixes reach every process's websockets; unset = one process does both.",
    )
    role: Literal["all", "ingest", "locate"] = Field(
        default="all",
        description="What this process does: all (serve HTTP, take reports and locate them), ingest (serve HTTP "
                    "and take reports; locators elsewhere, through LOCUS_BROKER_URL) or locate (`locus locate`).",
    )
    partitions: int = Field(
        default=16, ge=1, le=1024,
        description="Partitions of the report log (fixed for an installation: a tag's partition is a hash of its id "
                    "modulo this); at least the most locator processes you will run.",
    )
    partition_lease_s: float = Field(
        default=6.0, ge=1.0, le=300.0,
        description="A locator that stops renewing its partitions loses them after this long; the others take them.",
    )
    namespace: str = Field(
        default="locus", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9._-]+$",
        description="Names this installation on shared brokers (the Redis channel `<namespace>:positions`, the MQTT "
                    "client id), so two installations sharing a Redis or Mosquitto never see each other's traffic.",
    )
    mqtt_url: str | None = Field(
        default=None,
        description="mqtt://[user:password@]host:1883 (or mqtts://): also take reports from MQTT and publish fixes "
                    "and zone events there (CONTRACT §8); unset = no MQTT.",
    )
    mqtt_topic_prefix: str = Field(
        default="locus", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9._-]+(/[A-Za-z0-9._-]+)*$",
        description="First level of every MQTT topic (`<prefix>/<site_id>/uwb`, ...): `locus` as CONTRACT §8 says; "
                    "another lets installations share a broker.",
    )
    mqtt_positions_qos: int = Field(
        default=0, ge=0, le=1, description="QoS of published fixes (zone events and errors go with QoS 1).",
    )
    method: str = Field(default="auto", description="Estimation method (see Methods).")
    nlos_model_path: str | None = Field(
        default=None,
        description="A retrained NLOS model (`locus model train-nlos --out FILE`) for `diagnostics`; unset = the shipped one.",
    )
    selection_tau: float | None = Field(
        default=None, ge=0.0, le=1.0,
        description="Seed 001's threshold: `selection` takes WiFi when its predicted point's CV accuracy exceeds it; "
                    "unset = chosen per site, the tau that minimises the selection's mean error on the survey "
                    "(0.8 where the survey has no located UWB reports).",
    )
    auto_register_tags: bool = Field(default=True, description="Register an unknown tag on the site its first report names.")
    default_tag_height_m: float = Field(default=1.0, ge=0.0, le=10.0, description="Height of tags that do not give theirs.")
    default_tag_height_sigma_m: float = Field(
        default=0.3, ge=0.0, le=10.0,
        description="1-sigma of LOCUS_DEFAULT_TAG_HEIGHT_M for a tag that gives no height (in its report or the "
                    "deployment): UWB fixes are solved in 3D where the anchors observe z better than this, and a 2D "
                    "fix's accuracy_m carries the height's error; a tag's recent 3D heights stand in for it while "
                    "they are better.")
    tag_height_sigma_m: float = Field(
        default=0.0, ge=0.0, le=10.0,
        description="1-sigma of a given tag height (a report's height_m, or the tag's height_m in the deployment); "
                    "0: the height is known and fixes are 2D at it.")
    range_sigma_m: float = Field(default=0.05, gt=0.0, description="LOS ranging 1-sigma used for covariances "
                                 "(with LOCUS_RANGE_SIGMA_ESTIMATE, only until a site's own estimate is in).")
    range_sigma_estimate: bool = Field(
        default=True, description="Estimate each site floor's ranging sigma from the residuals of its redundant fixes "
                                  "(and its located survey) and use it in the NLOS residual screen and the covariances; "
                                  "false = LOCUS_RANGE_SIGMA_M everywhere.")
    nlos_power_threshold_db: float = Field(
        default=4.0, description="rx_power_dbm - fp_power_dbm above this marks a range NLOS (83% right on the DW1000 "
                                 "flat it was chosen on; 51-97% on simulated sites with other radios: see "
                                 "LOCUS_NLOS_CLASSIFIER=adaptive)."
    )
    nlos_classifier: str = Field(
        default="rule",
        description="rule (the power difference), diagnostics (the logistic model trained on real labelled ranges)"
                    ", window_svm (seed 001's per-anchor SVMs on windows of samples_m, trained from the site's "
                    "survey), adaptive (the power difference with each floor's own threshold, fitted without "
                    "labels on the ranges it has seen; LOCUS_NLOS_POWER_THRESHOLD_DB until then) or "
                    "diagnostics_site (a logistic model on the diagnostics normalised by each floor's own "
                    "ranges; the rule until its first 64 reports).",
    )
    nlos_weight: float = Field(default=0.1, gt=0.0, le=1.0, description="Weight of NLOS ranges when fewer than 3 are LOS.")
    max_distance_m: float = Field(default=300.0, gt=0.0, description="Distances above this are refused as absurd.")
    max_reports_per_request: int = Field(default=10_000, ge=1, description="Larger arrays get a 413.")
    wifi_neighbors: int | None = Field(
        default=None, ge=1,
        description="k of the WiFi weighted kNN; unset = chosen per site by cross-validation on its survey "
                    "(3 below 60 survey scans). A value fixes k; cross-validation still chooses the metric.",
    )
    tag_idle_s: float = Field(
        default=600.0, gt=0.0,
        description="A tag silent for this long (in report time, so `locus eval` and the server agree) loses "
                    "its per-tag state: track, zone, WiFi memory, range windows.",
    )
    wifi_fallback_after_s: float = Field(
        default=2.0, ge=0.0, description="A WiFi scan yields a fix when the tag had no UWB fix for this long."
    )
    locate_batch_max: int = Field(default=2048, ge=1, description="Most reports solved in one batch.")
    stream_queue_frames: int = Field(
        default=256, ge=1, description="Zone events buffered per websocket client; past it the oldest is dropped."
    )
    stream_max_pending_fixes: int = Field(
        default=5000, ge=1, description="Fixes waiting for a slow websocket client before they coalesce to the newest per tag."
    )
    stream_max_fixes_per_frame: int = Field(default=500, ge=1, description="Most fixes in one websocket frame.")
    stream_compression: bool = Field(
        default=False,
        description="Compress websocket frames (permessage-deflate, when the client offers it): about 5x less "
                    "traffic, but every frame is compressed once per client, which with many clients costs more "
                    "CPU than locating; for clients on slow links.",
    )
    zone_margin_m: float = Field(
        default=0.3, ge=0.0, le=50.0,
        description="Zone events: a tag leaves a zone only once it is this far past the zone's edge (hysteresis), "
                    "so a tag standing in a doorway does not flip between rooms; per site in its settings.",
    )
    zone_dwell_s: float = Field(
        default=1.0, ge=0.0, le=3600.0,
        description="Zone events: a change of zone counts once the tag has stayed for this long (report time); "
                    "per site in its settings.",
    )
    faul_online_updates: bool = Field(
        default=False,
        description="FAUL online updates (seed 000 §4.3): a located distance vector holding all three LOS-set "
                    "distances of its zone joins the zone's distance database; per site in its settings.",
    )
    faul_online_max_per_zone: int = Field(
        default=2000, ge=1, le=1_000_000,
        description="Online fingerprints kept per zone; past it a new one replaces one from the most crowded part "
                    "of the zone, so coverage stays even; per site in its settings.",
    )
    occupancy_stale_s: float = Field(
        default=60.0, gt=0.0, description="Zone occupancy counts tags with a fix in the last this many seconds.",
    )
    site_cache_recheck_s: float = Field(
        default=1.0, ge=0.0, description="How often a worker re-reads a site's version to notice others' edits."
    )
    log_level: str = Field(default="info", description="uvicorn and Locus log level.")
    metrics_public: bool = Field(
        default=False, description="Serve GET /metrics without a key (for a Prometheus on a trusted network); "
                                   "otherwise it needs a read key.",
    )

    # Who may do what (CONTRACT §7) --------------------------------------------------------
    auth: Literal["on", "off"] = Field(
        default="on",
        description="on: every request needs an API key (`locus auth create-key`); off: everything is open "
                    "(said loudly at start; `locus demo` runs so).",
    )
    allowed_origins: str | None = Field(
        default=None,
        description="Comma-separated browser origins allowed to open the websocket and call the API "
                    "(`https://ops.example.com`); unset = the server's own origin only; `*` = any.",
    )
    key_cache_s: float = Field(
        default=10.0, ge=0.0, description="How long a worker trusts a key it has looked up; a revoked key stops "
                                          "working in other workers within this time (at once in the one that revoked it).",
    )

    # Limits (413 past them) ---------------------------------------------------------------
    max_body_bytes: int = Field(
        default=8 * 1024 * 1024, ge=1024,
        description="Largest JSON body (measurements, deployment documents, items), refused before it is read.",
    )
    max_upload_bytes: int = Field(
        default=64 * 1024 * 1024, ge=1024, description="Largest survey upload (fingerprint lines, JSON or JSON Lines).",
    )
    max_floorplan_bytes: int = Field(default=20 * 1024 * 1024, ge=1024, description="Largest floorplan image file.")
    max_floorplan_pixels: int = Field(
        default=64_000_000, ge=1, description="Largest floorplan image, width x height once decoded.",
    )
    max_aps_per_scan: int = Field(default=1000, ge=1, description="Most APs one WiFi scan may name (known or not).")
    max_new_tags_per_request: int = Field(
        default=200, ge=1, description="Most tags one ingestion request may register.",
    )
    max_walls: int = Field(default=5000, ge=0, description="Most walls in one deployment (all floors).")
    max_zones: int = Field(default=1000, ge=0, description="Most zones in one deployment.")
    max_items_per_collection: int = Field(
        default=10_000, ge=1, description="Most floors, anchors, WiFi APs, reference points or tags in one deployment.",
    )

    # Failures answered, not hidden (CONTRACT §9) -------------------------------------------
    db_connect_timeout_s: float = Field(default=3.0, gt=0.0, description="Give up connecting to the database after this long.")
    db_statement_timeout_s: float = Field(
        default=10.0, gt=0.0,
        description="Longest a request's database work may take; past it the request gets a 503 (the server also "
                    "cuts the connection, so a frozen database cannot hold a thread).",
    )
    db_retry_after_s: int = Field(default=5, ge=1, description="Retry-After of a 503 while the database is unreachable.")
    ready_max_lag_s: float = Field(
        default=30.0, gt=0.0, description="/api/v1/ready answers 503 when the locator is further behind than this.",
    )
    retention_measurements_days: float = Field(
        default=30.0, ge=0.0,
        description="Raw UWB reports and WiFi scans stored longer ago than this are deleted (once located); 0 = kept "
                    "for ever.",
    )
    retention_positions_days: float = Field(
        default=90.0, ge=0.0, description="Fixes stored longer ago than this are deleted (each tag's latest fix stays); "
                                          "0 = kept for ever.",
    )
    retention_interval_s: float = Field(
        default=600.0, gt=0.0, description="How often the retention job runs (it deletes in small batches).",
    )
    recovery_sweep_s: float = Field(
        default=60.0, gt=0.0,
        description="How often stored reports that never got located (a crash, an outage) are looked for and located.",
    )


    def origins(self) -> tuple[str, ...] | None:
        """The allowed browser origins; None = the server's own origin only."""
        if not self.allowed_origins:
            return None
        return tuple(o.strip().rstrip("/") for o in self.allowed_origins.split(",") if o.strip())
    @field_validator("method")
    @classmethod
    def _known_method(cls, value: str) -> str:
        if value not in METHODS:
            raise ValueError(f"expected one of {sorted(METHODS)}, got {value!r}")
        return value

    @field_validator("nlos_classifier")
    @classmethod
    def _known_classifier(cls, value: str) -> str:
        if value not in NLOS_CLASSIFIERS:
            raise ValueError(f"expected one of {list(NLOS_CLASSIFIERS)}, got {value!r}")
        return value


@lru_cache
def get_settings() -> Settings:
    return Settings()
