"""Request and response models of the HTTP API (pydantic v2), and their wire conversions.

What the API says in the wire's words it says with the wire's own declarations (`shared/wire.py`):
targets and rovers are the wire's records, and memories, texts, coordinates, stamps, counts and
grid sizes are the wire's field types, so the two cannot drift apart. The API's own models cover
what JSON says differently (a region as named bounds, a heatmap as rows of numbers).

Coordinates are map-frame metres (REP 103: x forward/east, y left/north). Heatmap rows follow
nav2's convention: `values[row][col]` is the cell whose lower-left corner is
`origin_m + (col, row) * resolution_m`, so row 0 is the southernmost row (the PNG is flipped so
that north is up). Heatmap values are rounded to 6 decimals; null marks an unobserved cell.
"""

from __future__ import annotations

from typing import Annotated, Literal, Self

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, model_validator

from crossmaps.shared import wire

Memory = wire.Memory

TEXT_PATTERN = r"\S"
"""At least one character that is not white space."""

HEATMAP_DECIMALS = 6

QueryText = Annotated[wire.Text, Field(pattern=TEXT_PATTERN,
                                       description="What to look for, in words (1..1000 "
                                                   "characters, not only white space).",
                                       examples=["a chair"])]


def _integral(value: object) -> object:
    """JSON Schema counts 5.0 as an integer; strict validation would refuse it."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


TopK = Annotated[wire.TopK, Field(description="How many targets, best first."),
                 BeforeValidator(_integral)]


class Region(BaseModel):
    """An axis-aligned box of the map, in map metres."""

    model_config = ConfigDict(extra="forbid", strict=True)

    x_min_m: wire.Coord
    y_min_m: wire.Coord
    x_max_m: wire.Coord
    y_max_m: wire.Coord

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        if not (self.x_min_m < self.x_max_m and self.y_min_m < self.y_max_m):
            raise ValueError("region needs x_min_m < x_max_m and y_min_m < y_max_m")
        return self

    def as_box(self) -> tuple[float, float, float, float]:
        return (self.x_min_m, self.y_min_m, self.x_max_m, self.y_max_m)

    @classmethod
    def from_box(cls, box: tuple[float, ...]) -> Region:
        return cls(x_min_m=box[0], y_min_m=box[1], x_max_m=box[2], y_max_m=box[3])


class QueryRequest(BaseModel):
    """A question about the map."""

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra={
        "examples": [{"text": "a chair", "memory": "ltm", "top_k": 3}]})

    text: QueryText
    memory: Memory = Field("fused", description="Which memory to ask.")
    top_k: TopK = 5
    region: Region | None = Field(None, description="Score only this box; null for the map.")
    include_heatmap: bool = Field(True, description="Answer the heatmap grid too.")

    def to_wire(self) -> wire.TextQueryRequest:
        return wire.TextQueryRequest(
            text=self.text, memory=self.memory, top_k=self.top_k,
            region_m=None if self.region is None else self.region.as_box(),
            include_heatmap=self.include_heatmap)


class HeatmapModel(BaseModel):
    """Scores on a grid over the scored cells; null where the map has nothing."""

    origin_m: tuple[wire.Coord, wire.Coord] = Field(
        description="Lower-left corner of cell (0, 0).")
    resolution_m: wire.Resolution
    width: wire.HeatmapSide = Field(description="Columns (x).")
    height: wire.HeatmapSide = Field(description="Rows (y); row 0 is the lowest y (south).")
    values: list[list[float | None]] = Field(
        description="height rows of width values, row 0 first; null = unobserved.")

    @classmethod
    def from_wire(cls, heat: wire.Heatmap) -> HeatmapModel:
        grid = np.round(heat.array().astype(np.float64), HEATMAP_DECIMALS)
        rows = grid.astype(object)
        rows[np.isnan(grid)] = None
        return cls(origin_m=(heat.origin_m[0], heat.origin_m[1]),
                   resolution_m=heat.resolution_m, width=heat.width, height=heat.height,
                   values=rows.tolist())


class ShardCoverage(BaseModel):
    """Which mapper shards a sharded map's answer holds (`crossmaps query --shards`)."""

    partial: bool = Field(description="Whether some shard's part is missing from the answer "
                                      "(it did not answer before the deadline).")
    shards_answered: list[str]
    missing_shards: list[str]
    missing_regions: list[tuple[int, int]] = Field(
        description="The regions (x, y: squares of region_chunks chunks) that the missing "
                    "shards own, inside the box of the cells that the others hold.")
    gone_shards: list[str] = Field(
        default_factory=list,
        description="Configured shards whose liveliness token is gone: their regions are "
                    "answered by the live shards that took them.")
    taken_regions: list[tuple[int, int]] = Field(
        default_factory=list,
        description="The gone shards' regions inside the box of the answering shards' "
                    "cells: answered by the shard that took each, from only what it fused "
                    "since the owner's token went (short evidence).")
    handover_regions: list[tuple[int, int]] = Field(
        default_factory=list,
        description="Regions whose cells a correction moved from one shard to another and "
                    "whose hand-over is not acknowledged yet: answered without those cells.")


