"""The database schema: the deployment, the survey, raw measurements and positions.

Deployment entities are keyed by ``(site_id, id)`` so two sites may reuse anchor names;
tags are global because ``GET /api/v1/tags/{tag_id}/position`` names no site. Measurements
and positions refer to deployment entities by id only (no foreign keys), so editing a
deployment never rewrites history.
"""

from __future__ import annotations

from datetime import datetime, timezone

from sqlalchemy import (
    JSON,
    BigInteger,
    Float,
    ForeignKey,
    ForeignKeyConstraint,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

from app.storage.types import UTCDateTime

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


# 64-bit keys and counters on PostgreSQL (a busy site passes 2^31 fixes within months; gateway
# sequence numbers are 64-bit); SQLite's INTEGER is 64-bit already and must stay INTEGER for
# its row ids to autoincrement.
BigId = BigInteger().with_variant(Integer(), "sqlite")


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {datetime: UTCDateTime, dict: JSON, list: JSON}


class Site(Base):
    __tablename__ = "sites"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    # Bumped on every change to the deployment or survey so that caches in every worker
    # notice, with one cheap primary-key read per request.
    version: Mapped[int] = mapped_column(Integer, default=1)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)


def _site_fk() -> ForeignKey:
    return ForeignKey("sites.id", ondelete="CASCADE")


class SiteSettings(Base):
    """Per-site choices that the deployment file does not carry (its fields are fixed)."""

    __tablename__ = "site_settings"

    site_id: Mapped[str] = mapped_column(String(64), _site_fk(), primary_key=True)
    method: Mapped[str | None] = mapped_column(String(32))
    nlos_classifier: Mapped[str | None] = mapped_column(String(32))
    # Zone events: how far past a zone's edge a tag must be to leave it, and how long a change
    # must last to count (None: LOCUS_ZONE_MARGIN_M / LOCUS_ZONE_DWELL_S).
    zone_margin_m: Mapped[float | None] = mapped_column(Float)
    zone_dwell_s: Mapped[float | None] = mapped_column(Float)
    # FAUL online updates (seed 000 §4.3; None: LOCUS_FAUL_ONLINE_UPDATES / _MAX_PER_ZONE).
    faul_online_updates: Mapped[bool | None] = mapped_column()
    faul_online_max_per_zone: Mapped[int | None] = mapped_column(Integer)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)


class Floor(Base):
    __tablename__ = "floors"

    site_id: Mapped[str] = mapped_column(String(64), _site_fk(), primary_key=True)
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    level: Mapped[int] = mapped_column(Integer, default=0)
    building: Mapped[str | None] = mapped_column(String(64))
    name: Mapped[str | None] = mapped_column(String(200))
    floorplan_image: Mapped[str | None] = mapped_column(String(300))
    width_m: Mapped[float | None] = mapped_column(Float)
    height_m: Mapped[float | None] = mapped_column(Float)
    walls: Mapped[list | None] = mapped_column(JSON)


class FloorplanImage(Base):
    __tablename__ = "floorplan_images"
    __table_args__ = (
        ForeignKeyConstraint(
            ["site_id", "floor_id"], ["floors.site_id", "floors.id"], ondelete="CASCADE"
        ),
    )

    site_id: Mapped[str] = mapped_column(String(64), primary_key=True)
    floor_id: Mapped[str] = mapped_column(String(64), primary_key=True)
    content_type: Mapped[str] = mapped_column(String(100))
    data: Mapped[bytes] = mapped_column(LargeBinary)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)


class Anchor(Base):
    __tablename__ = "anchors"
    __table_args__ = (UniqueConstraint("site_id", "index"),)

    site_id: Mapped[str] = mapped_column(String(64), _site_fk(), primary_key=True)
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    index: Mapped[int] = mapped_column(Integer)
    floor_id: Mapped[str] = mapped_column(String(64))
    x_m: Mapped[float] = mapped_column(Float)
    y_m: Mapped[float] = mapped_column(Float)
    z_m: Mapped[float] = mapped_column(Float)
    role: Mapped[str] = mapped_column(String(16), default="primary")


