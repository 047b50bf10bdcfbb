"""The tables, as SQLAlchemy Core sees them (one definition for SQLite and PostgreSQL), and the
migration to the newest revision by Alembic (``service/store/migrations``).

Times are epoch seconds as ``Float`` (SQLite ``REAL``, PostgreSQL ``double precision``); JSON
documents (a rig's config, a batch's meta and stats, a calibration) are ``Text``. Databases made
before Alembic carried an integer schema version (SQLite ``PRAGMA user_version``, PostgreSQL the
table ``gmac_schema``); the first revision brings any of them (version 0, 1 or 2) to that release's
schema, version 2, and a database of a newer GMAC (a higher version, or a revision this GMAC does
not know) is refused rather than guessed at.
"""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import (
    BigInteger,
    Column,
    Connection,
    Float,
    Index,
    Integer,
    MetaData,
    Table,
    Text,
    UniqueConstraint,
    inspect,
    text,
)

from service.store.errors import SchemaError

metadata = MetaData()
# SQLite's rowid alias must be spelt INTEGER; PostgreSQL's ids are 64-bit
Id = BigInteger().with_variant(Integer(), "sqlite")

rigs = Table(
    "rigs",
    metadata,
    Column("id", Text, primary_key=True),
    Column("name", Text),
    Column("config", Text, nullable=False),
    Column("created", Float, nullable=False),
    Column("tenant", Text, nullable=False, server_default="default"),
    Index("rigs_tenant", "tenant", "created"),
)

batches = Table(
    "batches",
    metadata,
    Column("id", Text, primary_key=True),
    Column("rig_id", Text, nullable=False),
    Column("idx", Integer, nullable=False),
    Column("t", Float, nullable=False),
    Column("status", Text, nullable=False),
    Column("error", Text),
    Column("created", Float, nullable=False),
    Column("applied_at", Float),
    Column("stats", Text),
    Column("meta", Text, nullable=False),
    Column("idem", Text),
    Column("record_version", Integer),
    Column("attempts", Integer, nullable=False, server_default="0"),
    Column("digest", Text),
    Column("payload_gone", Float),
    UniqueConstraint("rig_id", "idx"),
    UniqueConstraint("rig_id", "idem"),
    Index("batches_queue", "rig_id", "status", "idx"),
)

calibrations = Table(
    "calibrations",
    metadata,
    Column("rig_id", Text, primary_key=True),
    Column("version", Integer, primary_key=True),
    Column("batch_idx", Integer, nullable=False),
    Column("created", Float, nullable=False),
    Column("doc", Text, nullable=False),
)

events = Table(
    "events",
    metadata,
    Column("id", Id, primary_key=True, autoincrement=True),
    Column("rig_id", Text, nullable=False),
    Column("batch_idx", Integer, nullable=False),
    Column("type", Text, nullable=False),
    Column("camera", Text, nullable=False),
    Column("created", Float, nullable=False),
    Index("events_rig", "rig_id"),
)

keys = Table(
    "keys",
    metadata,
    Column("id", Text, primary_key=True),
    Column("hash", Text, nullable=False, unique=True),
    Column("tenant", Text, nullable=False),
    Column("role", Text, nullable=False),
    Column("name", Text),
    Column("created", Float, nullable=False),
    Column("revoked", Float),
)

audit = Table(
    "audit",
    metadata,
    Column("id", Id, primary_key=True, autoincrement=True),
    Column("created", Float, nullable=False),
    Column("key_id", Text, nullable=False),
    Column("tenant", Text, nullable=False),
    Column("action", Text, nullable=False),
    Column("rig_id", Text),
    Column("batch_id", Text),
    Column("request_id", Text),
    Column("detail", Text),
    sqlite_autoincrement=True,
)

# Alembic's own table (made by the first migration): the health probe's write goes to its one row
alembic_version = Table("alembic_version", MetaData(), Column("version_num", Text, primary_key=True))

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"
LEGACY_VERSION = 2  # the last integer schema version, before Alembic
PG_MIGRATION_LOCK = 7411001  # one migrator at a time on a PostgreSQL database


def _alembic_config(conn: Connection):  # type: ignore[no-untyped-def]
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.attributes["connection"] = conn
    return cfg


def head_revision() -> str:
    """The newest revision this GMAC knows."""
    from alembic.config import Config
    from alembic.script import ScriptDirectory

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    head = ScriptDirectory.from_config(cfg).get_current_head()
    assert head is not None
    return head


def legacy_version(conn: Connection) -> int:
    """The integer schema version of a database from before Alembic (0: none)."""
    if conn.dialect.name == "sqlite":
        return int(conn.exec_driver_sql("PRAGMA user_version").scalar() or 0)
    if not inspect(conn).has_table("gmac_schema"):
        return 0
    return int(conn.execute(text("SELECT version FROM gmac_schema")).scalar() or 0)


def current_revision(conn: Connection) -> str | None:
    from alembic.runtime.migration import MigrationContext

    return MigrationContext.configure(conn).get_current_revision()


def upgrade(conn: Connection, where: str) -> str:
    """Bring the database on ``conn`` (in a transaction) to the head revision; returns it. Raises
    :class:`SchemaError` for a database of a newer GMAC."""
    from alembic import command
    from alembic.script import ScriptDirectory

    if conn.dialect.name == "postgresql":
        conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": PG_MIGRATION_LOCK})
    cfg = _alembic_config(conn)
    script = ScriptDirectory.from_config(cfg)
    known = {rev.revision for rev in script.walk_revisions()}
    rev = current_revision(conn)
    if rev is not None and rev not in known:
        raise SchemaError(
            f"{where}: schema revision {rev} is newer than this GMAC's {head_revision()}; upgrade GMAC"
        )
    if rev is None and legacy_version(conn) > LEGACY_VERSION:
        raise SchemaError(
            f"{where}: schema version {legacy_version(conn)} is newer than this GMAC's; upgrade GMAC"
        )
    command.upgrade(cfg, "head")
    head = current_revision(conn)
    assert head is not None
    return head


def schema_drift(conn: Connection) -> list[tuple[object, ...]]:
    """What differs between the database's tables and :data:`metadata` (empty when the migrations
    made what the code queries): tables, columns, indexes and constraints; not ``REAL`` vs
    ``Float`` (one type to SQLAlchemy), nor the nullability SQLite reports for a ``TEXT`` primary
    key, nor the old-version marker ``gmac_schema`` kept for GMACs from before Alembic."""
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext

    found = compare_metadata(MigrationContext.configure(conn), metadata)
    flat = [op for group in found for op in (group if isinstance(group, list) else [group])]
    return [
        tuple(op)
        for op in flat
        if op[0] not in ("modify_type", "modify_nullable")
        and not (op[0] == "remove_table" and op[1].name == "gmac_schema")
    ]