class QueryResponse(BaseModel):
    """The answer to a question: targets best first, and the heatmap when asked for."""

    memory: Memory
    targets: list[wire.Target] = Field(
        description="Places to go, best first: a cell centre, its score (cosine x coherence), "
                    "its confidence and the calibrated probability that it is the thing asked "
                    "for.")
    found: bool = Field(
        description="Whether the best target's probability reaches the calibrated threshold: "
                    "false when nothing like the question was seen.")
    heatmap: HeatmapModel | None = Field(
        description="null when not asked for, or when no cell was scored.")
    cells_scored: wire.Count
    map_stamp_s: wire.Stamp | None = Field(
        description="Sensor time of the map's last update; null while the map is empty.")
    shards: ShardCoverage | None = Field(
        default=None, description="On a map split across mapper shards, which answered; "
                                  "null for one mapper.")

    @classmethod
    def from_wire(cls, reply: wire.ScoreReply,
                  coverage: ShardCoverage | None = None) -> QueryResponse:
        return cls(
            memory=reply.memory, targets=list(reply.targets),
            heatmap=None if reply.heatmap is None else HeatmapModel.from_wire(reply.heatmap),
            cells_scored=reply.cells_scored, map_stamp_s=reply.map_stamp_s, found=reply.found,
            shards=coverage)


class TileSquare(BaseModel):
    """The square that XYZ heatmap tiles split (`/api/v1/heatmap/{z}/{x}/{y}.png`): tile
    (0, 0, 0) is all of it, zoom z has 2^z x 2^z tiles of `tile_px` pixels, x east and y south
    from its north-west corner."""

    origin_m: tuple[wire.Coord, wire.Coord] = Field(
        description="The square's lower-left (south-west) corner, map frame.")
    side_m: float = Field(gt=0, description="The square's side.")
    tile_px: int = Field(gt=0, description="Pixels on a tile's side.")
    max_zoom: int = Field(ge=0, description="The deepest zoom served.")
    cell_zoom: int = Field(ge=0, description="The deepest zoom whose pixel is no finer than "
                                             "a map cell: deeper tiles show each cell as a "
                                             "dot, so draw this one larger instead.")


class MapResponse(BaseModel):
    """What the map holds, and the square its heatmap tiles split."""

    extent: Region | None = Field(description="Bounding box of every placed cell; null when "
                                              "the map has none.")
    cells: dict[wire.CounterName, wire.Count] = Field(
        description="Stored cells per memory (summed over rovers).")
    rovers: list[wire.RoverStats]
    last_update_s: wire.Stamp | None
    model_id: wire.ModelId | None = Field(
        description="The embedding model the map was built with.")
    dim: wire.Dim | None
    tiles: TileSquare

    @classmethod
    def from_wire(cls, stats: wire.MapStats, tiles: TileSquare) -> MapResponse:
        return cls(
            extent=None if stats.extent_m is None else Region.from_box(stats.extent_m),
            cells=dict(stats.cells),
            rovers=list(stats.rovers),
            last_update_s=stats.last_update_s, model_id=stats.model_id, dim=stats.dim,
            tiles=tiles)


class RoverPoseModel(BaseModel):
    """A rover's camera in the map frame at its newest fused frame, and its recent track."""

    rover_id: str
    stamp_s: float = Field(description="Sensor time of the rover's newest fused frame.")
    x_m: float
    y_m: float
    yaw_rad: float = Field(description="Heading about z: 0 along +x, counter-clockwise.")
    trajectory: list[tuple[float, float]] = Field(
        description="Recent camera positions (x, y) in map metres, oldest first, thinned to "
                    "one per 5 cm or 10 degrees; the newest pose is the last.")
    update_age_s: float | None = Field(
        description="Wall seconds since the query service last received a map update from "
                    "this rover; null when it has received none since it started.")


