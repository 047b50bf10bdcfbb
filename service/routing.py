"""The app's routes as a flat list (FastAPI keeps an included router as one entry that holds its
routes), for the layers that match a request before the router does."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

from starlette.routing import BaseRoute, Match
from starlette.types import Scope


def flat_routes(routes: Iterable[Any]) -> Iterator[BaseRoute]:
    """Every route, the included routers' routes in their place (no prefixes are used)."""
    for route in routes:
        inner = getattr(route, "original_router", None)
        if inner is not None:
            yield from flat_routes(inner.routes)
        else:
            yield route


def matched_route(routes: Iterable[Any], scope: Scope) -> BaseRoute | None:
    """The route that takes this method on this path (None: the app answers 404 or 405)."""
    for route in flat_routes(routes):
        if route.matches(scope)[0] == Match.FULL:
            return route
    return None


def allowed_methods(routes: Iterable[Any], scope: Scope) -> str:
    """Every method of every route whose path matches the request's (for a 405's ``Allow``): FastAPI
    has one route per method, and Starlette's 405 names only the first route's methods."""
    methods: set[str] = set()
    for route in flat_routes(routes):
        match, _ = route.matches(scope)
        if match != Match.NONE:
            methods |= getattr(route, "methods", None) or set()
    return ", ".join(sorted(methods))
