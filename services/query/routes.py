"""HTTP routes: the API under /api/v1, the operations endpoints, and the page at /.

Every upstream call (a blocking Zenoh `get`) runs on a worker thread under one capacity limiter,
so any number of clients may ask at once while the event loop stays free. The PNG is rendered on
a worker thread too.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Callable
from importlib import resources
from typing import Annotated, Any, TypeVar

import anyio
import cv2
import numpy as np
from fastapi import APIRouter, Depends, Path, Query, Request
from fastapi.responses import HTMLResponse, JSONResponse, Response, StreamingResponse
from numpy.typing import NDArray

from crossmaps.services.query.node import QueryService
from crossmaps.services.query.schemas import (
    ErrorResponse,
    HealthResponse,
    LandmarksResponse,
    MapResponse,
    Memory,
    QueryRequest,
    QueryResponse,
    QueryText,
    ReadyResponse,
    RoversResponse,
    ShardCoverage,
    TileSquare,
    ViewCreateRequest,
    ViewResponse,
    ViewsResponse,
)
from crossmaps.services.query.tiles import MAX_ZOOM, TILE_PX, TileError, cell_zoom, tile_grid
from crossmaps.services.query.views import event_text
from crossmaps.shared import wire

T = TypeVar("T")

PAGE_HTML = resources.files("crossmaps.services.query").joinpath("page.html")
PAGE_POLICY = ("default-src 'self'; img-src 'self' blob: data:; style-src 'self' 'unsafe-inline'; "
               "script-src 'self'; frame-ancestors 'none'")
STATIC = resources.files("crossmaps.services.query").joinpath("static")
STATIC_TYPES = {".js": "text/javascript", ".css": "text/css", ".svg": "image/svg+xml"}
"""The page's files (`static/`): plain ES modules, a style sheet and the icon; no build step."""
MAX_PNG_PIXELS = 4096 * 4096
LEGEND_PX = 44
LEGEND_MIN_WIDTH_PX = 280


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
    "X-Heatmap-Resolution-M": {"description": "metres per pixel (cell size / scale)", **_HEADER},
    "X-Heatmap-Scale-Px": {"description": "pixels per cell side", **_HEADER},
    "X-Heatmap-Legend-Px": {"description": "height of the legend strip under the map (0: none)",
                            **_HEADER},
    "X-Heatmap-Min": {"description": "score drawn as the first colour", **_HEADER},
    "X-Heatmap-Max": {"description": "score drawn as the last colour", **_HEADER},
}

BODY_ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorResponse, "description": "A body that is not JSON text."},
    411: {"model": ErrorResponse, "description": "A body without Content-Length."},
    413: {"model": ErrorResponse, "description": "Request body too large."}}

api = APIRouter(prefix="/api/v1")
ops = APIRouter()


@api.post(
    "/query", response_model=QueryResponse, tags=["query"], summary="Ask where something is",
    responses={**UPSTREAM_ERRORS, **BODY_ERRORS})
async def post_query(body: QueryRequest, service: ServiceDep, limiter: LimiterDep) -> Response:
    """Embed the text (through an encoder, cached) and score it against one memory of the map
    (on the mapper): the best `top_k` distinct places, and the heatmap grid."""
    reply, fanned = await in_thread(limiter, service.query_coverage, body.to_wire())
    coverage = None if fanned is None else ShardCoverage(
        partial=fanned.partial, shards_answered=list(fanned.shards_answered),
        missing_shards=list(fanned.missing_shards),
        missing_regions=[tuple(r) for r in fanned.missing_regions],
        gone_shards=list(fanned.gone_shards),
        taken_regions=[tuple(r) for r in fanned.taken_regions],
        handover_regions=[tuple(r) for r in fanned.handover_regions])
    answer = QueryResponse.from_wire(reply, coverage)
    return Response(answer.model_dump_json(), media_type="application/json")


