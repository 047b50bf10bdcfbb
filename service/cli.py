"""The ``gmac`` command with ``serve`` (the library's commands plus the service)."""

from __future__ import annotations

import argparse
import sys
import time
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
    s.add_argument(
        "--api-key-file",
        default=None,
        help="a file whose first line is the admin key (keeps the key out of `ps`; or $GMAC_API_KEY)",
    )
    s.add_argument(
        "--api-key",
        default=None,
        help="the admin key itself (visible in `ps`: prefer --api-key-file or $GMAC_API_KEY)",
    )
    s.add_argument(
        "--store",
        default=None,
        help="sqlite:///DIR (default: --data-dir) or postgresql://user@host/db ($GMAC_STORE)",
    )
    s.add_argument(
        "--blobs", default=None, help="payloads and records: a shared directory or fsspec URL ($GMAC_BLOBS)"
    )
    s.add_argument(
        "--workers",
        default=None,
        choices=("local", "ray"),
        help="local: a process per rig on this machine (default); ray: a Ray actor per rig ($GMAC_WORKERS)",
    )
    s.add_argument(
        "--ray-address", default=None, help="the Ray cluster (default: a local one; $GMAC_RAY_ADDRESS)"
    )
    s.add_argument(
        "--insecure-open",
        action="store_true",
        default=None,
        help="serve a non-loopback --host without any key (every caller an admin; logged as a warning). "
        "Without it, a service with no key serves loopback only ($GMAC_INSECURE_OPEN)",
    )
    s.add_argument("--no-access-log", action="store_true", help="no JSON access log line per request")
    s.add_argument(
        "--log-level", default="warning", choices=("critical", "error", "warning", "info", "debug")
    )
    s.set_defaults(func=cmd_serve)
    k = sub.add_parser("keys", help="manage the service's API keys (stored hashed in the data directory)")
    k.add_argument("--data-dir", default=None, help="the service's data directory (default: $GMAC_DATA_DIR)")
    k.add_argument("--store", default=None, help="the store URL (default: $GMAC_STORE or --data-dir)")
    ks = k.add_subparsers(dest="keys_command", required=True)
    kc = ks.add_parser("create", help="a new key, printed once")
    kc.add_argument("--role", choices=("admin", "write", "read"), default="write")
    kc.add_argument(
        "--tenant",
        default=None,
        help="whose rigs a write or read key sees (default: a new tenant named after the key); "
        "not for admin keys, which see every tenant's rigs",
    )
    kc.add_argument("--like", default=None, help="rotate: same tenant and role as this key id")
    kc.add_argument("--name", default=None, help="a label for the listing")
    ks.add_parser("list", help="every key (id, tenant, role, created, revoked); never the secrets")
    kr = ks.add_parser("revoke", help="revoke a key at once (the server checks keys on every request)")
    kr.add_argument("key_id")
    k.set_defaults(func=cmd_keys)
    d = sub.add_parser(
        "demo", help="start the service, stream a TUM scene and a synthetic rig through it, write a report"
    )
    d.add_argument(
        "--out", default="gmac-demo", help="where the report and the data go (default ./gmac-demo)"
    )
    d.add_argument("--batches", type=int, default=8, help="batches of the synthetic rig")
    d.add_argument("--kind", choices=("inward", "bar", "outward"), default="inward", help="the synthetic rig")
    d.add_argument("--seed", type=int, default=100)
    d.add_argument(
        "--keep-serving", action="store_true", help="keep the demo's service and live pages up until Ctrl-C"
    )
    d.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    from service.demo import DemoError, run_demo

    if args.batches < 1:
        raise library_cli.UsageError(f"--batches: expected at least 1, got {args.batches}")
    try:
        return run_demo(
            Path(args.out),
            synthetic_batches=args.batches,
            kind=args.kind,
            seed=args.seed,
            keep_serving=args.keep_serving,
        )
    except DemoError as exc:
        raise library_cli.UsageError(str(exc)) from exc


