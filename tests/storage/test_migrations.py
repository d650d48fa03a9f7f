"""The migrations build exactly the schema the models describe, on both dialects."""

from __future__ import annotations

from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext

from app.storage.db import Database, migrate_to_head
from app.storage.models import Base


def test_migrations_match_the_models(fresh_database_url):
    db = Database(fresh_database_url)
    try:
        migrate_to_head(db.engine)
        migrate_to_head(db.engine)  # idempotent, as every start runs it
        with db.engine.connect() as connection:
            context = MigrationContext.configure(connection, opts={"compare_type": True,
                                                                   "compare_server_default": False})
            differences = compare_metadata(context, Base.metadata)
    finally:
        db.dispose()
    assert differences == []
