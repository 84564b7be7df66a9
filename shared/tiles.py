"""The multi-scale tile layout: which image rectangle each tile embedding describes.

Both the encoder (which crops the tiles) and the mapper (which looks up, for every depth sample,
the tiles that hold it) use this one definition, and tile embedding messages carry it, so the two
sides can never disagree about a tile's pixels.

Tiles are numbered scale by scale (coarse first), row-major within a scale. Tile `i` of a scale
with `cols` columns over an image `width` pixels wide spans pixels
[ceil(i * width / cols), ceil((i + 1) * width / cols)); pixel u lies in column
floor(u * cols / width).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from crossmaps.shared.config import TileScale, TilingConfig


@dataclass(frozen=True)
class TileLayout:
    """A tiling of one image size: the scales, in order, and the image they cover."""

    width: int
    height: int
    scales: tuple[TileScale, ...]

    @classmethod
    def from_config(cls, tiling: TilingConfig, width: int, height: int) -> TileLayout:
        return cls(width=width, height=height, scales=(tiling.coarse, tiling.fine))

    @property
    def tile_count(self) -> int:
        return sum(s.count for s in self.scales)

    def scale_offsets(self) -> list[int]:
        """Index of the first tile of each scale."""
        offsets, total = [], 0
        for scale in self.scales:
            offsets.append(total)
            total += scale.count
        return offsets

    def boxes(self) -> NDArray[np.int32]:
        """Pixel boxes (x0, y0, x1, y1), exclusive ends, of every tile in order (T x 4)."""
        out = []
        for scale in self.scales:
            xs = _edges(self.width, scale.cols)
            ys = _edges(self.height, scale.rows)
            for r in range(scale.rows):
                for c in range(scale.cols):
                    out.append((xs[c], ys[r], xs[c + 1], ys[r + 1]))
        return np.asarray(out, np.int32).reshape(-1, 4)

    def tiles_of_pixels(self, u_px: NDArray[np.integer],
                        v_px: NDArray[np.integer]) -> NDArray[np.int64]:
        """For each pixel, the index of the tile that holds it at each scale (N x scales)."""
        u = np.asarray(u_px, np.int64)
        v = np.asarray(v_px, np.int64)
        columns = []
        for offset, scale in zip(self.scale_offsets(), self.scales, strict=True):
            col = (u * scale.cols) // self.width
            row = (v * scale.rows) // self.height
            columns.append(offset + row * scale.cols + col)
        return np.stack(columns, axis=1)


def _edges(length: int, parts: int) -> list[int]:
    return [-(-i * length // parts) for i in range(parts + 1)]
