"""Zone events with hysteresis and a minimum dwell (per site), and the zone each tag occupies.

Revision ID: 0009
Revises: 0008
"""
import sqlalchemy as sa
from alembic import op

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("site_settings") as batch:
        batch.add_column(sa.Column("zone_margin_m", sa.Float(), nullable=True))
        batch.add_column(sa.Column("zone_dwell_s", sa.Float(), nullable=True))
    with op.batch_alter_table("latest_positions") as batch:
        batch.add_column(sa.Column("occupied_zone_id", sa.String(64), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("latest_positions") as batch:
        batch.drop_column("occupied_zone_id")
    with op.batch_alter_table("site_settings") as batch:
        batch.drop_column("zone_dwell_s")
        batch.drop_column("zone_margin_m")
