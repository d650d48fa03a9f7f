"""uwb fingerprint ranges (the survey report's ranges with samples, for seed 001's SVMs)

Revision ID: 0004
Revises: 0003
"""
from alembic import op
import sqlalchemy as sa

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("uwb_fingerprints") as batch:
        batch.add_column(sa.Column("ranges", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("uwb_fingerprints") as batch:
        batch.drop_column("ranges")
