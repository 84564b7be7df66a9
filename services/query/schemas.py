"""Request and response models of the HTTP API (pydantic v2), and their wire conversions.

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

Memory = Literal["stm", "ltm", "fused"]
"""stm: recent evidence (decays); ltm: promoted, multi-view evidence; fused: both combined."""

TEXT_PATTERN = r"\S"
"""At least one character that is not white space."""

HEATMAP_DECIMALS = 6

Coordinate = Annotated[float, Field(ge=-wire.MAX_COORD_M, le=wire.MAX_COORD_M,
                                    allow_inf_nan=False)]
QueryText = Annotated[str, Field(min_length=1, max_length=wire.MAX_TEXT_CHARS,
                                 pattern=TEXT_PATTERN,
                                 description="What to look for, in words (1..1000 characters, "
                                             "not only white space).",
                                 examples=["a chair"])]


def _integral(value: object) -> object:
    """JSON Schema counts 5.0 as an integer; strict validation would refuse it."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


TopK = Annotated[int, Field(ge=1, le=wire.MAX_TOP_K, description="How many targets, best first."),
                 BeforeValidator(_integral)]


class Region(BaseModel):
    """An axis-aligned box of the map, in map metres."""

    model_config = ConfigDict(extra="forbid", strict=True)

    x_min_m: Coordinate
    y_min_m: Coordinate
    x_max_m: Coordinate
    y_max_m: Coordinate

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


class TargetModel(BaseModel):
    """A place to go: a cell centre, its score (cosine x coherence) and its confidence."""

    x_m: float
    y_m: float
    score: float
    confidence: float = Field(ge=0.0, le=1.0)
    memory: Memory


class HeatmapModel(BaseModel):
    """Scores on a grid over the scored cells; null where the map has nothing."""

    origin_m: tuple[float, float] = Field(description="Lower-left corner of cell (0, 0).")
    resolution_m: float = Field(gt=0)
    width: int = Field(ge=1, description="Columns (x).")
    height: int = Field(ge=1, description="Rows (y); row 0 is the lowest y (south).")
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


class QueryResponse(BaseModel):
    """The answer to a question: targets best first, and the heatmap when asked for."""

    memory: Memory
    targets: list[TargetModel]
    heatmap: HeatmapModel | None = Field(
        description="null when not asked for, or when no cell was scored.")
    cells_scored: int = Field(ge=0)
    map_stamp_s: float | None = Field(
        description="Sensor time of the map's last update; null while the map is empty.")

    @classmethod
    def from_wire(cls, reply: wire.ScoreReply) -> QueryResponse:
        return cls(
            memory=reply.memory,  # type: ignore[arg-type]
            targets=[TargetModel(x_m=t.x_m, y_m=t.y_m, score=t.score, confidence=t.confidence,
                                 memory=t.memory)  # type: ignore[arg-type]
                     for t in reply.targets],
            heatmap=None if reply.heatmap is None else HeatmapModel.from_wire(reply.heatmap),
            cells_scored=reply.cells_scored, map_stamp_s=reply.map_stamp_s)


class RoverModel(BaseModel):
    rover_id: str
    frames_fused: int = Field(ge=0)
    last_stamp_s: float | None = Field(description="null before the rover's first frame.")
    placed: bool = Field(True, description="false while the rover has no map <- odom (no "
                                            "configuration, no correction yet): its evidence "
                                            "is kept but answers no query.")
    submaps: int = Field(1, ge=0, description="Its submaps not yet settled.")


class MapResponse(BaseModel):
    """What the map holds."""

    extent: Region | None = Field(description="Bounding box of every placed cell; null when "
                                              "the map has none.")
    cells: dict[str, int] = Field(description="Stored cells per memory (summed over rovers).")
    rovers: list[RoverModel]
    last_update_s: float | None
    model_id: str | None = Field(description="The embedding model the map was built with.")
    dim: int | None

    @classmethod
    def from_wire(cls, stats: wire.MapStats) -> MapResponse:
        return cls(
            extent=None if stats.extent_m is None else Region.from_box(stats.extent_m),
            cells=dict(stats.cells),
            rovers=[RoverModel(rover_id=r.rover_id, frames_fused=r.frames_fused,
                               last_stamp_s=r.last_stamp_s, placed=r.placed,
                               submaps=r.submaps) for r in stats.rovers],
            last_update_s=stats.last_update_s, model_id=stats.model_id, dim=stats.dim)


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
