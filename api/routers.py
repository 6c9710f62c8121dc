"""The routers `slam-service serve` mounts besides build_service_app's own (sessions, frames, samples): one
tuple, so the served app, the exported OpenAPI document and the tests cannot drift apart."""

from __future__ import annotations

from fastapi import APIRouter

from api.routes_finish import finish_router
from api.routes_maps import maps_router
from api.routes_results import results_router
from api.routes_uploads import uploads_router

SERVICE_ROUTERS: tuple[APIRouter, ...] = (results_router, uploads_router, finish_router, maps_router)