def render_heatmap_png(heat: wire.Heatmap, scale: int = 1, legend: bool = False,
                       value_range: tuple[float, float] | None = None
                       ) -> tuple[bytes, float, float]:
    """(RGBA PNG, min, max): viridis from the lowest to the highest observed score (or over
    `value_range`, clipped, so that tiles side by side share one scale), alpha 0 where
    unobserved, rows flipped so that north (+y) is up, `scale` pixels per cell side; with
    `legend`, a colour bar with its numbers in a strip under the map (the map keeps the top-left
    corner: an image narrower than the strip is padded on the right, transparent). Min and
    max are NaN when nothing is observed (a transparent image)."""
    values = heat.array()
    observed = ~np.isnan(values)
    if value_range is not None:
        lo, hi = value_range
    elif observed.any():
        lo, hi = float(np.min(values[observed])), float(np.max(values[observed]))
    else:
        lo = hi = float("nan")
    span = hi - lo
    with np.errstate(invalid="ignore"):
        unit = np.clip((values - lo) / span, 0.0, 1.0) if span > 0 else np.full_like(values, 0.5)
    scaled: NDArray[np.float32] = np.where(observed, unit, 0.0).astype(np.float32)
    levels = np.rint(scaled * 255.0).astype(np.uint8)
    bgra = cv2.cvtColor(cv2.applyColorMap(levels, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2BGRA)
    bgra[..., 3] = np.where(observed, 255, 0).astype(np.uint8)
    image = np.ascontiguousarray(bgra[::-1])
    if scale > 1:
        image = np.repeat(np.repeat(image, scale, axis=0), scale, axis=1)
    if legend:
        image = _with_legend(image, lo, hi)
    ok, png = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError("OpenCV could not encode the heatmap")
    return png.tobytes(), lo, hi


def _with_legend(image: NDArray[np.uint8], lo: float, hi: float) -> NDArray[np.uint8]:
    """The BGRA map with a strip under it: the viridis bar from `lo` to `hi` and 5 numbers."""
    width = max(image.shape[1], LEGEND_MIN_WIDTH_PX)
    out = np.zeros((image.shape[0] + LEGEND_PX, width, 4), np.uint8)
    out[:image.shape[0], :image.shape[1]] = image
    strip = out[image.shape[0]:]
    strip[:] = (30, 26, 24, 255)
    left, right = 12, width - 12
    ramp = np.rint(np.linspace(0, 255, right - left)).astype(np.uint8)[None, :]
    bar = cv2.applyColorMap(np.repeat(ramp, 12, axis=0), cv2.COLORMAP_VIRIDIS)
    strip[6:18, left:right, :3] = bar
    font = cv2.FONT_HERSHEY_SIMPLEX
    for i in range(5):
        x = left + round(i * (right - left - 1) / 4)
        strip[18:22, x] = (230, 230, 230, 255)
        label = f"{lo + i * (hi - lo) / 4:.3g}"
        (text_w, _), _ = cv2.getTextSize(label, font, 0.4, 1)
        at = min(max(0, x - text_w // 2), width - text_w)
        cv2.putText(strip, label, (at, 36), font, 0.4, (230, 230, 230, 255), 1, cv2.LINE_AA)
    strip[..., 3] = 255  # anti-aliased text blends the alpha channel too
    return out


@api.get(
    "/heatmap.png", tags=["query"], summary="The heatmap of a question as an image",
    response_class=Response,
    responses={**UPSTREAM_ERRORS,
               200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}},
                     "description": "RGBA PNG, `scale` x `scale` pixels per map cell, north "
                                    "(+y) up: image row 0 is the grid's last (northernmost) "
                                    "row. Viridis from the lowest to the highest score; "
                                    "transparent where unobserved. With `legend`, a colour bar "
                                    "with numbers in a strip under the map.",
                     "headers": HEATMAP_HEADERS},
               400: {"model": ErrorResponse, "description": "An image too large at this "
                                                            "scale."},
               404: {"model": ErrorResponse, "description": "No cell of this memory is "
                                                            "observed yet."}})
