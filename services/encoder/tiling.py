"""Whole frames -> the model-ready tensor of every tile, in one vectorised step.

The encoder embeds every tile of a `TileLayout` (160 of them for the default 8x4 + 16x8 layout).
Instead of open_clip's per-image PIL preprocessing, called 160 times a frame, the tiles of one
shape are gathered with a single index operation and resized with a single `interpolate` call,
for all frames at once, on whatever device the frames are on.

Resampling follows PIL (what open_clip's preprocessing uses): `antialias=True` interpolation in
pixel-value space, clamped to [0, 255], then the model's mean/std normalisation. On the CPU the
resampling runs on uint8 (PyTorch's vectorised uint8 path: resizing the 160 tiles of a 640x480
frame took 9 ms against 100 ms in float32 on a 2-core machine, with PIL's rounding); elsewhere
it runs on float32.

Tiles are rarely square (a fine tile of a 640x480 frame is 40x60 px) while CLIP wants SxS. Three
answers, selectable with `TileFit`:

- `squash`: resize the whole tile to SxS, ignoring its aspect ratio.
- `pad`: letterbox: resize the long side to S, centre, fill the rest with the mean colour.
- `crop`: resize the short side to S and centre-crop, which is what open_clip's preprocessing
  (Resize(S) + CenterCrop(S)) would do to a tile.

The default is `squash`. `fit_coverage` measures the three on a layout. For 640x480 and the default
layout every tile is 2:3 (40x60 fine, 80x120 coarse), and at S = 224:

- crop keeps 67% of each tile's pixels: the mapper would attribute the embedding to a third of
  the tile (a 10 px band at the top and bottom of a fine tile) that the model never saw;
- pad keeps every pixel but fills only 67% of the input: the tile gets 149 of 224 columns and
  a third of ViT-L/14's 256 patch tokens see flat grey;
- squash keeps every pixel and fills the whole input, at a 1.5x horizontal stretch that is the
  same for every tile of the layout.

Coverage is what the map relies on (every depth pixel takes the embedding of the tiles that hold
it), and the tiles are already upsampled 2-6x, so input resolution is the scarce resource: squash
wastes neither. Whether the stretch or the grey bars cost more zero-shot accuracy cannot be
measured without pretrained weights; `crossmaps eval` with real weights can settle it, and `pad`
stays available for layouts with extreme aspect ratios.
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch.nn import functional

from crossmaps.shared.tiles import TileLayout

logger = logging.getLogger(__name__)


class TilingError(ValueError):
    """Frames that do not match the layout, or an impossible tiling request."""


class TileFit(enum.StrEnum):
    """How a non-square tile becomes the model's square input (see the module docstring)."""

    SQUASH = "squash"
    PAD = "pad"
    CROP = "crop"


DEFAULT_TILE_FIT = TileFit.SQUASH

_INTERPOLATIONS = ("bilinear", "bicubic")


@dataclass(frozen=True)
class ModelInput:
    """What a vision tower expects: an S x S image, normalised with its own mean and std.

    `mean` and `std` are per RGB channel on the [0, 1] scale, as open_clip's preprocess config
    gives them; `interpolation` is "bilinear" or "bicubic".
    """

    size_px: int
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    interpolation: str = "bicubic"

    def __post_init__(self) -> None:
        if self.size_px < 1:
            raise TilingError(f"model input size must be >= 1 px, got {self.size_px}")
        if len(self.mean) != 3 or len(self.std) != 3:
            raise TilingError("mean and std need one value per RGB channel")
        if min(self.std) <= 0.0:
            raise TilingError(f"std must be positive, got {self.std}")
        if self.interpolation not in _INTERPOLATIONS:
            raise TilingError(f"interpolation must be one of {_INTERPOLATIONS}, "
                              f"got {self.interpolation!r}")


@dataclass(frozen=True)
class _TileGroup:
    """Tiles whose source crop and target rectangle have the same shape: one interpolate call."""

    tiles: torch.Tensor
    """(G,) tile indices in layout order."""
    tile_range: tuple[int, int] | None
    """(first, end) when the tiles are consecutive, so placing them is a slice copy."""
    pixels: torch.Tensor
    """(G * src_h * src_w,) flat pixel indices (v * width + u) to read, tile by tile, row-major."""
    src_h: int
    src_w: int
    target_h: int
    target_w: int
    offset_y: int
    offset_x: int


