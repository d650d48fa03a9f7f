"""A UWB report's own tag height (CONTRACT §3 v2: height_m, e.g. a drone's altimeter).

Revision ID: 0013
Revises: 0012
"""
import sqlalchemy as sa
from alembic import op

revision = "0013"
down_revision = "0012"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("uwb_measurements") as batch:
        batch.add_column(sa.Column("height_m", sa.Float(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("uwb_measurements") as batch:
        batch.drop_column("height_m")
