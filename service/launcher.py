"""The real ``gmac serve`` in a child process on a free loopback port: one launcher for
``gmac demo``, the tests and the benchmarks."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]  # where ``service`` is importable from


class ServerError(RuntimeError):
    """The server exited or did not answer /healthz in time (the message says which, with its log)."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """``gmac serve --data-dir DIR`` on a free loopback port, its output in ``log`` (by default
    ``server-<port>.log`` beside the data directory); :meth:`kill` sends SIGKILL. ``api_key`` goes
    through the environment (a flag would show it in ``ps``); ``args`` are more flags of ``serve``."""

    def __init__(
        self,
        data_dir: Path,
        api_key: str | None = None,
        env: dict[str, str] | None = None,
        preexec: Callable[[], None] | None = None,
        args: list[str] | None = None,
        log: Path | None = None,
        log_level: str = "warning",
    ) -> None:
        self.data_dir = Path(data_dir).resolve()
        self.api_key = api_key
        self.env = {**os.environ, **(env or {})}
        if api_key:
            self.env["GMAC_API_KEY"] = api_key
        self.preexec = preexec
        self.args = list(args or [])
        self.log_level = log_level
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen[bytes] | None = None
        self.log = Path(log).resolve() if log else self.data_dir.parent / f"server-{self.port}.log"

    def command(self) -> list[str]:
        return [
            sys.executable,
            "-m",
            "service.cli",
            "serve",
            "--port",
            str(self.port),
            "--data-dir",
            str(self.data_dir),
            "--log-level",
            self.log_level,
            *self.args,
        ]

    def start(self, timeout: float = 300.0) -> Server:
        """Start it and wait until /healthz answers (a guard of minutes: a loaded machine is slow)."""
        self.log.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(
                self.command(),
                env=self.env,
                stdout=log,
                stderr=subprocess.STDOUT,
                preexec_fn=self.preexec,
                cwd=str(ROOT),
            )
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise ServerError(
                    f"gmac serve exited with status {self.proc.returncode}: {self.log_text()[-2000:]}"
                )
            try:
                if httpx.get(self.url + "/healthz", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                time.sleep(0.1)
        self.stop()
        raise ServerError(f"gmac serve did not answer /healthz within {timeout:.0f} s; see {self.log}")

    def log_text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.is_file() else ""

    def kill(self) -> None:
        """kill -9 of the server process (its workers notice and exit on their own)."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=120)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
