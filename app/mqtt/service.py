"""One MQTT message in: the same validation, storage and deduplication as over HTTP.

The topic names the site (``<prefix>/<site_id>/uwb``): a report without ``site_id`` is for it,
one naming another site is refused. Broker credentials and ACLs decide who may publish to a
site's topics (CONTRACT §8), so the topic's site is trusted as a site-bound ingest key would be.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from app.auth.service import Principal
from app.errors import LocusError
from app.ingestion import service as ingestion
from app.ingestion.schemas import UwbReportIn, WifiScanIn
from app.locating.reports import Report

MODELS = {"uwb": UwbReportIn, "wifi": WifiScanIn}


@dataclass
class Outcome:
    """What became of a message: the reports stored (for the locator), or why it was refused
    (the document to publish on the site's errors topic)."""

    reports: list[Report]
    refusal: dict | None = None
    duplicates: int = 0
    status: int = 202  # the HTTP status the same payload would have got


def _identity(payload: bytes) -> tuple[str | None, int | None]:
    """The first report's gateway_id and seq, when the payload says them, for the error document."""
    try:
        data = json.loads(payload)
    except (ValueError, RecursionError):
        return None, None
    first = data[0] if isinstance(data, list) and data else data
    if not isinstance(first, dict):
        return None, None
    gateway, seq = first.get("gateway_id"), first.get("seq")
    return (gateway if isinstance(gateway, str) else None,
            seq if isinstance(seq, int) and not isinstance(seq, bool) else None)


def handle_message(services, topic: str, site_id: str, kind: str, payload: bytes) -> Outcome:
    """Validate and store one message's reports (all or none). Raises ``DatabaseUnavailable``
    when the database cannot take them: the message is then not acknowledged, and comes again."""
    settings = services.settings
    model = MODELS[kind]
    ingest = services.ingestion.uwb if kind == "uwb" else services.ingestion.wifi
    try:
        if len(payload) > settings.max_body_bytes:
            raise LocusError(f"payload of {len(payload)} bytes exceeds LOCUS_MAX_BODY_BYTES={settings.max_body_bytes}",
                             status=413, field="body")
        items, many = ingestion.parse_reports(payload, model, max_reports=settings.max_reports_per_request)
        for item in items:
            if item.site_id is None:
                item.site_id = site_id
        principal = Principal(name=topic, scope="ingest", site_id=site_id, kind="topic")
        result = ingest(items, many=many, principal=principal)
    except LocusError as error:
        if error.status == 503:
            raise
        gateway_id, seq = _identity(payload)
        errors = error.errors or [{"field": error.field, "message": error.message}]
        return Outcome(reports=[], refusal={"topic": topic, "gateway_id": gateway_id, "seq": seq, "errors": errors},
                       status=error.status)
    return Outcome(reports=result.reports, duplicates=result.duplicates)