@dataclass(frozen=True)
class _Placement:
    """Where one tile's pixels come from and where they land in the S x S input."""

    src: tuple[int, int, int, int]
    """(x0, y0, x1, y1) of the image region read, exclusive ends."""
    dst: tuple[int, int, int, int]
    """(x0, y0, x1, y1) of the model-input region written, exclusive ends."""


def _placements(layout: TileLayout, size_px: int, fit: TileFit) -> list[_Placement]:
    out = []
    for x0, y0, x1, y1 in layout.boxes().tolist():
        w, h = x1 - x0, y1 - y0
        if fit is TileFit.SQUASH:
            out.append(_Placement((x0, y0, x1, y1), (0, 0, size_px, size_px)))
        elif fit is TileFit.CROP:
            side = min(w, h)
            cx0, cy0 = x0 + (w - side) // 2, y0 + (h - side) // 2
            out.append(_Placement((cx0, cy0, cx0 + side, cy0 + side), (0, 0, size_px, size_px)))
        else:
            scale = size_px / max(w, h)
            tw = max(1, min(size_px, round(w * scale)))
            th = max(1, min(size_px, round(h * scale)))
            ox, oy = (size_px - tw) // 2, (size_px - th) // 2
            out.append(_Placement((x0, y0, x1, y1), (ox, oy, ox + tw, oy + th)))
    return out


def fit_coverage(layout: TileLayout, size_px: int, fit: TileFit | str) -> dict[str, float]:
    """How much of each tile reaches the model, and how much of the model input it fills.

    Returns `tile_pixels_kept` (mean fraction of a tile's pixels that are read), `input_filled`
    (mean fraction of the S x S input that carries tile content) and `max_aspect_stretch`
    (largest ratio between the horizontal and vertical scale factors; 1.0 = undistorted).
    """
    fit = TileFit(fit)
    kept, filled, stretch = [], [], []
    for place, box in zip(_placements(layout, size_px, fit), layout.boxes().tolist(),
                          strict=True):
        sx0, sy0, sx1, sy1 = place.src
        dx0, dy0, dx1, dy1 = place.dst
        kept.append((sx1 - sx0) * (sy1 - sy0) / ((box[2] - box[0]) * (box[3] - box[1])))
        filled.append((dx1 - dx0) * (dy1 - dy0) / size_px**2)
        scale_x, scale_y = (dx1 - dx0) / (sx1 - sx0), (dy1 - dy0) / (sy1 - sy0)
        stretch.append(max(scale_x, scale_y) / min(scale_x, scale_y))
    return {"tile_pixels_kept": float(np.mean(kept)), "input_filled": float(np.mean(filled)),
            "max_aspect_stretch": float(np.max(stretch))}