async def get_heatmap_png(
        text: Annotated[QueryText, Query()], service: ServiceDep, limiter: LimiterDep,
        memory: Annotated[Memory, Query()] = "fused",
        scale: Annotated[int, Query(ge=1, le=32, description="pixels per cell side")] = 1,
        legend: Annotated[bool, Query(description="a colour bar with numbers under the "
                                                  "map")] = False) -> Response:
    request = wire.TextQueryRequest(text=text, memory=memory, top_k=1, include_heatmap=True)
    reply = await in_thread(limiter, service.query, request)
    if reply.heatmap is None:
        return JSONResponse(ErrorResponse(error="empty", detail=f"no {memory} cell is observed "
                                          "yet").model_dump(), status_code=404)
    heat = reply.heatmap
    pixels = heat.width * heat.height * scale * scale
    if pixels > MAX_PNG_PIXELS:
        return JSONResponse(ErrorResponse(
            error="bad_request", detail=f"scale {scale} makes a {heat.width * scale} x "
            f"{heat.height * scale} image; at most {MAX_PNG_PIXELS} pixels").model_dump(),
            status_code=400)
    png, lo, hi = await in_thread(limiter, render_heatmap_png, heat, scale, legend)
    return Response(png, media_type="image/png", headers={
        "X-Heatmap-Origin-M": f"{heat.origin_m[0]!r},{heat.origin_m[1]!r}",
        "X-Heatmap-Resolution-M": repr(heat.resolution_m / scale),
        "X-Heatmap-Scale-Px": str(scale),
        "X-Heatmap-Legend-Px": str(LEGEND_PX if legend else 0),
        "X-Heatmap-Min": repr(lo), "X-Heatmap-Max": repr(hi)})


@api.get(
    "/heatmap/{z}/{x}/{y}.png", tags=["query"], summary="A heatmap tile (XYZ) as an image",
    response_class=Response,
    responses={**UPSTREAM_ERRORS,
               200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}},
                     "description": f"RGBA PNG of {TILE_PX} x {TILE_PX} pixels, north up, each "
                                    "pixel the best score of the map cells under it; "
                                    "transparent where nothing is observed. Tile (0, 0, 0) "
                                    "is the square `tile_world_*` of the service's settings; "
                                    "x grows east and y south, as web maps count.",
                     "headers": HEATMAP_HEADERS},
               404: {"model": ErrorResponse, "description": "No such tile: x or y outside "
                                                            "the 2^z tiles of zoom z."}})
async def get_heatmap_tile(
        z: Annotated[int, Path(ge=0, le=MAX_ZOOM)], x: Annotated[int, Path(ge=0)],
        y: Annotated[int, Path(ge=0)], text: Annotated[QueryText, Query()],
        service: ServiceDep, limiter: LimiterDep,
        memory: Annotated[Memory, Query()] = "fused",
        vmin: Annotated[float | None, Query(
            ge=-1e6, le=1e6, description="the score drawn darkest (default: the tile's "
                                         "lowest)")] = None,
        vspan: Annotated[float | None, Query(
            gt=0, le=1e6, description="the scores from vmin to vmin + vspan span the colours "
                                      "(default: up to the tile's highest)")] = None,
) -> Response:
    settings = service.settings
    try:
        grid = tile_grid(z, x, y, settings.tile_world_origin_m, settings.tile_world_side_m)
    except TileError as exc:
        return JSONResponse(ErrorResponse(error="not_found", detail=str(exc)).model_dump(),
                            status_code=404)
    request = wire.TextQueryRequest(text=text, memory=memory, top_k=1, include_heatmap=True,
                                    heatmap_grid=grid)
    reply = await in_thread(limiter, service.query, request)
    heat = reply.heatmap or wire.Heatmap.build(
        grid.origin_m, grid.cell_m, np.full((grid.height, grid.width), np.nan, np.float32))
    value_range = None
    if vmin is not None or vspan is not None:
        observed = heat.array()[~np.isnan(heat.array())]
        low = vmin if vmin is not None else float(observed.min()) if observed.size else 0.0
        high = (low + vspan if vspan is not None
                else float(observed.max()) if observed.size else low)
        value_range = (low, high)
    png, lo, hi = await in_thread(limiter, render_heatmap_png, heat, 1, False, value_range)
    return Response(png, media_type="image/png", headers={
        "X-Heatmap-Origin-M": f"{heat.origin_m[0]!r},{heat.origin_m[1]!r}",
        "X-Heatmap-Resolution-M": repr(heat.resolution_m), "X-Heatmap-Scale-Px": "1",
        "X-Heatmap-Legend-Px": "0", "X-Heatmap-Min": repr(lo), "X-Heatmap-Max": repr(hi)})


@api.get("/map", response_model=MapResponse, tags=["map"], summary="What the map holds",
         responses=UPSTREAM_ERRORS)
