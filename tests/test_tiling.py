"""Tile geometry and the vectorised tiler: every tile reads exactly its own box."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.nn import functional

from crossmaps.services.encoder.tiling import (
    FrameTiler,
    ModelInput,
    TileFit,
    TilingError,
    fit_coverage,
)
from crossmaps.shared.config import TileScale, TilingConfig
from crossmaps.shared.tiles import TileLayout

# Uneven edges (250 / 3, 130 / 5, ...) give tiles of several shapes, interleaved in layout order.
UNEVEN = TileLayout(250, 130, (TileScale("coarse", 3, 2, 0.6), TileScale("fine", 7, 5, 1.0)))
DEFAULT = TileLayout.from_config(TilingConfig(), 640, 480)
IDENTITY_NORM = ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
OPENAI_NORM = ((0.48145466, 0.4578275, 0.40821073), (0.26862954, 0.26130258, 0.27577711))
RESAMPLE = [torch.uint8, torch.float32]


def coordinate_image(layout: TileLayout) -> np.ndarray:
    """R = column, G = row, B = 0: a pixel's value says where it came from (needs <= 256 px)."""
    assert layout.width <= 256 and layout.height <= 256
    v, u = np.mgrid[0:layout.height, 0:layout.width]
    return np.stack([u, v, np.zeros_like(u)], axis=-1).astype(np.uint8)


