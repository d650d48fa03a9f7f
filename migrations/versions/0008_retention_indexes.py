"""Indexes for retention: rows are deleted by when they were stored.

Revision ID: 0008
Revises: 0007
"""
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None

INDEXES = [("ix_uwb_measurements_received", "uwb_measurements", "received_at"),
           ("ix_wifi_scans_received", "wifi_scans", "received_at"),
           ("ix_positions_computed", "positions", "computed_at")]


def upgrade() -> None:
    for name, table, column in INDEXES:
        op.create_index(name, table, [column])


def downgrade() -> None:
    for name, table, _ in INDEXES:
        op.drop_index(name, table_name=table)