class FrameTiler:
    """Crops, resizes and normalises every tile of a layout, for many frames per call.

    The geometry (which pixels feed which tile) is computed once per tiler; a call is a handful
    of tensor operations whatever the tile count: one gather and one `interpolate` per distinct
    tile shape (one or two per scale).
    """

    def __init__(self, layout: TileLayout, model_input: ModelInput,
                 fit: TileFit | str = DEFAULT_TILE_FIT,
                 device: torch.device | str = "cpu",
                 resample_dtype: torch.dtype | None = None) -> None:
        """`resample_dtype` None picks uint8 on the CPU and float32 elsewhere (see module doc)."""
        self.layout = layout
        self.model_input = model_input
        self.fit = TileFit(fit)
        self.device = torch.device(device)
        if resample_dtype is None:
            resample_dtype = torch.uint8 if self.device.type == "cpu" else torch.float32
        if resample_dtype not in (torch.uint8, torch.float32):
            raise TilingError(f"resample_dtype must be uint8 or float32, got {resample_dtype}")
        self.resample_dtype = resample_dtype
        self._groups = self._build_groups()
        mean = torch.tensor(model_input.mean, dtype=torch.float32, device=self.device)
        std = torch.tensor(model_input.std, dtype=torch.float32, device=self.device)
        # normalised = pixel * scale + bias, with pixel on [0, 255]
        self._scale = (1.0 / (255.0 * std)).view(1, 3, 1, 1)
        self._bias = (-mean / std).view(1, 3, 1, 1)
        # The letterbox colour is the model's mean, which normalises to 0.
        self._pad_value = mean * 255.0

    def _build_groups(self) -> list[_TileGroup]:
        by_shape: dict[tuple[int, ...], list[tuple[int, _Placement]]] = {}
        placements = _placements(self.layout, self.model_input.size_px, self.fit)
        for index, place in enumerate(placements):
            sx0, sy0, sx1, sy1 = place.src
            dx0, dy0, dx1, dy1 = place.dst
            key = (sy1 - sy0, sx1 - sx0, dy1 - dy0, dx1 - dx0, dy0, dx0)
            by_shape.setdefault(key, []).append((index, place))
        groups = []
        for (src_h, src_w, th, tw, oy, ox), members in by_shape.items():
            y0 = torch.tensor([p.src[1] for _, p in members], dtype=torch.long)
            x0 = torch.tensor([p.src[0] for _, p in members], dtype=torch.long)
            rows = y0[:, None, None] + torch.arange(src_h)[None, :, None]
            cols = x0[:, None, None] + torch.arange(src_w)[None, None, :]
            tiles = [i for i, _ in members]
            consecutive = tiles == list(range(tiles[0], tiles[0] + len(tiles)))
            groups.append(_TileGroup(
                tiles=torch.tensor(tiles, dtype=torch.long, device=self.device),
                tile_range=(tiles[0], tiles[0] + len(tiles)) if consecutive else None,
                pixels=(rows * self.layout.width + cols).flatten().to(self.device),
                src_h=src_h, src_w=src_w, target_h=th, target_w=tw, offset_y=oy, offset_x=ox))
        logger.debug("tiler %dx%d, %d tiles, fit %s: %d shape groups", self.layout.width,
                     self.layout.height, self.layout.tile_count, self.fit, len(groups))
        return groups

    def frames_to_tensor(self, frames: Sequence[NDArray[np.uint8]] | torch.Tensor) -> torch.Tensor:
        """Stack H x W x 3 uint8 RGB frames into an (N, H, W, 3) uint8 tensor on the device."""
        if isinstance(frames, torch.Tensor):
            batch = frames
        else:
            if len(frames) == 0:
                raise TilingError("no frames to tile")
            for frame in frames:
                self._check_frame_shape(np.shape(frame), getattr(frame, "dtype", None))
            batch = torch.from_numpy(np.ascontiguousarray(np.stack(frames)))
        if batch.dtype != torch.uint8 or batch.ndim != 4:
            raise TilingError(f"frames must be (N, H, W, 3) uint8, got {tuple(batch.shape)} "
                              f"{batch.dtype}")
        self._check_frame_shape(tuple(batch.shape[1:]), np.uint8)
        return batch.to(self.device, non_blocking=True)

    def _check_frame_shape(self, shape: tuple[int, ...], dtype: object) -> None:
        expected = (self.layout.height, self.layout.width, 3)
        if tuple(shape) != expected or dtype != np.uint8:
            raise TilingError(f"frame must be {expected} uint8 RGB for this layout, "
                              f"got {tuple(shape)} {dtype}")

    def __call__(self, frames: Sequence[NDArray[np.uint8]] | torch.Tensor) -> torch.Tensor:
        """(N * T, 3, S, S) float32 normalised tiles, frame-major then layout order."""
        batch = self.frames_to_tensor(frames)
        n, s, t = batch.shape[0], self.model_input.size_px, self.layout.tile_count
        if self.resample_dtype == torch.float32:
            batch = batch.to(torch.float32)
        pixels = batch.view(n, self.layout.height * self.layout.width, 3)
        out = torch.empty((n, t, 3, s, s), dtype=torch.float32, device=self.device)
        if self.fit is TileFit.PAD:
            out.copy_(self._pad_value.view(1, 1, 3, 1, 1).expand_as(out))
        for group in self._groups:
            g = group.tiles.numel()
            crops = pixels.index_select(1, group.pixels)
            crops = crops.view(n * g, group.src_h, group.src_w, 3).permute(0, 3, 1, 2)
            resized = functional.interpolate(
                crops, size=(group.target_h, group.target_w),
                mode=self.model_input.interpolation, align_corners=False, antialias=True)
            if self.resample_dtype == torch.float32:
                resized = resized.clamp_(0.0, 255.0)
            resized = resized.view(n, g, 3, group.target_h, group.target_w)
            rows = slice(group.offset_y, group.offset_y + group.target_h)
            cols = slice(group.offset_x, group.offset_x + group.target_w)
            if group.tile_range is not None:
                # A slice assignment converts to float32 and leaves channels-last in one pass.
                out[:, slice(*group.tile_range), :, rows, cols] = resized
            else:
                out[:, group.tiles, :, rows, cols] = resized.to(torch.float32)
        out = out.view(n * t, 3, s, s)
        return out.mul_(self._scale).add_(self._bias)
