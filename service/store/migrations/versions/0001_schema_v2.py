"""The schema of the last release before Alembic (its integer schema version 2), created in an
empty database or reached from a database of that release at version 0, 1 or 2.

Version 1 had rigs, batches, calibrations and events; version 2 added tenancy (keys, rig owners,
audit), attempts per batch, idempotency digests and payload retention. On SQLite the events table
has no id column here (its rowid was the cursor; revision 0002 names it); on PostgreSQL it had one.

Revision ID: 0001
Revises:
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def _id() -> sa.types.TypeEngine:
    return sa.BigInteger().with_variant(sa.Integer(), "sqlite")


def upgrade() -> None:
    bind = op.get_bind()
    sqlite = bind.dialect.name == "sqlite"
    have = set(sa.inspect(bind).get_table_names())
    if "rigs" not in have:  # version 1
        op.create_table(
            "rigs",
            sa.Column("id", sa.Text, primary_key=True),
            sa.Column("name", sa.Text),
            sa.Column("config", sa.Text, nullable=False),
            sa.Column("created", sa.Float, nullable=False),
        )
        op.create_table(
            "batches",
            sa.Column("id", sa.Text, primary_key=True),
            sa.Column("rig_id", sa.Text, nullable=False),
            sa.Column("idx", sa.Integer, nullable=False),
            sa.Column("t", sa.Float, nullable=False),
            sa.Column("status", sa.Text, nullable=False),
            sa.Column("error", sa.Text),
            sa.Column("created", sa.Float, nullable=False),
            sa.Column("applied_at", sa.Float),
            sa.Column("stats", sa.Text),
            sa.Column("meta", sa.Text, nullable=False),
            sa.Column("idem", sa.Text),
            sa.Column("record_version", sa.Integer),
            sa.UniqueConstraint("rig_id", "idx"),
            sa.UniqueConstraint("rig_id", "idem"),
        )
        op.create_index("batches_queue", "batches", ["rig_id", "status", "idx"])
        op.create_table(
            "calibrations",
            sa.Column("rig_id", sa.Text, primary_key=True),
            sa.Column("version", sa.Integer, primary_key=True),
            sa.Column("batch_idx", sa.Integer, nullable=False),
            sa.Column("created", sa.Float, nullable=False),
            sa.Column("doc", sa.Text, nullable=False),
        )
        event_id = [] if sqlite else [sa.Column("id", _id(), primary_key=True, autoincrement=True)]
        op.create_table(
            "events",
            *event_id,
            sa.Column("rig_id", sa.Text, nullable=False),
            sa.Column("batch_idx", sa.Integer, nullable=False),
            sa.Column("type", sa.Text, nullable=False),
            sa.Column("camera", sa.Text, nullable=False),
            sa.Column("created", sa.Float, nullable=False),
        )
    if "keys" not in have:  # version 2
        op.add_column("rigs", sa.Column("tenant", sa.Text, nullable=False, server_default="default"))
        op.add_column("batches", sa.Column("attempts", sa.Integer, nullable=False, server_default="0"))
        op.add_column("batches", sa.Column("digest", sa.Text))
        op.add_column("batches", sa.Column("payload_gone", sa.Float))
        op.create_index("events_rig", "events", ["rig_id"])
        op.create_index("rigs_tenant", "rigs", ["tenant", "created"])
        op.create_table(
            "keys",
            sa.Column("id", sa.Text, primary_key=True),
            sa.Column("hash", sa.Text, nullable=False, unique=True),
            sa.Column("tenant", sa.Text, nullable=False),
            sa.Column("role", sa.Text, nullable=False),
            sa.Column("name", sa.Text),
            sa.Column("created", sa.Float, nullable=False),
            sa.Column("revoked", sa.Float),
        )
        op.create_table(
            "audit",
            sa.Column("id", _id(), primary_key=True, autoincrement=True),
            sa.Column("created", sa.Float, nullable=False),
            sa.Column("key_id", sa.Text, nullable=False),
            sa.Column("tenant", sa.Text, nullable=False),
            sa.Column("action", sa.Text, nullable=False),
            sa.Column("rig_id", sa.Text),
            sa.Column("batch_id", sa.Text),
            sa.Column("request_id", sa.Text),
            sa.Column("detail", sa.Text),
            sqlite_autoincrement=True,
        )


def downgrade() -> None:
    raise NotImplementedError("GMAC does not go back to a schema from before Alembic")