def _settings(**overrides: Any) -> Any:
    from pydantic import ValidationError

    from service.settings import Settings

    try:
        return Settings(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as exc:
        first = exc.errors()[0]
        raise library_cli.UsageError(str(first.get("msg", exc)).removeprefix("Value error, ")) from exc


def cmd_keys(args: argparse.Namespace) -> int:
    from service.stores import open_store, sqlite_dir

    settings = _settings(data_dir=Path(args.data_dir) if args.data_dir else None, store=args.store)
    folder = sqlite_dir(settings.store_url)
    if folder is not None and not (folder / "gmac.sqlite3").is_file():
        raise library_cli.UsageError(f"--data-dir: {folder}: no gmac database there")
    store = open_store(settings.store_url, settings.blobs, data_dir=settings.data_dir)
    try:
        if args.keys_command == "create":
            if args.role == "admin" and args.tenant is not None:
                raise library_cli.UsageError(
                    f"--tenant: an admin key sees every tenant's rigs, so it takes no tenant; for one "
                    f"scoped to {args.tenant!r} make a write key (--role write --tenant {args.tenant})"
                )
            tenant, role = args.tenant, args.role
            if args.like is not None:
                like = [k for k in store.list_keys() if k.id == args.like and k.revoked is None]
                if not like:
                    raise library_cli.UsageError(f"--like: no active key {args.like!r}")
                tenant, role = like[0].tenant, like[0].role
            try:
                key, row = store.create_key(tenant, role, args.name)
            except ValueError as exc:
                raise library_cli.UsageError(f"--{exc}") from exc
            store.audit("cli", row.tenant, "key.create", detail=f"key {row.id} role {row.role}")
            print(key)
            print(
                f"id {row.id}  tenant {row.tenant}  role {row.role}  (the key is shown only now)",
                file=sys.stderr,
            )
        elif args.keys_command == "list":
            print(f"{'id':10} {'tenant':24} {'role':6} {'created':20} {'revoked':20} name")
            for k in store.list_keys():
                created = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(k.created))
                revoked = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(k.revoked)) if k.revoked else "-"
                print(f"{k.id:10} {k.tenant:24} {k.role:6} {created:20} {revoked:20} {k.name or ''}")
        else:
            if not store.revoke_key(args.key_id):
                raise library_cli.UsageError(f"key_id: no active key {args.key_id!r}")
            store.audit("cli", "-", "key.revoke", detail=f"key {args.key_id}")
            print(f"revoked {args.key_id}")
    finally:
        store.close()
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    import logging

    from service.app import create_app
    from service.serve import is_loopback, run
    from service.store import DataDirLock, DataDirLockedError

    if not 0 < args.port < 65536:
        raise library_cli.UsageError(f"--port: expected 1-65535, got {args.port}")
    if args.api_key is not None:
        print("gmac serve: warning: --api-key shows the key in `ps`; prefer --api-key-file", file=sys.stderr)
    settings = _settings(
        data_dir=Path(args.data_dir) if args.data_dir else None,
        api_key=args.api_key,
        api_key_file=Path(args.api_key_file) if args.api_key_file else None,
        store=args.store,
        blobs=args.blobs,
        workers=args.workers,
        ray_address=args.ray_address,
        insecure_open=args.insecure_open,
    )
    from service.stores import open_store, sqlite_dir

    folder = sqlite_dir(settings.store_url) or settings.data_dir
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise library_cli.UsageError(f"--data-dir: {folder}: cannot create ({exc.strerror})") from exc
    if settings.embedded:
        probe = DataDirLock(folder)  # a clear message now rather than a failed startup
        try:
            probe.acquire()
        except DataDirLockedError as exc:
            raise library_cli.UsageError(f"--data-dir: {exc}") from exc
        probe.release()
    if settings.workers == "ray":
        try:
            import ray  # noqa: F401
        except ImportError as exc:
            raise library_cli.UsageError("--workers ray: needs Ray (pip install 'gmac[cluster]')") from exc
    if not is_loopback(args.host) and settings.api_key is None:
        store = open_store(settings.store_url, settings.blobs_url, data_dir=settings.data_dir)
        try:
            keys = store.active_keys()
        finally:
            store.close()
        if keys == 0 and not settings.insecure_open:
            raise library_cli.UsageError(
                f"--host {args.host}: the service would be open to the network with no key (every "
                "caller an admin). Make a key first: `gmac keys create --role admin --data-dir "
                f"{settings.data_dir}` (or pass --api-key-file), or pass --insecure-open to serve "
                "without keys anyway"
            )
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(message)s"))
    access = logging.getLogger("gmac.access")
    access.addHandler(handler)
    access.propagate = False
    access.setLevel(logging.WARNING if args.no_access_log else logging.INFO)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if not is_loopback(args.host) and settings.insecure_open:
        logging.getLogger("gmac.service").warning(
            "insecure open mode: serving %s without a key; while no key exists every caller is an admin",
            args.host,
        )
    run(create_app(settings), host=args.host, port=args.port, log_level=args.log_level)
    return 0


def main(argv: list[str] | None = None) -> int:
    return library_cli.main(argv, extend=_add_serve)


if __name__ == "__main__":
    sys.exit(main())