class RoversResponse(BaseModel):
    """Where each rover is and has been (every rover the mapper has fused a frame of)."""

    rovers: list[RoverPoseModel]

    @classmethod
    def from_wire(cls, poses: wire.RoverPoses, ages: dict[str, float]) -> RoversResponse:
        def rounded(points: np.ndarray) -> list[tuple[float, float]]:
            return [(x, y) for x, y in np.round(points.astype(np.float64), 4).tolist()]

        return cls(rovers=[RoverPoseModel(
            rover_id=r.rover_id, stamp_s=r.stamp_s, x_m=r.x_m, y_m=r.y_m, yaw_rad=r.yaw_rad,
            trajectory=rounded(r.points_array()),
            update_age_s=None if r.rover_id not in ages else round(ages[r.rover_id], 3))
            for r in poses.rovers])


class LandmarksResponse(BaseModel):
    """The long-term memory's cells (landmarks) in the map frame."""

    cells: int = Field(ge=0, description="LTM cells in the map (overlaps composed).")
    confidence: HeatmapModel | None = Field(
        description="Their composed confidence in [0, 1] on a grid, null where the LTM holds "
                    "nothing; null while the LTM is empty.")

    @classmethod
    def from_wire(cls, landmarks: wire.Landmarks) -> LandmarksResponse:
        return cls(cells=landmarks.cells, confidence=None if landmarks.confidence is None
                   else HeatmapModel.from_wire(landmarks.confidence))


class HealthResponse(BaseModel):
    status: Literal["ok"] = "ok"


class ReadyResponse(BaseModel):
    ready: bool
    zenoh: bool = Field(description="The Zenoh session is open.")
    mapper: bool = Field(description="The mapper holds its liveliness token.")
    encoder: bool = Field(description="At least one encoder holds its liveliness token.")


class ErrorResponse(BaseModel):
    """Every error but request validation (422, FastAPI's `detail` list)."""

    error: str = Field(description="A short machine-readable code.", examples=["unavailable"])
    detail: str


ViewText = Annotated[wire.Text, Field(pattern=TEXT_PATTERN, examples=["a chair"])]


class ViewCreateRequest(BaseModel):
    """A standing question: the mapper answers it again when the map changes inside its
    region, at most every `min_interval_s`, and pushes the answer when it changed."""

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra={
        "examples": [{"texts": ["a chair"], "memory": "fused", "top_k": 3, "intent": "inspect",
                      "min_interval_s": 1.0}]})

    texts: list[ViewText] = Field([], max_length=wire.MAX_VIEW_TEXTS,
                                  description="What to look for (an explorer's view may ask "
                                              "for none).")
    memory: Memory = "fused"
    top_k: TopK = 5
    region: Region | None = Field(None, description="Answer within this box; null: the map.")
    intent: Literal["inspect", "explore"] = Field(
        "inspect", description="inspect: where each text is; explore: where the map is thin "
                               "(frontiers, low-confidence and single-view cells).")
    min_interval_s: float = Field(1.0, ge=wire.MIN_VIEW_INTERVAL_S,
                                  le=wire.MAX_VIEW_INTERVAL_S,
                                  description="Most one answer per this many seconds.")
    lease_s: float = Field(600.0, ge=wire.MIN_LEASE_S, le=wire.MAX_LEASE_S,
                           description="The view is dropped after this long unused (any use "
                                       "renews it).")

    @model_validator(mode="after")
    def _texts(self) -> Self:
        if self.intent == "inspect" and not self.texts:
            raise ValueError("an inspect view needs at least one text")
        return self

    def to_wire(self) -> wire.ViewRequest:
        return wire.ViewRequest(op="create", spec=wire.ViewSpec(
            texts=tuple(self.texts), memory=self.memory, top_k=self.top_k,
            region_m=None if self.region is None else self.region.as_box(), intent=self.intent,
            min_interval_s=self.min_interval_s, lease_s=self.lease_s))


class ViewResponse(BaseModel):
    """A view: its spec, its lease and its newest answer's number."""

    id: str
    texts: list[str]
    memory: Memory
    top_k: int
    region: Region | None
    intent: Literal["inspect", "explore"]
    min_interval_s: float
    lease_s: float
    expires_in_s: float = Field(description="Seconds left on its lease.")
    seq: int = Field(description="Number of its newest answer (0 before the first).")

    @classmethod
    def from_wire(cls, info: wire.ViewInfo) -> ViewResponse:
        spec = info.spec
        return cls(id=info.view_id, texts=list(spec.texts), memory=spec.memory,
                   top_k=spec.top_k,
                   region=None if spec.region_m is None else Region.from_box(spec.region_m),
                   intent=spec.intent, min_interval_s=spec.min_interval_s,
                   lease_s=spec.lease_s, expires_in_s=round(info.expires_in_s, 3),
                   seq=info.seq)


class ViewsResponse(BaseModel):
    views: list[ViewResponse]
