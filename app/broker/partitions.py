"""Reports partitioned by tag, and partitions shared out among locator processes.

A tag's partition is a stable hash of its id (the same in every process and every release),
so all of a tag's reports, whichever ingestion process took them, land in one partition, and
one locator at a time holds each partition: the tag is located in order, by one tracker.

Which locator holds which partition is kept in the broker's key-value store as leases that
expire unless renewed: a locator that dies loses its partitions within one lease time, and
the others take them. Each locator aims for its fair share (the partitions over the live
locators, rounded up), taking free partitions while it holds fewer and giving back the
surplus when more locators join.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field
from typing import Protocol


def partition_of(tag_id: str, partitions: int) -> int:
    """The tag's partition: CRC-32 of its id, modulo the partition count (stable, not Python's
    salted ``hash``)."""
    return zlib.crc32(tag_id.encode("utf-8")) % partitions


class LeaseStore(Protocol):
    """Leases with expiry in the broker (NATS JetStream key-value here)."""

    async def create(self, key: str, owner: str) -> int | None:
        """Take ``key`` if nobody holds it; its revision, or None when it is held."""

    async def renew(self, key: str, owner: str, revision: int) -> int | None:
        """Keep ``key`` for another lease time; the new revision, or None when it was lost."""

    async def release(self, key: str) -> None: ...

    async def keys(self, prefix: str) -> list[str]: ...


@dataclass
class Assignment:
    """One locator's view of who holds what; :meth:`rebalance` runs every renewal tick."""

    owner: str
    partitions: int
    held: dict[int, int] = field(default_factory=dict)  # partition -> lease revision
    member_revision: int | None = None

    def fair_share(self, live_members: int) -> int:
        return math.ceil(self.partitions / max(1, live_members))

    async def rebalance(self, leases: LeaseStore) -> tuple[set[int], set[int]]:
        """Renew what is held, give back a surplus, take free partitions up to the fair
        share. Returns (partitions gained, partitions lost)."""
        lost: set[int] = set()
        gained: set[int] = set()
        self.member_revision = await self._renew_member(leases)
        for partition, revision in list(self.held.items()):
            renewed = await leases.renew(f"p{partition}", self.owner, revision)
            if renewed is None:
                del self.held[partition]
                lost.add(partition)
            else:
                self.held[partition] = renewed
        members = len(await leases.keys("member."))
        share = self.fair_share(members)
        while len(self.held) > share:
            partition = max(self.held)
            await leases.release(f"p{partition}")
            del self.held[partition]
            lost.add(partition)
        if len(self.held) < share:
            taken = {int(key[1:]) for key in await leases.keys("p") if key[1:].isdigit()}
            for partition in range(self.partitions):
                if len(self.held) >= share:
                    break
                if partition in taken or partition in self.held:
                    continue
                revision = await leases.create(f"p{partition}", self.owner)
                if revision is not None:
                    self.held[partition] = revision
                    gained.add(partition)
        return gained, lost

    async def _renew_member(self, leases: LeaseStore) -> int | None:
        key = f"member.{self.owner}"
        if self.member_revision is not None:
            revision = await leases.renew(key, self.owner, self.member_revision)
            if revision is not None:
                return revision
        return await leases.create(key, self.owner)

    async def release_all(self, leases: LeaseStore) -> None:
        for partition in list(self.held):
            await leases.release(f"p{partition}")
        self.held.clear()
        await leases.release(f"member.{self.owner}")
