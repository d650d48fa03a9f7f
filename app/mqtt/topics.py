"""The topics of CONTRACT §8, built and read in one place."""

from __future__ import annotations

KINDS = ("uwb", "wifi")


def subscriptions(prefix: str) -> list[str]:
    return [f"{prefix}/+/{kind}" for kind in KINDS]


def parse_ingest(prefix: str, topic: str) -> tuple[str, str] | None:
    """(site_id, kind) of an ingestion topic, or None for anything else."""
    head = prefix + "/"
    if not topic.startswith(head):
        return None
    parts = topic[len(head):].split("/")
    if len(parts) != 2 or parts[1] not in KINDS or not parts[0]:
        return None
    return parts[0], parts[1]


def errors(prefix: str, site_id: str) -> str:
    return f"{prefix}/{site_id}/errors"


def position(prefix: str, site_id: str, tag_id: str) -> str:
    return f"{prefix}/{site_id}/positions/{tag_id}"


def zone_events(prefix: str, site_id: str, zone_id: str) -> str:
    return f"{prefix}/{site_id}/zones/{zone_id}/events"
