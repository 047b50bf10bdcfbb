"""What the routes depend on, as FastAPI dependencies: the store, the worker pool, the settings, the
caller (:class:`Principal`) with the role a route needs, and the caller's rig.

A route declares the role it needs with ``ReadKey``, ``WriteKey`` or ``AdminKey`` (each an
``Annotated[Principal, Depends(require(role))]``). The role is *checked* once, by the
:class:`service.middleware.Auth` layer, which reads it from the matched route (:func:`route_role`)
before any body is read; the dependency hands the route the principal that layer resolved.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, Query, Request
from fastapi.dependencies.models import Dependant

from service.errors import ApiError
from service.settings import Settings
from service.store import DataDirLock, Store
from service.workers import WorkerPool

ROLES = ("read", "write", "admin")  # each allows what the ones before it allow
OPEN_PATHS = {"/healthz", "/readyz"}  # no key needed
PAGE_MAX = 1000
CURSOR_MAX = 2**62  # SQLite integers are 64-bit


@dataclass(frozen=True)
class Principal:
    """Who is asking: a key's id, its tenant (whose rigs it sees) and its role."""

    key_id: str
    tenant: str
    role: str

    @property
    def scope(self) -> str | None:
        """The tenant whose rigs this principal sees (None: every rig, for an admin)."""
        return None if self.role == "admin" else self.tenant


OPEN = Principal("open", "default", "admin")  # no key configured anywhere: a laptop on loopback
BOOTSTRAP = Principal("env", "default", "admin")


class Runtime:
    """What the lifespan builds and the middlewares and routes need (they exist before it runs)."""

    settings: Settings
    store: Store
    pool: WorkerPool
    lock: DataDirLock


def refusal(principal: Principal, role: str, path: str) -> str | None:
    """Why ``principal`` may not do what needs ``role`` (None: it may)."""
    if ROLES.index(principal.role) >= ROLES.index(role):
        return None
    if role == "admin":
        return f"X-API-Key: {path} needs an admin key (this key's role is {principal.role})"
    return "X-API-Key: this key is read-only (role read); writing needs role write or admin"


class Require:
    """The dependency behind ``ReadKey``/``WriteKey``/``AdminKey``: the caller, who holds ``role``."""

    def __init__(self, role: str) -> None:
        assert role in ROLES
        self.role = role

    def __call__(self, request: Request) -> Principal:
        principal: Principal = request.scope.get("gmac.principal", OPEN)
        return principal


_REQUIRE = {role: Require(role) for role in ROLES}


def require(role: str) -> Require:
    """The dependency for a route that needs ``role`` (read, write or admin)."""
    return _REQUIRE[role]


ReadKey = Annotated[Principal, Depends(require("read"))]
WriteKey = Annotated[Principal, Depends(require("write"))]
AdminKey = Annotated[Principal, Depends(require("admin"))]


def _declared(dependant: Dependant) -> set[str]:
    roles: set[str] = set()
    for dep in dependant.dependencies:
        if isinstance(dep.call, Require):
            roles.add(dep.call.role)
        roles |= _declared(dep)
    return roles


def route_role(route: Any, method: str) -> str:
    """The role a matched route needs: the strongest it declares (its dependencies' included),
    else read for GET/HEAD/OPTIONS (the documentation) and write for anything else."""
    dependant = getattr(route, "dependant", None)
    declared = _declared(dependant) if dependant is not None else set()
    if declared:
        return max(declared, key=ROLES.index)
    return "read" if method in ("GET", "HEAD", "OPTIONS") else "write"


def get_runtime(request: Request) -> Runtime:
    runtime: Runtime = request.app.state.runtime
    return runtime


def get_store(request: Request) -> Store:
    return get_runtime(request).store


def get_pool(request: Request) -> WorkerPool:
    return get_runtime(request).pool


def get_settings(request: Request) -> Settings:
    return get_runtime(request).settings


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]
StoreDep = Annotated[Store, Depends(get_store)]
PoolDep = Annotated[WorkerPool, Depends(get_pool)]
SettingsDep = Annotated[Settings, Depends(get_settings)]


def audit_of(request: Request) -> dict[str, Any]:
    """Who did it, for the audit log: the key's id and tenant and the request id."""
    p: Principal = request.scope.get("gmac.principal", OPEN)
    return {"key_id": p.key_id, "tenant": p.tenant, "request_id": request.scope.get("gmac.request_id")}


AuditDep = Annotated[dict[str, Any], Depends(audit_of)]


def rig_or_404(store: Store, rig_id: str, principal: Principal) -> dict[str, Any]:
    rig = store.rig(rig_id, principal.scope)
    if rig is None:
        raise ApiError(404, f"rig {rig_id!r}: unknown rig id")
    return rig


def caller_rig(rig_id: str, store: StoreDep, principal: ReadKey) -> dict[str, Any]:
    """The rig ``rig_id`` as the caller may see it (404 if it is unknown or another tenant's)."""
    return rig_or_404(store, rig_id, principal)


CallerRig = Annotated[dict[str, Any], Depends(caller_rig)]

Limit = Annotated[int, Query(ge=1, le=PAGE_MAX, description="rows per page")]
After = Annotated[
    int, Query(ge=0, le=CURSOR_MAX, description="the previous page's `next` (0: from the start)")
]


def page_next(rows: list[dict[str, Any]], limit: int, cursor: str) -> Any:
    """``next``: the cursor of the last row when the page is full (there may be more), else None."""
    return rows[-1][cursor] if len(rows) == limit and rows else None
