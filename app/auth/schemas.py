"""Keys over REST: what an admin sends to create one and what a listing shows."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from app.deployment.schemas import EntityId

Scope = Literal["ingest", "read", "admin"]
#: Higher scopes include lower ones (CONTRACT §7).
SCOPES: tuple[str, ...] = ("ingest", "read", "admin")


class KeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    name: EntityId = Field(description="A name to manage the key by (unique, kept after revocation).")
    scope: Scope = Field(description="ingest: post measurements; read: also read REST, CSV, the websocket; "
                                     "admin: everything.")
    site_id: EntityId | None = Field(default=None, description="The one site the key works on; null = every site.")


class KeyOut(BaseModel):
    name: str
    scope: Scope
    site_id: str | None
    prefix: str = Field(description="The secret's first characters, to tell keys apart.")
    created_at: datetime
    last_used_at: datetime | None
    revoked_at: datetime | None


class KeyCreated(KeyOut):
    secret: str = Field(description="The key itself: shown this once, only its hash is stored.")


class WhoAmI(BaseModel):
    name: str | None = Field(description="The key's name; null when LOCUS_AUTH=off.")
    scope: Scope
    site_id: str | None = Field(description="The one site the key works on; null = every site.")
    auth: Literal["on", "off"] = Field(description="off: LOCUS_AUTH=off, everyone may do everything.")
