"""The FastAPI dependencies of the /v1 routes: the app's shared state and the caller (FastAPI, "Bigger
Applications - Multiple Files": module-level routers whose routes declare what they need).

``State`` is the app's :class:`~api.state.ServiceState` (``request.app.state.service``, set by
``build_service_app``): the settings, the store, the frame store, the counters and the session hooks.
``Caller`` is the authenticated, rate-limited principal of the request (``api.auth``: 401, then 429); a
route that lists it in ``dependencies`` and takes it as a parameter authenticates once (FastAPI caches a
dependency per request).
"""

from typing import Annotated

from fastapi import Depends, Request, Security

from api.auth import api_key_scheme
from api.state import ServiceState
from slam_service.service.keys import Principal


def service_state(request: Request) -> ServiceState:
    """The app's shared state (``build_service_app`` sets ``app.state.service``)."""
    state: ServiceState = request.app.state.service
    return state


async def current_principal(
    request: Request, api_key: Annotated[str | None, Security(api_key_scheme)] = None
) -> Principal:
    """The principal of the request: its ``X-API-Key`` checked by the key ring (failures limited per
    client address), then one token of its rate-limit bucket spent."""
    return await service_state(request).principal(request, api_key)


State = Annotated[ServiceState, Depends(service_state)]
Caller = Annotated[Principal, Depends(current_principal)]