async def get_map(service: ServiceDep, limiter: LimiterDep) -> MapResponse:
    """Extent, cells per memory, the rovers seen (frames fused each), the last update, and
    the square that the heatmap's XYZ tiles split (so that a client places them)."""
    settings = service.settings
    tiles = TileSquare(origin_m=settings.tile_world_origin_m,
                       side_m=settings.tile_world_side_m, tile_px=TILE_PX, max_zoom=MAX_ZOOM,
                       cell_zoom=cell_zoom(settings.tile_world_side_m, settings.tile_cell_m))
    return MapResponse.from_wire(await in_thread(limiter, service.stats), tiles)


@api.get("/rovers", response_model=RoversResponse, tags=["map"],
         summary="Where the rovers are and have been", responses=UPSTREAM_ERRORS)
async def get_rovers(service: ServiceDep, limiter: LimiterDep,
                     points: Annotated[int, Query(ge=1, le=wire.MAX_TRACK_POINTS,
                                                  description="most track points per "
                                                              "rover")] = 500
                     ) -> RoversResponse:
    """Each rover's camera position and heading at its newest fused frame, in the map frame
    (through its current map <- odom, so a correction moves the track too), its recent
    track, and how long ago its last map update arrived."""
    poses = await in_thread(limiter, service.poses, points)
    return RoversResponse.from_wire(poses, service.update_ages())


@api.get("/landmarks", response_model=LandmarksResponse, tags=["map"],
         summary="The long-term memory's landmarks", responses=UPSTREAM_ERRORS)
async def get_landmarks(service: ServiceDep, limiter: LimiterDep) -> LandmarksResponse:
    """The cells promoted to the LTM (confident, coherent, seen from several sides), in the map
    frame, with their confidence."""
    return LandmarksResponse.from_wire(await in_thread(limiter, service.landmarks))


VIEW_RESPONSES: dict[int | str, dict[str, Any]] = {
    **UPSTREAM_ERRORS,
    404: {"model": ErrorResponse, "description": "No such view (deleted, or its lease ran "
                                                 "out)."}}


def _no_view(view_id: str) -> JSONResponse:
    return JSONResponse(ErrorResponse(error="not_found", detail=f"no view {view_id!r:.80}")
                        .model_dump(), status_code=404)


def _view_request(op: str, view_id: str) -> wire.ViewRequest:
    return wire.ViewRequest(op=op, view_id=view_id)  # type: ignore[arg-type]


ViewIdPath = Annotated[str, Path(pattern=r"^[A-Za-z0-9_-]{1,64}$",
                                 description="The view's id (as POST answered it).")]


@api.post("/views", response_model=ViewResponse, status_code=201, tags=["views"],
          summary="Ask a standing question",
          responses={**UPSTREAM_ERRORS, **BODY_ERRORS,
                     422: {"description": "A bad spec, with the reason."}})
async def post_view(body: ViewCreateRequest, service: ServiceDep,
                    limiter: LimiterDep) -> JSONResponse:
    """A view: the mapper answers its texts again whenever the map changes inside its region
    (at most every `min_interval_s`) and pushes the answer when it changed; follow it at
    `/api/v1/views/{id}/events`. It lives until deleted or until its lease runs out (any use
    renews it), across restarts of the query service and of the mapper."""
    reply = await in_thread(limiter, service.views, body.to_wire())
    return JSONResponse(ViewResponse.from_wire(reply.views[0]).model_dump(), status_code=201)


@api.get("/views", response_model=ViewsResponse, tags=["views"], summary="Every view",
         responses=UPSTREAM_ERRORS)
async def get_views(service: ServiceDep, limiter: LimiterDep) -> ViewsResponse:
    """Every view the mapper keeps (their leases renewed)."""
    reply = await in_thread(limiter, service.views, wire.ViewRequest(op="list"))
    return ViewsResponse(views=[ViewResponse.from_wire(v) for v in reply.views])


@api.get("/views/{view_id}", response_model=ViewResponse, tags=["views"], summary="A view",
         responses=VIEW_RESPONSES)
async def get_view(view_id: ViewIdPath, service: ServiceDep, limiter: LimiterDep) -> Response:
    """A view's spec, its lease (renewed) and its newest answer's number."""
    reply = await in_thread(limiter, service.views, _view_request("get", view_id))
    if not reply.views:
        return _no_view(view_id)
    return JSONResponse(ViewResponse.from_wire(reply.views[0]).model_dump())


