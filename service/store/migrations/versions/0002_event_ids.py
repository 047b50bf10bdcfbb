"""Events carry an ``id`` on both databases (on SQLite the table is rebuilt with ``id INTEGER
PRIMARY KEY`` set to the old rowid, so every event keeps its cursor), and the old integer schema
version is set to 3 so that a GMAC from before Alembic refuses this database instead of writing
to it.

Revision ID: 0002
Revises: 0001
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

COLUMNS = "rig_id, batch_idx, type, camera, created"


def upgrade() -> None:
    bind = op.get_bind()
    if bind.dialect.name == "sqlite":
        op.create_table(
            "events_new",
            sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
            sa.Column("rig_id", sa.Text, nullable=False),
            sa.Column("batch_idx", sa.Integer, nullable=False),
            sa.Column("type", sa.Text, nullable=False),
            sa.Column("camera", sa.Text, nullable=False),
            sa.Column("created", sa.Float, nullable=False),
        )
        op.execute(f"INSERT INTO events_new (id, {COLUMNS}) SELECT rowid, {COLUMNS} FROM events")
        op.drop_index("events_rig", "events")
        op.drop_table("events")
        op.rename_table("events_new", "events")
        op.create_index("events_rig", "events", ["rig_id"])
        op.execute("PRAGMA user_version = 3")
    else:
        op.execute("CREATE TABLE IF NOT EXISTS gmac_schema (version INTEGER NOT NULL)")
        op.execute("DELETE FROM gmac_schema")
        op.execute("INSERT INTO gmac_schema (version) VALUES (3)")


def downgrade() -> None:
    raise NotImplementedError("GMAC's migrations go forward only")
