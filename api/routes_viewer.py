"""``GET /viewer``: the web viewer served by the service itself (trajectory, keyframes and
landmarks in 3D with three.js, live from the events stream, a 2D fallback without WebGL; DESIGN.md,
"Layers": api/ holds the viewer assets).

The page (``viewer/index.html``) and its static files live under :data:`VIEWER_DIR`; third-party files are
vendored under ``viewer/vendor/`` (no CDN). Every asset is read once when the router is built and served
from memory, so ``GET /viewer/assets/{path}`` can only ever answer a file of that listing: a path with
``..``, a backslash or an absolute part never reaches the file system. Responses carry a strong ``ETag``
(304 on ``If-None-Match``), ``Cache-Control`` (``no-cache``: revalidate, except for the versioned
``vendor/<name>-<version>/`` folders, which are immutable), ``X-Content-Type-Options: nosniff`` and
gzip when the client accepts it. The page gets a Content-Security-Policy that allows only this origin plus
the hash of its inline import map.

The viewer lives at the root, not under ``/v1`` (which :func:`api.app.create_app` gives its routers):
mount it with :func:`mount_viewer`. Its routes are left out of the OpenAPI document (a page, not the
JSON API). The page needs no API key; the /v1 requests it makes send the key the user enters.
"""

from __future__ import annotations

import base64
import gzip
import hashlib
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Annotated, Final, Literal

from fastapi import APIRouter, FastAPI, Query, Request
from fastapi.responses import Response

from api.problems import ApiError
from api.schemas import ID_PATTERN

VIEWER_DIR: Final = Path(__file__).resolve().parent / "viewer"
PAGE_PATH: Final = "/viewer"
ASSETS_PATH: Final = "/viewer/assets"
INDEX: Final = "index.html"
MAX_ASSET_BYTES: Final = 1 << 20  # the repository's file limit (DESIGN.md, "Tests and benchmarks")
GZIP_MIN_BYTES: Final = 1024

#: Content types by suffix (RFC 9239 for JavaScript); a file named LICENSE is text/plain.
CONTENT_TYPES: Final[Mapping[str, str]] = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".mjs": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".json": "application/json",
    ".md": "text/markdown; charset=utf-8",
    ".txt": "text/plain; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".ico": "image/x-icon",
}
_COMPRESSIBLE: Final = ("text/", "application/json", "image/svg+xml")
_NO_CACHE: Final = "no-cache"  # store, but revalidate each time (a 304 costs no body)
_IMMUTABLE: Final = "public, max-age=31536000, immutable"
_VERSIONED: Final = re.compile(r"^vendor/[A-Za-z0-9_.-]+-\d+(\.\d+)+/")
_IMPORT_MAP: Final = re.compile(r'<script type="importmap">(.*?)</script>', re.DOTALL)


class ViewerError(Exception):
    """The viewer's asset folder cannot be served (missing page, unknown file type, oversized file)."""


@dataclass(frozen=True)
class Asset:
    """One file served from memory: its bytes (and gzip form), content type, ETag and cache policy."""

    path: str
    body: bytes
    gzipped: bytes | None
    content_type: str
    etag: str
    cache_control: str


def content_type_of(path: str) -> str:
    """The Content-Type of a viewer file, by suffix; :class:`ViewerError` for a type not served."""
    p = PurePosixPath(path)
    if p.name == "LICENSE":
        return "text/plain; charset=utf-8"
    try:
        return CONTENT_TYPES[p.suffix.lower()]
    except KeyError:
        raise ViewerError(
            f"viewer file {path!r}: suffix {p.suffix or '(none)'!r} is not one of {sorted(CONTENT_TYPES)}"
        ) from None


def _asset(path: str, body: bytes) -> Asset:
    ctype = content_type_of(path)
    digest = hashlib.sha256(body).hexdigest()[:32]
    compress = ctype.startswith(_COMPRESSIBLE) and len(body) >= GZIP_MIN_BYTES
    return Asset(
        path=path,
        body=body,
        # mtime=0: the same bytes give the same gzip stream (and ETag) on every start
        gzipped=gzip.compress(body, compresslevel=6, mtime=0) if compress else None,
        content_type=ctype,
        etag=f'"{digest}"',
        cache_control=_IMMUTABLE if _VERSIONED.match(path) else _NO_CACHE,
    )


def load_assets(root: Path = VIEWER_DIR) -> dict[str, Asset]:
    """Every regular file under ``root`` (hidden files and ``__pycache__`` skipped), by relative POSIX path.

    Symbolic links that lead outside ``root``, files over :data:`MAX_ASSET_BYTES` and unknown file types
    raise :class:`ViewerError`; so does a folder without ``index.html``."""
    base = root.resolve()
    if not (base / INDEX).is_file():
        raise ViewerError(f"viewer folder {root} has no {INDEX}")
    out: dict[str, Asset] = {}
    for f in sorted(base.rglob("*")):
        rel = f.relative_to(base)
        if any(part.startswith(".") or part == "__pycache__" for part in rel.parts) or f.is_dir():
            continue
        if not f.resolve().is_relative_to(base):
            raise ViewerError(f"viewer file {rel.as_posix()!r} links outside {root}")
        if not f.is_file():
            raise ViewerError(f"viewer file {rel.as_posix()!r} is not a regular file")
        size = f.stat().st_size
        if size > MAX_ASSET_BYTES:
            raise ViewerError(
                f"viewer file {rel.as_posix()!r} is {size} bytes, over the limit of {MAX_ASSET_BYTES}"
            )
        out[rel.as_posix()] = _asset(rel.as_posix(), f.read_bytes())
    return out


