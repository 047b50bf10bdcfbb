"""The service's routes, a router per resource: the service itself (health, readiness, metrics),
the audit log, rigs, batches, calibration (versions and events) and the live pages."""

from __future__ import annotations

from fastapi import APIRouter

from service.api import audit, batches, calibration, rigs, service
from service.api.pages import view_router
from service.settings import Settings


def api_router(settings: Settings) -> APIRouter:
    """Every route, in the order of the OpenAPI document."""
    router = APIRouter()
    for module in (service, audit, rigs, batches, calibration):
        router.include_router(module.router)
    router.include_router(view_router(settings))
    return router