def smooth_image(width: int, height: int, seed: int = 0) -> np.ndarray:
    """A random image without pixel-scale noise (where uint8 and float resampling agree)."""
    rng = np.random.default_rng(seed)
    coarse = rng.uniform(0, 255, (1, 3, 6, 8)).astype(np.float32)
    image = functional.interpolate(torch.from_numpy(coarse), size=(height, width),
                                   mode="bilinear", align_corners=False)
    return image[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()


def decode(tiles: torch.Tensor) -> np.ndarray:
    """Identity-normalised tiles back to pixel values: (T, S, S, 3)."""
    return (tiles * 255.0).permute(0, 2, 3, 1).numpy()


@pytest.mark.parametrize("layout", [UNEVEN, DEFAULT])
def test_each_scale_partitions_the_image(layout: TileLayout) -> None:
    boxes = layout.boxes()
    for offset, scale in zip(layout.scale_offsets(), layout.scales, strict=True):
        hits = np.zeros((layout.height, layout.width), int)
        for x0, y0, x1, y1 in boxes[offset:offset + scale.count]:
            assert x1 > x0 and y1 > y0
            hits[y0:y1, x0:x1] += 1
        assert np.all(hits == 1)


@pytest.mark.parametrize("layout", [UNEVEN, DEFAULT])
def test_tiles_of_pixels_agrees_with_boxes(layout: TileLayout) -> None:
    v, u = np.mgrid[0:layout.height, 0:layout.width]
    u, v = u.ravel(), v.ravel()
    tiles = layout.tiles_of_pixels(u, v)
    boxes = layout.boxes()
    for column in range(len(layout.scales)):
        box = boxes[tiles[:, column]]
        assert np.all((box[:, 0] <= u) & (u < box[:, 2]) & (box[:, 1] <= v) & (v < box[:, 3]))


@pytest.mark.parametrize("resample", RESAMPLE)
def test_squash_reads_only_and_all_of_its_box(resample: torch.dtype) -> None:
    mi = ModelInput(48, *IDENTITY_NORM, interpolation="bilinear")
    tiler = FrameTiler(UNEVEN, mi, TileFit.SQUASH, resample_dtype=resample)
    assert len(tiler._groups) > 2, "the uneven layout should need several shape groups"
    pixels = decode(tiler([coordinate_image(UNEVEN)]))
    for k, (x0, y0, x1, y1) in enumerate(UNEVEN.boxes()):
        xs, ys = pixels[k, ..., 0], pixels[k, ..., 1]
        # bilinear weights are convex: nothing outside the box can leak in
        assert xs.min() >= x0 - 1e-3 and xs.max() <= x1 - 1 + 1e-3, k
        assert ys.min() >= y0 - 1e-3 and ys.max() <= y1 - 1 + 1e-3, k
        # and the tile spans its whole box (the edges are reached within a pixel)
        assert xs.min() <= x0 + 1 and xs.max() >= x1 - 2, k
        assert ys.min() <= y0 + 1 and ys.max() >= y1 - 2, k
        assert np.all(pixels[k, ..., 2] == 0)


def test_bicubic_stays_within_a_pixel_of_its_box() -> None:
    tiler = FrameTiler(UNEVEN, ModelInput(48, *IDENTITY_NORM, interpolation="bicubic"))
    pixels = decode(tiler([coordinate_image(UNEVEN)]))
    for k, (x0, y0, x1, y1) in enumerate(UNEVEN.boxes()):
        assert pixels[k, ..., 0].min() >= x0 - 1 and pixels[k, ..., 0].max() <= x1, k
        assert pixels[k, ..., 1].min() >= y0 - 1 and pixels[k, ..., 1].max() <= y1, k


def _per_tile_reference(frame: np.ndarray, layout: TileLayout, mi: ModelInput) -> torch.Tensor:
    """The slow obvious way: crop, resize and normalise one tile at a time (squash)."""
    mean = torch.tensor(mi.mean).view(3, 1, 1)
    std = torch.tensor(mi.std).view(3, 1, 1)
    out = []
    for x0, y0, x1, y1 in layout.boxes():
        crop = torch.from_numpy(frame[y0:y1, x0:x1]).permute(2, 0, 1)[None].float()
        resized = functional.interpolate(crop, size=(mi.size_px, mi.size_px),
                                         mode=mi.interpolation, antialias=True)
        out.append((resized[0].clamp(0, 255) / 255.0 - mean) / std)
    return torch.stack(out)


@pytest.mark.parametrize("interpolation", ["bilinear", "bicubic"])
def test_vectorised_matches_per_tile_reference(interpolation: str) -> None:
    mi = ModelInput(40, *OPENAI_NORM, interpolation=interpolation)
    frame = smooth_image(UNEVEN.width, UNEVEN.height)
    expected = _per_tile_reference(frame, UNEVEN, mi)
    exact = FrameTiler(UNEVEN, mi, resample_dtype=torch.float32)([frame])
    torch.testing.assert_close(exact, expected, atol=1e-4, rtol=1e-4)
    # the uint8 path rounds like PIL: within about one grey level
    fast = FrameTiler(UNEVEN, mi, resample_dtype=torch.uint8)([frame])
    one_level = 1.0 / (255.0 * min(mi.std))
    assert (fast - expected).abs().max() <= 1.5 * one_level


@pytest.mark.parametrize("resample", RESAMPLE)
def test_crop_keeps_the_centre_square(resample: torch.dtype) -> None:
    mi = ModelInput(32, *IDENTITY_NORM, interpolation="bilinear")
    tiler = FrameTiler(UNEVEN, mi, TileFit.CROP, resample_dtype=resample)
    pixels = decode(tiler([coordinate_image(UNEVEN)]))
    kept = []
    for k, (x0, y0, x1, y1) in enumerate(UNEVEN.boxes()):
        side = min(x1 - x0, y1 - y0)
        cx0, cy0 = x0 + (x1 - x0 - side) // 2, y0 + (y1 - y0 - side) // 2
        xs, ys = pixels[k, ..., 0], pixels[k, ..., 1]
        assert xs.min() >= cx0 - 1e-3 and xs.max() <= cx0 + side - 1 + 1e-3, k
        assert ys.min() >= cy0 - 1e-3 and ys.max() <= cy0 + side - 1 + 1e-3, k
        seen_w = round(xs.max() - xs.min()) + 1
        seen_h = round(ys.max() - ys.min()) + 1
        kept.append(seen_w * seen_h / ((x1 - x0) * (y1 - y0)))
    coverage = fit_coverage(UNEVEN, mi.size_px, TileFit.CROP)
    assert coverage["tile_pixels_kept"] == pytest.approx(np.mean(kept), abs=0.03)
    assert coverage["tile_pixels_kept"] < 0.95


@pytest.mark.parametrize("resample", RESAMPLE)
def test_pad_letterboxes_with_the_mean_colour(resample: torch.dtype) -> None:
    mi = ModelInput(36, *OPENAI_NORM, interpolation="bilinear")
    tiles = FrameTiler(UNEVEN, mi, TileFit.PAD, resample_dtype=resample)([
        np.full((UNEVEN.height, UNEVEN.width, 3), 255, np.uint8)])
    filled = []
    for k, (x0, y0, x1, y1) in enumerate(UNEVEN.boxes()):
        white = (tiles[k] > 0.5).all(dim=0)  # white normalises to ~1.9, the mean to 0
        rows, cols = torch.nonzero(white.any(dim=1)), torch.nonzero(white.any(dim=0))
        content_h, content_w = len(rows), len(cols)
        assert content_h * content_w == int(white.sum()), "content must be one rectangle"
        assert max(content_h, content_w) == mi.size_px
        # aspect kept within rounding, content centred
        assert content_w / content_h == pytest.approx((x1 - x0) / (y1 - y0), rel=0.08)
        assert abs(int(cols[0]) - (mi.size_px - int(cols[-1]) - 1)) <= 1
        assert abs(int(rows[0]) - (mi.size_px - int(rows[-1]) - 1)) <= 1
        background = tiles[k][:, ~white]
        assert background.abs().max() <= 1.0 / (255 * min(mi.std)), k
        filled.append(content_h * content_w / mi.size_px**2)
    coverage = fit_coverage(UNEVEN, mi.size_px, TileFit.PAD)
    assert coverage["input_filled"] == pytest.approx(np.mean(filled), abs=1e-9)
    assert coverage["tile_pixels_kept"] == 1.0


def test_fit_coverage_on_the_default_layout() -> None:
    size = 224
    tile_w, tile_h = 640 // 16, 480 // 8
    squash = fit_coverage(DEFAULT, size, "squash")
    pad = fit_coverage(DEFAULT, size, "pad")
    crop = fit_coverage(DEFAULT, size, "crop")
    assert squash["tile_pixels_kept"] == 1.0 and squash["input_filled"] == 1.0
    assert squash["max_aspect_stretch"] == pytest.approx(tile_h / tile_w)
    assert pad["input_filled"] == pytest.approx(round(tile_w * size / tile_h) / size)
    assert crop["tile_pixels_kept"] == pytest.approx(tile_w / tile_h)
    assert crop["max_aspect_stretch"] == 1.0


def test_many_frames_in_one_call_equal_one_at_a_time() -> None:
    mi = ModelInput(24, *OPENAI_NORM)
    tiler = FrameTiler(UNEVEN, mi)
    frames = [smooth_image(UNEVEN.width, UNEVEN.height, seed) for seed in range(3)]
    together = tiler(frames)
    assert together.shape == (3 * UNEVEN.tile_count, 3, 24, 24)
    alone = torch.cat([tiler([f]) for f in frames])
    assert torch.equal(together, alone)
    t = UNEVEN.tile_count
    assert not torch.equal(alone[:t], alone[t:2 * t])
    stacked = tiler(torch.from_numpy(np.stack(frames)))
    assert torch.equal(stacked, together)


def test_default_layout_shape() -> None:
    tiles = FrameTiler(DEFAULT, ModelInput(224, *OPENAI_NORM))([smooth_image(640, 480)])
    assert tiles.shape == (160, 3, 224, 224) and tiles.dtype == torch.float32
    assert torch.isfinite(tiles).all()


@pytest.mark.parametrize("frame", [
    np.zeros((130, 250), np.uint8),
    np.zeros((131, 250, 3), np.uint8),
    np.zeros((130, 250, 3), np.float32),
])
def test_rejects_frames_that_do_not_fit(frame: np.ndarray) -> None:
    with pytest.raises(TilingError):
        FrameTiler(UNEVEN, ModelInput(24, *OPENAI_NORM))([frame])


def test_rejects_bad_model_input() -> None:
    with pytest.raises(TilingError):
        ModelInput(224, (0.5, 0.5, 0.5), (0.0, 1.0, 1.0))
    with pytest.raises(TilingError):
        ModelInput(224, (0.5, 0.5, 0.5), (1.0, 1.0, 1.0), interpolation="nearest")
    with pytest.raises(ValueError):
        FrameTiler(UNEVEN, ModelInput(24, *OPENAI_NORM), fit="stretch")


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("fit", list(TileFit))
def test_gpu_tiling_matches_cpu(fit: TileFit) -> None:
    mi = ModelInput(224, *OPENAI_NORM)
    frames = [smooth_image(640, 480, seed) for seed in range(2)]
    cpu = FrameTiler(DEFAULT, mi, fit, "cpu", resample_dtype=torch.float32)(frames)
    gpu = FrameTiler(DEFAULT, mi, fit, "cuda")(frames)
    assert gpu.device.type == "cuda"
    torch.testing.assert_close(gpu.cpu(), cpu, atol=1e-3, rtol=1e-3)
