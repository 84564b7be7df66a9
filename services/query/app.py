"""The query service's HTTP application: `create_app(settings)`.

The lifespan opens the Zenoh session (in the background: `/healthz` answers at once, `/readyz`
says when the upstream services are there) and closes it. A small ASGI guard in front of every
route checks the optional bearer token (constant-time; every route but `/healthz`) and refuses
oversized bodies before they are read. The OpenAPI document states both.

Browsers cannot send a bearer header for a page load, so the guard also takes the token as the
password of HTTP Basic credentials (any user name): a 401 offers both schemes, the browser asks
for it once and sends it with every request of the page.
"""

from __future__ import annotations

import base64
import binascii
import hmac
import importlib.metadata
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import anyio
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Receive, Scope, Send

from crossmaps.services.query.config import QuerySettings, load_token
from crossmaps.services.query.metrics import QueryMetrics
from crossmaps.services.query.node import QueryService, UpstreamError
from crossmaps.services.query.routes import api, ops
from crossmaps.shared.wire import MEMORIES

logger = logging.getLogger(__name__)

OPEN_PATHS = frozenset({"/healthz"})
QUERY_PATHS = frozenset({"/api/v1/query", "/api/v1/heatmap.png"})
TILE_PATH = "/api/v1/heatmap/"
"""Every XYZ tile's path starts so (`/api/v1/heatmap/{z}/{x}/{y}.png`)."""
REALM = 'realm="crossmaps"'
_BODY_METHODS = frozenset({"POST", "PUT", "PATCH"})
HTTP_ERROR_CODES = {400: "bad_request", 404: "not_found", 405: "method_not_allowed"}


def _authorized(header: str | None, token: str) -> bool:
    """Whether an Authorization header carries the token (Bearer, or Basic with the token as
    the password), compared in constant time."""
    if not header:
        return False
    scheme, _, value = header.partition(" ")
    value = value.strip()
    if scheme.lower() == "basic":
        try:
            decoded = base64.b64decode(value, validate=True).decode("utf-8")
        except (binascii.Error, UnicodeDecodeError):
            return False
        value = decoded.partition(":")[2]
    elif scheme.lower() != "bearer":
        return False
    return hmac.compare_digest(value.encode("utf-8", "surrogateescape"), token.encode("utf-8"))


class Guard:
    """ASGI middleware: the token on every route but `OPEN_PATHS`, and the body size limit."""

    def __init__(self, app: ASGIApp, token: str | None, max_body_bytes: int) -> None:
        self.app, self.token, self.max_body_bytes = app, token, max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        if (self.token is not None and scope["path"] not in OPEN_PATHS
                and not _authorized(headers.get("authorization"), self.token)):
            response = JSONResponse({"error": "unauthorized",
                                     "detail": "a bearer token is required"}, status_code=401)
            response.headers.append("WWW-Authenticate", f"Bearer {REALM}")
            response.headers.append("WWW-Authenticate", f'Basic {REALM}, charset="UTF-8"')
            await response(scope, receive, send)
            return
        length = headers.get("content-length")
        refusal = None
        if length is not None:
            if not length.isdigit():
                refusal = (400, "bad_request", "Content-Length is not a number")
            elif int(length) > self.max_body_bytes:
                refusal = (413, "too_large", f"request bodies are limited to "
                                             f"{self.max_body_bytes} bytes")
        elif "chunked" in headers.get("transfer-encoding", "") \
                and scope["method"] in _BODY_METHODS:
            refusal = (411, "length_required", "send Content-Length with the body")
        if refusal is not None:
            status, code, detail = refusal
            await JSONResponse({"error": code, "detail": detail},
                               status_code=status)(scope, receive, send)
            return
        await self.app(scope, receive, send)


def _document(app: FastAPI, token_required: bool) -> dict[str, Any]:
    """The OpenAPI document, with the token's security scheme when one is configured."""
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, description=app.description,
                         routes=app.routes, tags=app.openapi_tags)
    if token_required:
        components = schema.setdefault("components", {})
        components.setdefault("securitySchemes", {}).update({
            "bearer": {"type": "http", "scheme": "bearer",
                       "description": "The token of the service's --token-file."},
            "basic": {"type": "http", "scheme": "basic",
                      "description": "Any user name, the token as the password (browsers)."},
        })
        schema["security"] = [{"bearer": []}, {"basic": []}]
        unauthorized = {"description": "Missing or wrong token.", "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/ErrorResponse"}}}}
        for path, operations in schema.get("paths", {}).items():
            for operation in operations.values():
                if path in OPEN_PATHS:
                    operation["security"] = []
                else:
                    operation.setdefault("responses", {})["401"] = unauthorized
    app.openapi_schema = schema
    return schema


def create_app(settings: QuerySettings) -> FastAPI:
    """The HTTP API of the query service (the Zenoh session opens when the app starts)."""
    token = load_token(settings.token_file) if settings.token_file else None
    metrics = QueryMetrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.limiter = anyio.CapacityLimiter(settings.upstream_concurrency)
        service = app.state.service = QueryService(settings, metrics).start()
        try:
            yield
        finally:
            await anyio.to_thread.run_sync(service.close)

    app = FastAPI(
        title="CrossMaps query service", version=importlib.metadata.version("crossmaps"),
        description="Ask a rover fleet's shared semantic map where things are, in words. "
                    "Coordinates are map-frame metres; heatmap row 0 is the lowest y.",
        lifespan=lifespan, docs_url=None, redoc_url=None,
        openapi_tags=[
            {"name": "query", "description": "Questions in words, answered by the map."},
            {"name": "map", "description": "What the map holds."},
            {"name": "views", "description": "Standing questions, answered again and pushed "
                                             "when the answer changes."},
            {"name": "ops", "description": "Health, readiness and metrics."},
            {"name": "page", "description": "The browser page."},
        ])
    app.include_router(api)
    app.include_router(ops)
    app.add_middleware(Guard, token=token, max_body_bytes=settings.max_body_bytes)
    app.openapi = lambda: _document(app, token is not None)  # type: ignore[method-assign]

    @app.exception_handler(UpstreamError)
    async def upstream_failed(request: Request, exc: UpstreamError) -> JSONResponse:
        return JSONResponse({"error": f"upstream_{exc.kind}", "detail": str(exc)},
                            status_code=exc.status)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        # Routing and body-parsing errors (400, 404, 405) in the shape of every other error.
        code = HTTP_ERROR_CODES.get(exc.status_code, "http_error")
        return JSONResponse({"error": code, "detail": str(exc.detail)},
                            status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        if request.url.path in QUERY_PATHS or request.url.path.startswith(TILE_PATH):
            metrics.queries.labels(_memory_of(request, exc), "http", "422").inc()
        # FastAPI's shape (HTTPValidationError) without the echoed input, which may be large
        # or hold characters that cannot be encoded.
        errors = [{"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")),
                   "type": str(e.get("type", ""))} for e in exc.errors()]
        return JSONResponse({"detail": errors}, status_code=422)

    return app


def _memory_of(request: Request, exc: RequestValidationError) -> str:
    """The request's memory for the metrics label when it is a valid one, else "invalid"."""
    body = exc.body if isinstance(exc.body, dict) else {}
    memory = body.get("memory", request.query_params.get("memory", "fused"))
    return memory if memory in MEMORIES else "invalid"
