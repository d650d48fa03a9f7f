"""anchor-to-anchor ranges for anchor self-calibration (CONTRACT §10)

Revision ID: 0007
Revises: 0006
"""
from alembic import op
import sqlalchemy as sa

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "anchor_ranges",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("site_id", sa.String(length=64), nullable=False),
        sa.Column("from_anchor", sa.String(length=64), nullable=False),
        sa.Column("to_anchor", sa.String(length=64), nullable=False),
        sa.Column("distance_m", sa.Float(), nullable=False),
        sa.Column("rx_power_dbm", sa.Float(), nullable=True),
        sa.Column("fp_power_dbm", sa.Float(), nullable=True),
        sa.Column("timestamp", sa.DateTime(timezone=True), nullable=False),
        sa.Column("received_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(["site_id"], ["sites.id"], name=op.f("fk_anchor_ranges_site_id_sites"),
                                ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_anchor_ranges")),
    )
    op.create_index("ix_anchor_ranges_site_time", "anchor_ranges", ["site_id", "timestamp"], unique=False)


def downgrade() -> None:
    op.drop_index("ix_anchor_ranges_site_time", table_name="anchor_ranges")
    op.drop_table("anchor_ranges")
