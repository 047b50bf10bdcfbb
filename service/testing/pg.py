"""A real PostgreSQL server (Debian's postgresql-15 binaries) in a temporary folder, for the tests
and the benchmarks.

PostgreSQL refuses to run as root, so as root the server runs as the ``postgres`` user (or
``nobody``) through ``runuser``; as anyone else it runs as that user. It listens on 127.0.0.1 on a
free port only (no Unix socket outside its folder) and is stopped with ``pg_ctl stop -m immediate``.
"""

from __future__ import annotations

import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path

PG_BIN = Path("/usr/lib/postgresql/15/bin")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def pg_tool(name: str) -> str | None:
    found = shutil.which(name)
    if found:
        return found
    return str(PG_BIN / name) if (PG_BIN / name).is_file() else None


def why_no_postgres() -> str | None:
    """None when a server can be started here, else why not (for a skip)."""
    if pg_tool("initdb") is None or pg_tool("pg_ctl") is None:
        return "PostgreSQL server binaries (initdb, pg_ctl) not on PATH nor in /usr/lib/postgresql/15/bin"
    try:
        import psycopg  # noqa: F401
    except ImportError:
        return "psycopg not installed (pip install 'gmac[cluster]')"
    if os.geteuid() == 0 and shutil.which("runuser") is None:
        return "running as root without runuser to start PostgreSQL as an unprivileged user"
    return None


class Postgres:
    def __init__(self) -> None:
        # a folder of its own under /tmp (a pytest tmp_path's parents are root's, mode 0700)
        self.root = Path(tempfile.mkdtemp(prefix="gmac-pg-"))
        self.data = self.root / "pgdata"
        self.port = free_port()
        self.user = None
        if os.geteuid() == 0:
            for name in ("postgres", "nobody"):
                try:
                    self.user = pwd.getpwnam(name)
                    break
                except KeyError:
                    continue
            if self.user is None:
                raise RuntimeError("no unprivileged user to run PostgreSQL as")

    def _run(self, *cmd: str) -> subprocess.CompletedProcess[str]:
        full = list(cmd)
        if self.user is not None:
            full = ["runuser", "-u", self.user.pw_name, "--", *full]
        return subprocess.run(full, capture_output=True, text=True, timeout=600, check=False)

    def start(self) -> Postgres:
        self.root.mkdir(parents=True, exist_ok=True)
        if self.user is not None:
            os.chown(self.root, self.user.pw_uid, self.user.pw_gid)
            os.chmod(self.root, 0o700)
        initdb = str(pg_tool("initdb"))
        got = self._run(initdb, "-D", str(self.data), "-U", "gmac", "-A", "trust", "-E", "UTF8")
        if got.returncode != 0:
            raise RuntimeError(f"initdb failed: {got.stdout}\n{got.stderr}")
        opts = (
            f"-c listen_addresses=127.0.0.1 -p {self.port} -c unix_socket_directories={self.root} "
            "-c fsync=on -c max_connections=200 -c shared_buffers=32MB"
        )
        log_file = self.root / "pg.log"
        pg_ctl = str(pg_tool("pg_ctl"))
        got = self._run(pg_ctl, "-D", str(self.data), "-o", opts, "-l", str(log_file), "-w", "start")
        if got.returncode != 0:
            log = log_file.read_text(errors="replace") if log_file.exists() else ""
            raise RuntimeError(f"pg_ctl start failed: {got.stdout}\n{got.stderr}\n{log}")
        import psycopg

        deadline = time.monotonic() + 300
        while True:
            try:
                with psycopg.connect(self.url("postgres"), autocommit=True):
                    break
            except psycopg.OperationalError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        return self

    def url(self, db: str = "gmac") -> str:
        return f"postgresql://gmac@127.0.0.1:{self.port}/{db}"

    def create_db(self, name: str) -> str:
        import psycopg

        with psycopg.connect(self.url("postgres"), autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

    def stop(self) -> None:
        self._run(str(pg_tool("pg_ctl")), "-D", str(self.data), "-m", "immediate", "stop")
        shutil.rmtree(self.root, ignore_errors=True)
