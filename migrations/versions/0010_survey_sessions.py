"""Survey sessions: fingerprints collected from a tag's live reports.

Revision ID: 0010
Revises: 0009
"""
import sqlalchemy as sa
from alembic import op

from app.storage.types import UTCDateTime

revision = "0010"
down_revision = "0009"
branch_labels = None
depends_on = None

OPEN = sa.text("state <> 'stopped'")


def upgrade() -> None:
    op.create_table(
        "survey_sessions",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column("site_id", sa.String(64), sa.ForeignKey("sites.id", ondelete="CASCADE",
                                                          name="fk_survey_sessions_site_id_sites"), nullable=False),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("tag_id", sa.String(64), nullable=False),
        sa.Column("zone_id", sa.String(64), nullable=True),
        sa.Column("floor_id", sa.String(64), nullable=True),
        sa.Column("x_m", sa.Float(), nullable=True),
        sa.Column("y_m", sa.Float(), nullable=True),
        sa.Column("rp_id", sa.String(64), nullable=True),
        sa.Column("auxiliary_anchors", sa.JSON(), nullable=True),
        sa.Column("target_count", sa.Integer(), nullable=True),
        sa.Column("duration_s", sa.Float(), nullable=True),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("count", sa.Integer(), nullable=False),
        sa.Column("active_s", sa.Float(), nullable=False),
        sa.Column("resumed_at", UTCDateTime(), nullable=True),
        sa.Column("created_at", UTCDateTime(), nullable=False),
        sa.Column("stopped_at", UTCDateTime(), nullable=True),
        sa.Column("stop_reason", sa.String(32), nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_survey_sessions"),
    )
    op.create_index("ix_survey_sessions_open_tag", "survey_sessions", ["site_id", "tag_id"], unique=True,
                    postgresql_where=OPEN, sqlite_where=OPEN)


def downgrade() -> None:
    op.drop_index("ix_survey_sessions_open_tag", table_name="survey_sessions")
    op.drop_table("survey_sessions")
