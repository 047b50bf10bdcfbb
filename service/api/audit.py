"""The audit log: who created, deleted or wrote to which rig (keys are made with ``gmac keys``)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from service.deps import PAGE_MAX, AdminKey, After, Limit, StoreDep, page_next
from service.errors import errors
from service.models import AuditLog

router = APIRouter(tags=["service"])


@router.get("/audit", response_model=AuditLog, responses=errors(401, 403, 422))
def get_audit(store: StoreDep, principal: AdminKey, after: After = 0, limit: Limit = PAGE_MAX) -> Any:
    """Who created, deleted or wrote to which rig (admin keys only), oldest first."""
    rows = store.audit_log(None, after, limit)
    return {"entries": rows, "next": page_next(rows, limit, "id")}
