"""The service's app: the durable store behind the /v1 routes.

``build_service_app(settings)`` is :func:`api.app.create_app` with the session, frame and sample routers
mounted, the store's typed errors mapped to statuses (``NotFoundError`` 404, ``ConflictError`` 409,
:class:`~api.state.ServiceNotReady` 503), a ``store`` readiness check and metric collectors (frames and
bytes acknowledged, samples appended, sessions by state, what start-up recovery removed).

The routers are module-level ``APIRouter`` objects; what they share is the app's
:class:`~api.state.ServiceState` (``app.state.service``), which they reach through the dependencies of
:mod:`api.dependencies`. Nothing touches the disk while the app is built (the OpenAPI exporter builds it
too): the state opens at start-up (the ASGI lifespan) and closes at shutdown. Routes that need a running
pipeline (pose, trajectory, map, events, metrics, uploads) come as more routers (``api.routers``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Final

from fastapi import APIRouter, FastAPI
from pydantic import BaseModel

from api.app import Collector, create_app
from api.routes_frames import frames_router
from api.routes_samples import BODY_MODELS, samples_router
from api.routes_sessions import sessions_router
from api.schemas import GroundTruth
from api.settings import Settings
from api.state import HooksFactory, IngestCounters, ServiceNotReady, ServiceState, SessionHooks
from slam_service.service.store import ConflictError, NotFoundError

__all__ = [
    "HooksFactory",
    "IngestCounters",
    "ServiceNotReady",
    "ServiceState",
    "SessionHooks",
    "build_service_app",
]

_REF_TEMPLATE: Final = "#/components/schemas/{model}"


def _add_component_schemas(document: dict[str, Any], models: Sequence[type[BaseModel]]) -> None:
    """Add request-body models that routes parse themselves (``openapi_extra`` refers to them) to the
    document's components, with their nested models."""
    components: dict[str, Any] = document.setdefault("components", {}).setdefault("schemas", {})
    for model in models:
        schema = model.model_json_schema(ref_template=_REF_TEMPLATE, mode="validation")
        for name, sub in {**schema.pop("$defs", {}), model.__name__: schema}.items():
            if name in components and components[name] != sub:
                raise RuntimeError(f"OpenAPI component {name!r} is defined twice with different schemas")
            components[name] = sub
    document["components"]["schemas"] = dict(sorted(components.items()))


def build_service_app(
    settings: Settings,
    *,
    routers: Sequence[APIRouter] = (),
    hooks_factory: HooksFactory | None = None,
    status_for: Mapping[type[Exception], int] | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> FastAPI:
    """The HTTP service on ``settings.data_dir`` (module docstring). ``routers`` are more /v1 routers (they
    reach the shared :class:`ServiceState` through ``api.dependencies``); ``hooks_factory`` plugs in a session manager, ``status_for``
    the statuses of its errors (e.g. a capacity error -> 503); ``clock`` (monotonic seconds) drives the
    rate limiter."""
    state = ServiceState(settings, hooks_factory=hooks_factory, clock=clock)
    lifecycle = APIRouter(lifespan=state.lifespan)
    collectors: list[Collector] = [state.collect]
    app = create_app(
        settings,
        routers=(
            lifecycle,
            sessions_router,
            frames_router,
            samples_router,
            *routers,
        ),
        readiness_checks={"store": state.check_store},
        collectors=collectors,
        status_for={NotFoundError: 404, ConflictError: 409, ServiceNotReady: 503, **(status_for or {})},
    )
    app.state.service = state
    app.state.stopping = state.stopping  # slam_service.service.server sets it when shutdown begins
    _add_component_schemas(app.openapi(), (*BODY_MODELS, GroundTruth))
    return app