def page_csp(index_html: bytes) -> str:
    """Content-Security-Policy of the page: this origin only, plus the sha256 of each inline import map."""
    hashes = [
        "'sha256-" + base64.b64encode(hashlib.sha256(m.encode("utf-8")).digest()).decode("ascii") + "'"
        for m in _IMPORT_MAP.findall(index_html.decode("utf-8"))
    ]
    return "; ".join(
        [
            "default-src 'none'",
            " ".join(["script-src 'self'", *hashes]),
            "style-src 'self'",
            "img-src 'self' data:",
            "connect-src 'self'",
            "base-uri 'none'",
            "form-action 'self'",
            "frame-ancestors 'none'",
        ]
    )


def _accepts_gzip(header: str | None) -> bool:
    """RFC 9110 12.5.3: gzip (or ``*``) listed with a non-zero q value."""
    if not header:
        return False
    best: dict[str, float] = {}
    for item in header.split(","):
        name, _, params = item.strip().partition(";")
        q = 1.0
        for param in params.split(";"):
            k, _, v = param.strip().partition("=")
            if k.strip().lower() == "q":
                try:
                    q = float(v)
                except ValueError:
                    q = 0.0
        best[name.strip().lower()] = q
    return best.get("gzip", best.get("*", 0.0)) > 0.0


def _etag_matches(if_none_match: str | None, etag: str) -> bool:
    """RFC 9110 13.1.2: weak comparison against a list of entity tags, or ``*``."""
    if not if_none_match:
        return False
    if if_none_match.strip() == "*":
        return True
    tags = {t.strip().removeprefix("W/") for t in if_none_match.split(",")}
    return etag in tags


def _serve(asset: Asset, request: Request, extra: Mapping[str, str] | None = None) -> Response:
    gz = asset.gzipped is not None and _accepts_gzip(request.headers.get("accept-encoding"))
    etag = asset.etag[:-1] + '-gz"' if gz else asset.etag  # a different representation, a different tag
    headers = {
        "ETag": etag,
        "Cache-Control": asset.cache_control,
        "X-Content-Type-Options": "nosniff",
        **(extra or {}),
    }
    if asset.gzipped is not None:
        headers["Vary"] = "Accept-Encoding"
    if _etag_matches(request.headers.get("if-none-match"), etag):
        return Response(status_code=304, headers=headers)
    if gz:
        headers["Content-Encoding"] = "gzip"
    body = asset.gzipped if gz and asset.gzipped is not None else asset.body
    return Response(body, media_type=asset.content_type, headers=headers)


def viewer_router(root: Path = VIEWER_DIR) -> APIRouter:
    """``GET /viewer`` (the page) and ``GET /viewer/assets/{path}`` (its files), served from ``root``.

    Mount it at the application root (:func:`mount_viewer`); the page calls the API under ``/v1``
    relative to its own location."""
    assets = load_assets(root)
    index = assets.pop(INDEX)
    page_headers = {"Content-Security-Policy": page_csp(index.body), "Referrer-Policy": "no-referrer"}
    router = APIRouter(tags=["viewer"], include_in_schema=False)

    # HEAD as well as GET: load balancers and `curl -I` probe with it (same headers, no body)
    @router.api_route(PAGE_PATH, methods=["GET", "HEAD"], summary="The web viewer")
    async def viewer_page(
        request: Request,
        session: Annotated[
            str | None, Query(pattern=ID_PATTERN, description="session to show; omitted: pick one")
        ] = None,
        limit: Annotated[
            int | None, Query(ge=1, le=1_000_000, description="at most this many landmarks")
        ] = None,
        renderer: Annotated[
            Literal["auto", "2d"] | None, Query(description="2d: the top view even when WebGL works")
        ] = None,
    ) -> Response:
        # The page reads its query itself; it is validated here so that a bad value is a 422 problem
        # naming it rather than a page that fails later.
        return _serve(index, request, page_headers)

    @router.api_route(
        ASSETS_PATH + "/{path:path}", methods=["GET", "HEAD"], summary="A static file of the web viewer"
    )
    async def viewer_asset(path: str, request: Request) -> Response:
        asset = assets.get(path)
        if asset is None:
            raise ApiError.not_found(f"{ASSETS_PATH}/{path} is not a file of the viewer")
        return _serve(asset, request)

    return router


def mount_viewer(app: FastAPI, root: Path = VIEWER_DIR) -> None:
    """Add the viewer's routes to ``app`` at its root (``/viewer``, ``/viewer/assets/...``)."""
    app.include_router(viewer_router(root))
