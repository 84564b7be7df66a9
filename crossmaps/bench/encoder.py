"""Encoder throughput: tiling alone, and tiles end to end through an open_clip model.

`bench_encoder` is what `crossmaps bench encoder` runs. With `pretrained=None` (or "none": the
backend's `parse_pretrained` reads the option, as it does for the service) the model has random
weights: the figures are the same as with real weights, since the arithmetic is the same, and
nothing needs downloading. ViT-L-14 on a CPU takes minutes per 160-tile frame;
use `model="ViT-B-32"` there.
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any

import numpy as np

from crossmaps.services.encoder.embedder import FrameForEncoding
from crossmaps.shared.config import TileScale, TilingConfig
from crossmaps.shared.tiles import TileLayout

logger = logging.getLogger(__name__)

_PREPROCESS_WINDOWS = 3
_PREPROCESS_MIN_S = 0.5
_PREPROCESS_MIN_REPS = 3


def bench_encoder(model: str = "ViT-L-14", pretrained: str | None = "openai", batch: int = 160,
                  frames: int = 3, device: str | None = None, threads: int | None = None,
                  tile_fit: str | None = None, width: int = 640, height: int = 480,
                  tiling: TilingConfig | None = None) -> dict[str, Any]:
    """Measure the encoder on `frames` random width x height frames of a layout.

    `tiling` None is the default 8x4 + 16x8 layout (160 tiles).

    `batch` is the most tiles per forward pass; `threads` sets torch's CPU threads (None keeps
    torch's default). Returns preprocess_tiles_per_s (tiling and normalisation alone, one frame
    per call, median of 3 windows), tiles_per_s and ms_per_frame (end to end: tiling, model,
    normalisation, copy to host), the tile-fit coverage figures of the layout, and what ran:
    device, dtype, batch, model, threads, and whether PyTorch's transparent-huge-page
    allocation (THP_MEM_ALLOC_ENABLE=1, set before torch starts) was on; on a CPU it speeds
    the tiling up by about a third.
    """
    import torch

    from crossmaps.services.encoder.clip import OpenClipEmbedder
    from crossmaps.services.encoder.tiling import TileFit, fit_coverage

    if frames < 1 or batch < 1:
        raise ValueError("frames and batch must be >= 1")
    if threads is not None:
        torch.set_num_threads(threads)
    options: dict[str, Any] = {"model": model, "pretrained": pretrained, "device": device,
                               "max_batch_tiles": batch}
    if tile_fit is not None:
        options["tile_fit"] = tile_fit
    embedder = OpenClipEmbedder(**options)
    layout = TileLayout.from_config(tiling or TilingConfig(), width, height)
    rng = np.random.default_rng(0)
    rgb = [rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(frames)]
    synchronise = torch.cuda.synchronize if embedder.device.type == "cuda" else (lambda: None)

    tiler = embedder.tiler(layout)
    tiler(rgb[:1])
    synchronise()
    # The median of a few timing windows: the CPU may be shared, and one slow window is noise.
    rates = []
    for _ in range(_PREPROCESS_WINDOWS):
        reps, started = 0, time.perf_counter()
        while reps < _PREPROCESS_MIN_REPS or time.perf_counter() - started < _PREPROCESS_MIN_S:
            tiler(rgb[reps % frames:reps % frames + 1])
            reps += 1
        synchronise()
        rates.append(reps * layout.tile_count / (time.perf_counter() - started))

    # Warm up the model (allocator, kernels) on a one-tile frame so the timed run is steady.
    tiny = TileLayout(width, height, (TileScale("warmup", 1, 1, 1.0),))
    embedder.embed_tiles([FrameForEncoding(rgb[0])], tiny)
    synchronise()
    started = time.perf_counter()
    embedder.embed_tiles([FrameForEncoding(f) for f in rgb], layout)
    synchronise()
    encode_s = time.perf_counter() - started
    tiles = frames * layout.tile_count
    result = {
        "model": model,
        "model_id": embedder.model_id,
        "device": str(embedder.device),
        "dtype": embedder.precision,
        "batch": batch,
        "frames": frames,
        "tiles_per_frame": layout.tile_count,
        "frame_px": [width, height],
        "tile_fit": str(embedder.tile_fit),
        "threads": torch.get_num_threads(),
        "thp_alloc": os.environ.get("THP_MEM_ALLOC_ENABLE", "") not in ("", "0"),
        "preprocess_tiles_per_s": float(np.median(rates)),
        "tiles_per_s": tiles / encode_s,
        "ms_per_frame": encode_s / frames * 1000.0,
        "tile_fit_coverage": {fit.value: fit_coverage(layout, embedder.model_input.size_px, fit)
                              for fit in TileFit},
    }
    embedder.close()
    logger.info("encoder bench: %s", result)
    return result
