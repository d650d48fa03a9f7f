"""API keys; reports remember whether they were located; 64-bit ids and sequence numbers.

Revision ID: 0006
"""

import sqlalchemy as sa
from alembic import op

from app.storage.types import UTCDateTime

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

UNLOCATED = sa.text("located_at IS NULL")


def upgrade() -> None:
    op.create_table(
        "api_keys",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column("name", sa.String(64), nullable=False),
        sa.Column("scope", sa.String(16), nullable=False),
        sa.Column("site_id", sa.String(64), nullable=True),
        sa.Column("secret_sha256", sa.String(64), nullable=False),
        sa.Column("prefix", sa.String(16), nullable=False),
        sa.Column("created_at", UTCDateTime(), nullable=False),
        sa.Column("last_used_at", UTCDateTime(), nullable=True),
        sa.Column("revoked_at", UTCDateTime(), nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_api_keys"),
        sa.UniqueConstraint("name", name="uq_api_keys_name"),
        sa.UniqueConstraint("secret_sha256", name="uq_api_keys_secret_sha256"),
    )
    for table in ("uwb_measurements", "wifi_scans"):
        op.add_column(table, sa.Column("located_at", UTCDateTime(), nullable=True))
        # What was stored before this release was located then (or lost long ago): it is not
        # located again at the first start.
        op.execute(f"UPDATE {table} SET located_at = received_at")
        op.create_index(f"ix_{table}_unlocated", table, ["id"], postgresql_where=UNLOCATED, sqlite_where=UNLOCATED)
    op.add_column("positions", sa.Column("report_kind", sa.String(8), nullable=True))
    op.add_column("positions", sa.Column("report_id", sa.BigInteger(), nullable=True))
    if op.get_bind().dialect.name == "postgresql":
        # SQLite's INTEGER is 64-bit already.
        for table, column in (("uwb_measurements", "id"), ("uwb_measurements", "seq"), ("wifi_scans", "id"),
                              ("positions", "id")):
            op.alter_column(table, column, type_=sa.BigInteger(), existing_type=sa.Integer())
        for table in ("uwb_measurements", "wifi_scans", "positions"):
            op.execute(f"ALTER SEQUENCE IF EXISTS {table}_id_seq AS bigint")


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        for table, column in (("uwb_measurements", "id"), ("uwb_measurements", "seq"), ("wifi_scans", "id"),
                              ("positions", "id")):
            op.alter_column(table, column, type_=sa.Integer(), existing_type=sa.BigInteger())
    op.drop_column("positions", "report_id")
    op.drop_column("positions", "report_kind")
    for table in ("uwb_measurements", "wifi_scans"):
        op.drop_index(f"ix_{table}_unlocated", table_name=table)
        op.drop_column(table, "located_at")
    op.drop_table("api_keys")
