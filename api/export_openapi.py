"""Print the service's OpenAPI document (the schema is checked in as ``api/openapi.json``).

    python -m api.export_openapi > api/openapi.json

``tests/api/test_openapi_drift.py`` fails when the app's schema differs from the checked-in file.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from fastapi import APIRouter

from api.routers import SERVICE_ROUTERS
from api.service_app import build_service_app
from api.settings import Settings

REGENERATE = ".venv/bin/python -m api.export_openapi > api/openapi.json"
#: The routers ``slam-service serve`` mounts besides build_service_app's own (sessions, frames, samples).
ROUTERS: tuple[APIRouter, ...] = SERVICE_ROUTERS


def openapi_document() -> dict[str, Any]:
    """The OpenAPI document of the service app (building it touches no file; the document does not
    depend on the settings' values)."""
    return build_service_app(Settings(data_dir=Path("data")), routers=ROUTERS).openapi()


def dumps(document: dict[str, Any]) -> str:
    """The checked-in text form: 2-space indent, keys in FastAPI's order, trailing newline."""
    return json.dumps(document, indent=2, ensure_ascii=False) + "\n"


def main() -> None:
    sys.stdout.write(dumps(openapi_document()))


if __name__ == "__main__":
    main()
