"""The checked-in api/openapi.json is the app's schema (a test fails when it drifts)."""

from __future__ import annotations

import difflib
import json
import subprocess
import sys
from pathlib import Path

import pytest

from api.export_openapi import REGENERATE, dumps, openapi_document

REPO = Path(__file__).resolve().parents[2]
CHECKED_IN = REPO / "api" / "openapi.json"


def test_checked_in_openapi_matches_the_app() -> None:
    expected = dumps(openapi_document())
    actual = CHECKED_IN.read_text(encoding="utf-8") if CHECKED_IN.exists() else ""
    if actual != expected:
        diff = difflib.unified_diff(
            actual.splitlines(),
            expected.splitlines(),
            "api/openapi.json (checked in)",
            "the app's schema",
            lineterm="",
        )
        shown = "\n".join(list(diff)[:80])
        pytest.fail(
            f"api/openapi.json differs from the app's OpenAPI schema; regenerate it with\n    {REGENERATE}\n{shown}"
        )


def test_the_export_script_prints_the_document() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "api.export_openapi"], cwd=REPO, capture_output=True, text=True, check=True
    )
    assert out.stdout == dumps(openapi_document())
    assert json.loads(out.stdout)["openapi"].startswith("3.")
