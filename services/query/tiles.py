"""XYZ heatmap tiles, the web-map convention: tile (z, x, y) is one of 2^z x 2^z squares that
split a fixed square of the map frame (`QuerySettings.tile_world_*`), x growing east and y
growing south from the north-west corner, each `TILE_PX` pixels on a side. A tile's pixels
hold the best heat of the map cells under them (`wire.HeatmapGrid`), so every zoom shows
every peak, and no answer carries one value per cell of a big map."""

from __future__ import annotations

import math

from crossmaps.shared import wire

TILE_PX = 256
MAX_ZOOM = 22
"""At z = 22 a pixel of the default square is under a micrometre: deeper is never useful."""


def cell_zoom(side_m: float, cell_m: float) -> int:
    """The deepest zoom whose pixel (side_m / (TILE_PX 2^z)) is no finer than a map cell, so
    that every pixel over observed ground holds a cell's centre: floor(log2(side_m / (TILE_PX
    cell_m))), in [0, MAX_ZOOM]."""
    return max(0, min(MAX_ZOOM, math.floor(math.log2(side_m / (TILE_PX * cell_m)) + 1e-9)))


class TileError(ValueError):
    """A tile address outside the square's tiling."""


def tile_grid(z: int, x: int, y: int, origin_m: tuple[float, float],
              side_m: float) -> wire.HeatmapGrid:
    """The grid of tile (z, x, y) of the square at `origin_m` (lower-left) of side `side_m`."""
    if not 0 <= z <= MAX_ZOOM:
        raise TileError(f"zoom {z} outside [0, {MAX_ZOOM}]")
    count = 1 << z
    if not (0 <= x < count and 0 <= y < count):
        raise TileError(f"tile ({x}, {y}) outside the {count} x {count} tiles of zoom {z}")
    tile_m = side_m / count
    south_m = origin_m[1] + side_m - (y + 1) * tile_m
    return wire.HeatmapGrid(origin_m=(origin_m[0] + x * tile_m, south_m),
                            cell_m=tile_m / TILE_PX, width=TILE_PX, height=TILE_PX)
