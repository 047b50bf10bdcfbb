"""Alembic's environment for the store: always run in process, on the connection (and inside the
transaction) that :func:`service.store.schema.upgrade` hands over."""

from __future__ import annotations

from alembic import context

from service.store.schema import metadata

connection = context.config.attributes["connection"]
context.configure(connection=connection, target_metadata=metadata, transactional_ddl=True)
with context.begin_transaction():
    context.run_migrations()