class WifiAp(Base):
    __tablename__ = "wifi_aps"

    site_id: Mapped[str] = mapped_column(String(64), _site_fk(), primary_key=True)
    bssid: Mapped[str] = mapped_column(String(64), primary_key=True)
    floor_id: Mapped[str | None] = mapped_column(String(64))
    x_m: Mapped[float | None] = mapped_column(Float)
    y_m: Mapped[float | None] = mapped_column(Float)
    z_m: Mapped[float | None] = mapped_column(Float)


class Zone(Base):
    __tablename__ = "zones"

    site_id: Mapped[str] = mapped_column(String(64), _site_fk(), primary_key=True)
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    floor_id: Mapped[str] = mapped_column(String(64))
    name: Mapped[str | None] = mapped_column(String(200))
    polygon: Mapped[list] = mapped_column(JSON)
    los_set: Mapped[list | None] = mapped_column(JSON)


class ReferencePoint(Base):
    __tablename__ = "reference_points"

    site_id: Mapped[str] = mapped_column(String(64), _site_fk(), primary_key=True)
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    floor_id: Mapped[str] = mapped_column(String(64))
    x_m: Mapped[float] = mapped_column(Float)
    y_m: Mapped[float] = mapped_column(Float)


class Tag(Base):
    __tablename__ = "tags"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    site_id: Mapped[str] = mapped_column(String(64), _site_fk(), index=True)
    name: Mapped[str | None] = mapped_column(String(200))
    height_m: Mapped[float | None] = mapped_column(Float)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class WifiFingerprint(Base):
    """A scan taken at a known position during a survey (seed 001/002 radio map)."""

    __tablename__ = "wifi_fingerprints"
    __table_args__ = (Index("ix_wifi_fingerprints_site", "site_id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[str] = mapped_column(String(64), _site_fk())
    floor_id: Mapped[str] = mapped_column(String(64))
    x_m: Mapped[float] = mapped_column(Float)
    y_m: Mapped[float] = mapped_column(Float)
    rp_id: Mapped[str | None] = mapped_column(String(64))
    rss: Mapped[dict] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class UwbFingerprint(Base):
    """A FAUL survey distance vector labelled with its zone (seed 000 §3.2)."""

    __tablename__ = "uwb_fingerprints"
    __table_args__ = (Index("ix_uwb_fingerprints_site_zone", "site_id", "zone_id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[str] = mapped_column(String(64), _site_fk())
    zone_id: Mapped[str] = mapped_column(String(64))
    distances_m: Mapped[list] = mapped_column(JSON)
    # Optional: where the survey point was, when known. FAUL needs no coordinates; the
    # labelled-fingerprint baselines (seed 000's C-kNN, seed 003's FPE) do.
    x_m: Mapped[float | None] = mapped_column(Float)
    y_m: Mapped[float | None] = mapped_column(Float)
    # The report's ranges as given (with samples and powers) when it came in that form.
    ranges: Mapped[list | None] = mapped_column(JSON)
    # "survey" (uploaded or collected in a session) or "online" (seed 000 §4.3: a located
    # vector with its zone's whole LOS-set; bounded per zone, replaceable).
    source: Mapped[str] = mapped_column(String(8), default="survey", server_default="survey")
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


def _unlocated_index(table: str) -> Index:
    """Reports still waiting for the locator: a small partial index, so the recovery sweep
    never scans the history."""
    where = text("located_at IS NULL")
    return Index(f"ix_{table}_unlocated", "id", postgresql_where=where, sqlite_where=where)


class SurveySession(Base):
    """A survey being collected from one tag's live reports (issue 12): a zone for FAUL (seed
    000 §3.4: every distance vector is a zone fingerprint), a WiFi reference point, or a
    labelled UWB point for the fingerprint baselines."""

    __tablename__ = "survey_sessions"
    __table_args__ = (
        # One open (active or paused) session per tag.
        Index("ix_survey_sessions_open_tag", "site_id", "tag_id", unique=True,
              postgresql_where=text("state <> 'stopped'"), sqlite_where=text("state <> 'stopped'")),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[str] = mapped_column(String(64), _site_fk())
    kind: Mapped[str] = mapped_column(String(16))  # zone | wifi | uwb_labelled
    tag_id: Mapped[str] = mapped_column(String(64))
    zone_id: Mapped[str | None] = mapped_column(String(64))
    floor_id: Mapped[str | None] = mapped_column(String(64))
    x_m: Mapped[float | None] = mapped_column(Float)
    y_m: Mapped[float | None] = mapped_column(Float)
    rp_id: Mapped[str | None] = mapped_column(String(64))
    # Secondary placeholders whose auxiliary anchors stand while a zone is surveyed.
    auxiliary_anchors: Mapped[list | None] = mapped_column(JSON)
    target_count: Mapped[int | None] = mapped_column(Integer)
    duration_s: Mapped[float | None] = mapped_column(Float)
    state: Mapped[str] = mapped_column(String(16), default="active")  # active | paused | stopped
    count: Mapped[int] = mapped_column(Integer, default=0)
    # Active time before the current stretch, and when the current stretch began (None: paused).
    active_s: Mapped[float] = mapped_column(Float, default=0.0)
    resumed_at: Mapped[datetime | None] = mapped_column()
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    stopped_at: Mapped[datetime | None] = mapped_column()
    stop_reason: Mapped[str | None] = mapped_column(String(32))


class ModelVersion(Base):
    """One fit of a site's survey models (issue 12): what it was fitted on, its cross-validated
    figures and the fitted models themselves (a zlib-compressed pickle, kept for the newest
    versions so that an earlier one can be restored). ``live_for_version`` is the site version
    this fit serves; at most one row per site has it set, and moving it is the atomic switch."""

    __tablename__ = "model_versions"
    __table_args__ = (
        UniqueConstraint("site_id", "number"),
        Index("ix_model_versions_live", "site_id", unique=True, postgresql_where=text("live_for_version IS NOT NULL"),
              sqlite_where=text("live_for_version IS NOT NULL")),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[str] = mapped_column(String(64), _site_fk())
    number: Mapped[int] = mapped_column(Integer)
    site_version: Mapped[int] = mapped_column(Integer)
    live_for_version: Mapped[int | None] = mapped_column(Integer)
    geometry: Mapped[str] = mapped_column(String(64))  # a digest of the anchor layout it was fitted for
    methods: Mapped[list] = mapped_column()
    survey_lines: Mapped[dict] = mapped_column()
    figures: Mapped[dict] = mapped_column()
    fitted_at: Mapped[datetime] = mapped_column()
    restored_at: Mapped[datetime | None] = mapped_column()
    models: Mapped[bytes | None] = mapped_column(LargeBinary)
    models_bytes: Mapped[int] = mapped_column(Integer, default=0)


class UwbMeasurement(Base):
    """One UWB report as received: its ranges with diagnostics, or a FAUL distance vector."""

    __tablename__ = "uwb_measurements"
    __table_args__ = (
        UniqueConstraint("gateway_id", "seq"),
        Index("ix_uwb_measurements_tag_time", "tag_id", "timestamp"),
        Index("ix_uwb_measurements_received", "received_at"),
        _unlocated_index("uwb_measurements"),
    )

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    site_id: Mapped[str] = mapped_column(String(64), _site_fk())
    tag_id: Mapped[str] = mapped_column(String(64))
    timestamp: Mapped[datetime]
    received_at: Mapped[datetime] = mapped_column(default=utcnow)
    gateway_id: Mapped[str | None] = mapped_column(String(64))
    seq: Mapped[int | None] = mapped_column(BigId)
    ranges: Mapped[list | None] = mapped_column(JSON)
    distances_m: Mapped[list | None] = mapped_column(JSON)
    # The tag's own height above its floor, when the report gave it (CONTRACT §3).
    height_m: Mapped[float | None] = mapped_column(Float)
    # Set in the transaction that stores the report's fix (or finds it gives none): a report
    # acknowledged but never located (a crash, an outage) is one with located_at NULL.
    located_at: Mapped[datetime | None] = mapped_column()


class WifiScan(Base):
    __tablename__ = "wifi_scans"
    __table_args__ = (Index("ix_wifi_scans_tag_time", "tag_id", "timestamp"), Index("ix_wifi_scans_received", "received_at"),
                      _unlocated_index("wifi_scans"))

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    site_id: Mapped[str] = mapped_column(String(64), _site_fk())
    tag_id: Mapped[str] = mapped_column(String(64))
    timestamp: Mapped[datetime]
    received_at: Mapped[datetime] = mapped_column(default=utcnow)
    rss: Mapped[dict] = mapped_column(JSON)
    located_at: Mapped[datetime | None] = mapped_column()


class Position(Base):
    __tablename__ = "positions"
    __table_args__ = (
        Index("ix_positions_tag_time", "tag_id", "timestamp", "id"),
        Index("ix_positions_site_time", "site_id", "timestamp", "id"),
        Index("ix_positions_computed", "computed_at"),
    )

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    site_id: Mapped[str] = mapped_column(String(64), _site_fk())
    tag_id: Mapped[str] = mapped_column(String(64))
    # The report this fix was computed from ("uwb": uwb_measurements.id, "wifi": wifi_scans.id).
    report_kind: Mapped[str | None] = mapped_column(String(8))
    report_id: Mapped[int | None] = mapped_column(BigInteger)
    floor_id: Mapped[str | None] = mapped_column(String(64))
    x_m: Mapped[float] = mapped_column(Float)
    y_m: Mapped[float] = mapped_column(Float)
    z_m: Mapped[float] = mapped_column(Float)
    accuracy_m: Mapped[float | None] = mapped_column(Float)
    method: Mapped[str] = mapped_column(String(32))
    anchors_used: Mapped[list] = mapped_column(JSON)
    nlos_anchors: Mapped[list] = mapped_column(JSON)
    zone_id: Mapped[str | None] = mapped_column(String(64))
    timestamp: Mapped[datetime]
    computed_at: Mapped[datetime]
    quality: Mapped[dict | None] = mapped_column(JSON)


class LatestPosition(Base):
    """The newest fix of each tag, kept beside the history so "where is it now" is one read."""

    __tablename__ = "latest_positions"
    __table_args__ = (Index("ix_latest_positions_site", "site_id"),)

    tag_id: Mapped[str] = mapped_column(String(64), primary_key=True)
    site_id: Mapped[str] = mapped_column(String(64), _site_fk())
    timestamp: Mapped[datetime]
    fix: Mapped[dict] = mapped_column(JSON)
    # The zone the tag is in as the zone events tell it (debounced), for occupancy.
    occupied_zone_id: Mapped[str | None] = mapped_column(String(64))


class ApiKey(Base):
    """A key for the API (CONTRACT §7). Only the SHA-256 of the secret is kept: the secret is
    32 random bytes, so a fast hash is as strong as a slow one and costs nothing per request."""

    __tablename__ = "api_keys"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    scope: Mapped[str] = mapped_column(String(16))
    # None: every site; else the one site the key works on (no foreign key: a key may be made
    # before its site, and outlives a deleted one harmlessly).
    site_id: Mapped[str | None] = mapped_column(String(64))
    secret_sha256: Mapped[str] = mapped_column(String(64), unique=True)
    # The secret's first characters, to tell keys apart in listings.
    prefix: Mapped[str] = mapped_column(String(16))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    last_used_at: Mapped[datetime | None] = mapped_column()
    revoked_at: Mapped[datetime | None] = mapped_column()


class AnchorRange(Base):
    """One anchor-to-anchor range sample (CONTRACT §10), the input of anchor self-calibration."""

    __tablename__ = "anchor_ranges"
    __table_args__ = (Index("ix_anchor_ranges_site_time", "site_id", "timestamp"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    site_id: Mapped[str] = mapped_column(String(64), _site_fk())
    from_anchor: Mapped[str] = mapped_column(String(64))
    to_anchor: Mapped[str] = mapped_column(String(64))
    distance_m: Mapped[float] = mapped_column(Float)
    rx_power_dbm: Mapped[float | None] = mapped_column(Float)
    fp_power_dbm: Mapped[float | None] = mapped_column(Float)
    timestamp: Mapped[datetime]
    received_at: Mapped[datetime] = mapped_column(default=utcnow)
