"""The route modules `slam-service serve` mounts besides build_service_app's own (sessions, frames,
samples): one tuple, so the served app, the exported OpenAPI document and the tests cannot drift apart."""

from __future__ import annotations

from api.routes_results import results_router
from api.routes_uploads import uploads_router
from api.service_app import RouterFactory

SERVICE_ROUTERS: tuple[RouterFactory, ...] = (results_router, uploads_router)
