"""A heatmap on a grid of its own (XYZ tiles, coarse overviews): each pixel the best heat of
the cells whose centres fall in it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from crossmaps.services.mapper.scoring import CellScores, pooled_heatmap
from crossmaps.services.query.tiles import TileError, tile_grid
from crossmaps.shared import wire


def _scores(cells: list[tuple[int, int]], heat: list[float], resolution_m: float) -> CellScores:
    n = len(cells)
    values = np.asarray(heat, np.float32)
    return CellScores(cells=np.asarray(cells, np.int64).reshape(n, 2), cosine=values,
                      coherence=np.ones(n, np.float32), confidence=np.ones(n, np.float32),
                      heat=values, rank=values, resolution_m=resolution_m)


def _pooled_reference(scores: CellScores, origin_m: tuple[float, float], cell_m: float,
                      width: int, height: int) -> np.ndarray:
    """The rule, cell by cell."""
    out = [[math.nan] * width for _ in range(height)]
    for (cx, cy), h in zip(scores.cells.tolist(), scores.heat.tolist(), strict=True):
        x = (cx + 0.5) * scores.resolution_m
        y = (cy + 0.5) * scores.resolution_m
        column = math.floor((x - origin_m[0]) / cell_m)
        row = math.floor((y - origin_m[1]) / cell_m)
        if 0 <= column < width and 0 <= row < height and not math.isnan(h):
            out[row][column] = h if math.isnan(out[row][column]) else max(out[row][column], h)
    return np.asarray(out, np.float32)


def test_a_pixel_holds_the_best_heat_of_its_cells() -> None:
    # 0.1 m cells on 0.2 m pixels from (0, 0): cells (0,0), (1,0), (1,1) share pixel (0, 0);
    # cell (2, 0)'s centre (0.25, 0.05) is in pixel column 1; cell (-1, 0) is outside.
    scores = _scores([(0, 0), (1, 0), (1, 1), (2, 0), (-1, 0)], [0.2, 0.7, 0.4, 0.3, 0.9], 0.1)
    heat = pooled_heatmap(scores, (0.0, 0.0), 0.2, 2, 2)
    assert heat.origin_m == (0.0, 0.0) and heat.resolution_m == 0.2
    np.testing.assert_array_equal(heat.values, np.array([[0.7, 0.3], [np.nan, np.nan]],
                                                        np.float32))


def test_an_empty_map_gives_an_empty_grid() -> None:
    heat = pooled_heatmap(_scores([], [], 0.1), (5.0, 5.0), 1.0, 3, 2)
    assert heat.values.shape == (2, 3) and np.isnan(heat.values).all()


@pytest.mark.parametrize("seed", range(5))
def test_pooling_matches_the_plain_rule(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 2000
    cells = rng.integers(-60, 60, size=(n, 2))
    heat = rng.normal(size=n).astype(np.float32)
    heat[rng.random(n) < 0.05] = np.nan
    scores = _scores([tuple(c) for c in cells.tolist()], heat.tolist(), 0.1)
    origin = (float(rng.uniform(-5, 0)), float(rng.uniform(-5, 0)))
    cell_m = float(rng.choice([0.1, 0.25, 0.4, 1.3]))
    width, height = int(rng.integers(1, 40)), int(rng.integers(1, 40))
    np.testing.assert_array_equal(pooled_heatmap(scores, origin, cell_m, width, height).values,
                                  _pooled_reference(scores, origin, cell_m, width, height))


def test_xyz_tiles_split_the_square_from_its_north_west_corner() -> None:
    origin, side = (-204.8, -204.8), 409.6
    whole = tile_grid(0, 0, 0, origin, side)
    assert (whole.origin_m, whole.cell_m, whole.width) == ((-204.8, -204.8), 1.6, 256)
    north_east = tile_grid(1, 1, 0, origin, side)  # y counts south: row 0 is the north half
    assert north_east.origin_m == (0.0, 0.0) and north_east.box_m() == (0.0, 0.0, 204.8, 204.8)
    south_west = tile_grid(1, 0, 1, origin, side)
    assert south_west.box_m() == (-204.8, -204.8, 0.0, 0.0)
    assert tile_grid(4, 8, 7, origin, side).box_m() == pytest.approx((0.0, 0.0, 25.6, 25.6))
    for bad in ((1, 2, 0), (1, 0, -1), (23, 0, 0)):
        with pytest.raises(TileError):
            tile_grid(*bad, origin, side)


def test_a_grid_larger_than_a_heatmap_may_be_is_refused() -> None:
    with pytest.raises(wire.WireError, match="more than"):
        wire.HeatmapGrid(origin_m=(0.0, 0.0), cell_m=1.0, width=4096, height=4096)
    with pytest.raises(wire.WireError):
        wire.HeatmapGrid(origin_m=(0.0, 0.0), cell_m=0.0, width=4, height=4)
