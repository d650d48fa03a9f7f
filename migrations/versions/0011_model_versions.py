"""Versioned survey models: every fit of a site's models, the live one marked.

Revision ID: 0011
Revises: 0010
"""
import sqlalchemy as sa
from alembic import op

from app.storage.types import UTCDateTime

revision = "0011"
down_revision = "0010"
branch_labels = None
depends_on = None

LIVE = sa.text("live_for_version IS NOT NULL")


def upgrade() -> None:
    op.create_table(
        "model_versions",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column("site_id", sa.String(64), sa.ForeignKey("sites.id", ondelete="CASCADE",
                                                          name="fk_model_versions_site_id_sites"), nullable=False),
        sa.Column("number", sa.Integer(), nullable=False),
        sa.Column("site_version", sa.Integer(), nullable=False),
        sa.Column("live_for_version", sa.Integer(), nullable=True),
        sa.Column("geometry", sa.String(64), nullable=False),
        sa.Column("methods", sa.JSON(), nullable=False),
        sa.Column("survey_lines", sa.JSON(), nullable=False),
        sa.Column("figures", sa.JSON(), nullable=False),
        sa.Column("fitted_at", UTCDateTime(), nullable=False),
        sa.Column("restored_at", UTCDateTime(), nullable=True),
        sa.Column("models", sa.LargeBinary(), nullable=True),
        sa.Column("models_bytes", sa.Integer(), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_model_versions"),
        sa.UniqueConstraint("site_id", "number", name="uq_model_versions_site_id_number"),
    )
    op.create_index("ix_model_versions_live", "model_versions", ["site_id"], unique=True,
                    postgresql_where=LIVE, sqlite_where=LIVE)


def downgrade() -> None:
    op.drop_index("ix_model_versions_live", table_name="model_versions")
    op.drop_table("model_versions")