@api.delete("/views/{view_id}", status_code=204, tags=["views"], summary="Drop a view",
            response_class=Response, responses=VIEW_RESPONSES)
async def delete_view(view_id: ViewIdPath, service: ServiceDep, limiter: LimiterDep
                      ) -> Response:
    reply = await in_thread(limiter, service.views, _view_request("delete", view_id))
    return Response(status_code=204) if reply.views else _no_view(view_id)


@api.get("/views/{view_id}/events", tags=["views"], summary="Follow a view's answers",
         response_class=StreamingResponse, responses={
             **VIEW_RESPONSES,
             200: {"content": {"text/event-stream": {"schema": {"type": "string"}}},
                   "description": "Server-sent events: each `event: answer`, `id: <seq>`, "
                                  "`data: {\"view\", \"seq\", \"stamp_s\", \"answers\": "
                                  "[{\"text\", \"targets\": [{\"x_m\", \"y_m\", \"score\", "
                                  "\"confidence\"}]}]}` (an explorer's view adds `explore`: "
                                  "its targets with their reasons). The current answer comes "
                                  "first, at once; `Last-Event-ID` resumes after that answer; "
                                  "a comment keeps the stream alive when nothing changes."}})
async def view_events(view_id: ViewIdPath, request: Request, service: ServiceDep,
                      limiter: LimiterDep) -> Response:
    """A view's answers as they change, as server-sent events. An answer is a state, not a
    log: a resumed or slow client gets the newest answer, not every one it missed."""
    reply = await in_thread(limiter, service.views, _view_request("get", view_id))
    if not reply.views:
        return _no_view(view_id)
    info = reply.views[0]
    header = request.headers.get("last-event-id", "")
    resume = int(header) if header.isdigit() and len(header) < 19 else 0
    session = service.session()
    listener = service.feeds.follow(session, view_id, asyncio.get_running_loop())
    keepalive_s = service.settings.events_keepalive_s
    renew_s = info.spec.lease_s / 3

    async def stream() -> AsyncIterator[str]:
        sent, renewed = resume, time.monotonic()
        try:
            yield "retry: 1000\n\n"
            while True:
                try:
                    answer = await asyncio.wait_for(listener.queue.get(),
                                                    min(keepalive_s, renew_s))
                except TimeoutError:
                    yield ": keep-alive\n\n"
                else:
                    if answer.seq > sent:
                        sent = answer.seq
                        yield event_text(answer, info.spec.intent)
                if time.monotonic() - renewed >= renew_s:  # a followed view stays alive
                    renewed = time.monotonic()
                    await in_thread(limiter, service.views, _view_request("get", view_id))
        finally:
            service.feeds.leave(view_id, listener)

    return StreamingResponse(stream(), media_type="text/event-stream", headers={
        "Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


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
    """The live map: rovers and their tracks, landmarks, a question's heatmap and targets."""
    return HTMLResponse(PAGE_HTML.read_text(encoding="utf-8"), headers={
        "Content-Security-Policy": PAGE_POLICY, "Cache-Control": "no-cache"})


@ops.get("/static/{name}", tags=["page"], summary="The page's scripts, style and icon",
         response_class=Response, responses={404: {"model": ErrorResponse}})
async def static_file(name: str) -> Response:
    """A file of the page (`static/`): only names listed there, nothing below it."""
    suffix = name[name.rfind("."):] if "." in name else ""
    target = STATIC.joinpath(name)
    if "/" in name or name.startswith(".") or suffix not in STATIC_TYPES or not target.is_file():
        return JSONResponse(ErrorResponse(error="not_found", detail=f"no file {name!r:.80}")
                            .model_dump(), status_code=404)
    return Response(target.read_bytes(), media_type=STATIC_TYPES[suffix],
                    headers={"Cache-Control": "no-cache"})


@ops.get("/favicon.ico", tags=["page"], summary="The page's icon", response_class=Response)
async def favicon() -> Response:
    return Response(STATIC.joinpath("favicon.svg").read_bytes(), media_type="image/svg+xml",
                    headers={"Cache-Control": "max-age=86400"})
