"""The ``gmac`` command with ``serve`` (the library's commands plus the service)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from gmac_graph import cli as library_cli


def _add_serve(sub: Any) -> None:
    s = sub.add_parser("serve", help="run the REST service (FastAPI under uvicorn)")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.add_argument(
        "--data-dir",
        default=None,
        help="SQLite database and payloads (default: $GMAC_DATA_DIR or ./gmac-data)",
    )
    s.add_argument("--api-key", default=None, help="require this X-API-Key on every route but /healthz")
    s.add_argument(
        "--log-level", default="warning", choices=("critical", "error", "warning", "info", "debug")
    )
    s.set_defaults(func=cmd_serve)
    d = sub.add_parser(
        "demo", help="start the service, stream a TUM scene and a synthetic rig through it, write a report"
    )
    d.add_argument(
        "--out", default="gmac-demo", help="where the report and the data go (default ./gmac-demo)"
    )
    d.add_argument("--batches", type=int, default=8, help="batches of the synthetic rig")
    d.add_argument("--kind", choices=("inward", "bar", "outward"), default="inward", help="the synthetic rig")
    d.add_argument("--seed", type=int, default=100)
    d.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    from service.demo import DemoError, run_demo

    if args.batches < 1:
        raise library_cli.UsageError(f"--batches: expected at least 1, got {args.batches}")
    try:
        return run_demo(Path(args.out), synthetic_batches=args.batches, kind=args.kind, seed=args.seed)
    except DemoError as exc:
        raise library_cli.UsageError(str(exc)) from exc


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from service.app import create_app
    from service.settings import Settings

    overrides: dict[str, Any] = {}
    if args.data_dir is not None:
        overrides["data_dir"] = Path(args.data_dir)
    if args.api_key is not None:
        overrides["api_key"] = args.api_key
    if not 0 < args.port < 65536:
        raise library_cli.UsageError(f"--port: expected 1-65535, got {args.port}")
    settings = Settings(**overrides)
    try:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise library_cli.UsageError(
            f"--data-dir: {settings.data_dir}: cannot create ({exc.strerror})"
        ) from exc
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level=args.log_level)
    return 0


def main(argv: list[str] | None = None) -> int:
    return library_cli.main(argv, extend=_add_serve)


if __name__ == "__main__":
    sys.exit(main())
