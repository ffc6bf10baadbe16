"""The service's HTTP routes: one :class:`fastapi.APIRouter` per OpenAPI tag.

``ops`` (health, readiness, Prometheus; left out of the OpenAPI document), ``recognition``
(identify, detect, the edge's key check), ``gallery`` (the identities) and ``dashboard`` (the
live page and its telemetry). Handlers reach the app's parts through the dependencies of
:mod:`.deps`.
"""

from __future__ import annotations

from fastapi import APIRouter

from activeface.server.routes import dashboard, gallery, ops, recognition

ROUTERS: tuple[APIRouter, ...] = (
    ops.router,
    recognition.router,
    recognition.access_router,
    gallery.router,
    dashboard.router,
)
"""Every router of the service, in the order the app includes them."""
