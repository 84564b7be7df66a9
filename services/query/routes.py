"""HTTP routes: the API under /api/v1, the operations endpoints, and the page at /.

Every upstream call (a blocking Zenoh `get`) runs on a worker thread under one capacity limiter,
so any number of clients may ask at once while the event loop stays free. The PNG is rendered on
a worker thread too.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib import resources
from typing import Annotated, Any, TypeVar

import anyio
import cv2
import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import HTMLResponse, JSONResponse, Response
from numpy.typing import NDArray

from crossmaps.services.query.node import QueryService
from crossmaps.services.query.schemas import (
    ErrorResponse,
    HealthResponse,
    MapResponse,
    Memory,
    QueryRequest,
    QueryResponse,
    QueryText,
    ReadyResponse,
)
from crossmaps.shared import wire

T = TypeVar("T")

PAGE_HTML = resources.files("crossmaps.services.query").joinpath("page.html")
PAGE_POLICY = ("default-src 'self'; img-src 'self' blob: data:; style-src 'self' 'unsafe-inline'; "
               "script-src 'self' 'unsafe-inline'; frame-ancestors 'none'")


# Dependencies are coroutines: FastAPI runs a plain function dependency on a worker thread,
# two thread hops per request for an attribute lookup.
async def get_service(request: Request) -> QueryService:
    return request.app.state.service


async def get_limiter(request: Request) -> anyio.CapacityLimiter:
    return request.app.state.limiter


ServiceDep = Annotated[QueryService, Depends(get_service)]
LimiterDep = Annotated[anyio.CapacityLimiter, Depends(get_limiter)]


async def in_thread(limiter: anyio.CapacityLimiter, func: Callable[..., T], *args: Any) -> T:
    return await anyio.to_thread.run_sync(func, *args, limiter=limiter)


UPSTREAM_ERRORS: dict[int | str, dict[str, Any]] = {
    502: {"model": ErrorResponse, "description": "An upstream service answered with an error."},
    503: {"model": ErrorResponse,
          "description": "No Zenoh session yet, or no encoder or mapper on the network."},
    504: {"model": ErrorResponse, "description": "The encoder or the mapper did not answer in "
                                                 "time."},
}

_HEADER = {"schema": {"type": "string"}}
HEATMAP_HEADERS = {
    "X-Heatmap-Origin-M": {"description": "x,y of the lower-left corner of the grid, metres",
                           **_HEADER},
    "X-Heatmap-Resolution-M": {"description": "metres per pixel", **_HEADER},
    "X-Heatmap-Min": {"description": "score drawn as the first colour", **_HEADER},
    "X-Heatmap-Max": {"description": "score drawn as the last colour", **_HEADER},
}

api = APIRouter(prefix="/api/v1")
ops = APIRouter()


@api.post(
    "/query", response_model=QueryResponse, tags=["query"], summary="Ask where something is",
    responses={**UPSTREAM_ERRORS,
               400: {"model": ErrorResponse, "description": "A body that is not JSON text."},
               411: {"model": ErrorResponse, "description": "A body without Content-Length."},
               413: {"model": ErrorResponse, "description": "Request body too large."}})
async def post_query(body: QueryRequest, service: ServiceDep, limiter: LimiterDep) -> Response:
    """Embed the text (through an encoder, cached) and score it against one memory of the map
    (on the mapper): the best `top_k` distinct places, and the heatmap grid."""
    reply = await in_thread(limiter, service.query, body.to_wire())
    answer = QueryResponse.from_wire(reply)
    return Response(answer.model_dump_json(), media_type="application/json")


def render_heatmap_png(heat: wire.Heatmap) -> tuple[bytes, float, float]:
    """(RGBA PNG, min, max): viridis from the lowest to the highest observed score, alpha 0
    where unobserved, rows flipped so that north (+y) is up."""
    values = heat.array()
    observed = ~np.isnan(values)
    lo = float(np.min(values[observed]))
    hi = float(np.max(values[observed]))
    span = hi - lo
    scaled: NDArray[np.float32] = np.where(observed, (values - lo) / span if span > 0 else 0.5,
                                           0.0).astype(np.float32)
    levels = np.rint(scaled * 255.0).astype(np.uint8)
    bgra = cv2.cvtColor(cv2.applyColorMap(levels, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2BGRA)
    bgra[..., 3] = np.where(observed, 255, 0).astype(np.uint8)
    ok, png = cv2.imencode(".png", np.ascontiguousarray(bgra[::-1]))
    if not ok:
        raise RuntimeError("OpenCV could not encode the heatmap")
    return png.tobytes(), lo, hi


@api.get(
    "/heatmap.png", tags=["query"], summary="The heatmap of a question as an image",
    response_class=Response,
    responses={**UPSTREAM_ERRORS,
               200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}},
                     "description": "RGBA PNG, one pixel per map cell, north (+y) up: image "
                                    "row 0 is the grid's last (northernmost) row. Viridis from "
                                    "the lowest to the highest score; transparent where "
                                    "unobserved.",
                     "headers": HEATMAP_HEADERS},
               404: {"model": ErrorResponse, "description": "No cell of this memory is "
                                                            "observed yet."}})
async def get_heatmap_png(text: Annotated[QueryText, Query()], service: ServiceDep,
                          limiter: LimiterDep,
                          memory: Annotated[Memory, Query()] = "fused") -> Response:
    request = wire.TextQueryRequest(text=text, memory=memory, top_k=1, include_heatmap=True)
    reply = await in_thread(limiter, service.query, request)
    if reply.heatmap is None:
        return JSONResponse(ErrorResponse(error="empty", detail=f"no {memory} cell is observed "
                                          "yet").model_dump(), status_code=404)
    png, lo, hi = await in_thread(limiter, render_heatmap_png, reply.heatmap)
    heat = reply.heatmap
    return Response(png, media_type="image/png", headers={
        "X-Heatmap-Origin-M": f"{heat.origin_m[0]!r},{heat.origin_m[1]!r}",
        "X-Heatmap-Resolution-M": repr(heat.resolution_m),
        "X-Heatmap-Min": repr(lo), "X-Heatmap-Max": repr(hi)})


@api.get("/map", response_model=MapResponse, tags=["map"], summary="What the map holds",
         responses=UPSTREAM_ERRORS)
async def get_map(service: ServiceDep, limiter: LimiterDep) -> MapResponse:
    """Extent, cells per memory, the rovers seen (frames fused each) and the last update."""
    return MapResponse.from_wire(await in_thread(limiter, service.stats))


@ops.get("/healthz", response_model=HealthResponse, tags=["ops"], summary="Liveness")
async def healthz() -> HealthResponse:
    """200 while the process runs; needs no token and touches nothing."""
    return HealthResponse()


@ops.get("/readyz", response_model=ReadyResponse, tags=["ops"], summary="Readiness",
         responses={503: {"model": ReadyResponse, "description": "Not ready yet."}})
async def readyz(service: ServiceDep) -> Response:
    """200 once the Zenoh session is open and the mapper and an encoder are alive, else 503."""
    state = service.readiness()
    ready = all(state.values())
    body = ReadyResponse(ready=ready, **state)
    return JSONResponse(body.model_dump(), status_code=200 if ready else 503)


@ops.get("/metrics", tags=["ops"], summary="Prometheus metrics", response_class=Response,
         responses={200: {"content": {"text/plain": {"schema": {"type": "string"}},
                                      "application/openmetrics-text": {
                                          "schema": {"type": "string"}}},
                          "description": "Prometheus text format 0.0.4, or OpenMetrics when "
                                         "the Accept header asks for it."}})
async def metrics(request: Request, service: ServiceDep) -> Response:
    body, content_type = service.metrics.render(request.headers.get("accept"))
    return Response(body, media_type=content_type)


@ops.get("/", tags=["page"], summary="The map page", response_class=HTMLResponse)
async def page() -> HTMLResponse:
    """A text box, the heatmap over the map, the targets, and an STM/LTM/fused switch."""
    return HTMLResponse(PAGE_HTML.read_text(encoding="utf-8"), headers={
        "Content-Security-Policy": PAGE_POLICY, "Cache-Control": "no-cache"})
