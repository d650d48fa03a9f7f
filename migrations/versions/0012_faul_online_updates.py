"""FAUL online updates (seed 000 §4.3): per-site settings, and where each zone fingerprint came from.

Revision ID: 0012
Revises: 0011
"""
import sqlalchemy as sa
from alembic import op

revision = "0012"
down_revision = "0011"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("site_settings") as batch:
        batch.add_column(sa.Column("faul_online_updates", sa.Boolean(), nullable=True))
        batch.add_column(sa.Column("faul_online_max_per_zone", sa.Integer(), nullable=True))
    with op.batch_alter_table("uwb_fingerprints") as batch:
        batch.add_column(sa.Column("source", sa.String(8), nullable=False, server_default="survey"))


def downgrade() -> None:
    with op.batch_alter_table("uwb_fingerprints") as batch:
        batch.drop_column("source")
    with op.batch_alter_table("site_settings") as batch:
        batch.drop_column("faul_online_max_per_zone")
        batch.drop_column("faul_online_updates")
