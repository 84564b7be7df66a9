"""Benchmarks of single components: the simulated sensor (`bench_render`) and the label-oracle
encoder (`benchmark_oracle`)."""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from crossmaps.services.encoder.embedder import FrameForEncoding
from crossmaps.services.encoder.oracle import LabelOracleEmbedder, class_embeddings
from crossmaps.shared.config import TilingConfig
from crossmaps.shared.sim.world import SimWorld
from crossmaps.shared.tiles import TileLayout

logger = logging.getLogger(__name__)

SYNONYM_PAIRS: tuple[tuple[str, str], ...] = (
    ("a seat", "chair"), ("something to sit on", "chair"), ("a place to sleep", "bed"),
    ("a houseplant", "plant"), ("a couch", "sofa"), ("a light", "lamp"),
    ("a bookcase", "shelf"), ("a computer screen", "monitor"), ("a carpet", "rug"),
)
BENCH_CLASSES: tuple[str, ...] = (
    "floor", "wall", "ceiling", "chair", "table", "plant", "sofa", "bed", "door", "window",
    "lamp", "shelf", "monitor", "rug",
)



def bench_render(scenario_path: str | None = None,
                 frames: int = 100) -> dict[str, float | int | str]:
    """Frames per second of the whole simulated sensor (ray casting plus noise) on one core.

    `scenario_path` is a TOML file or a shipped scenario name (default "office-noisy"); the
    frames are taken along the rover's path, cycling if the scenario has fewer.
    """
    if frames < 1:
        raise ValueError("frames must be >= 1")
    world = SimWorld(scenario_path or "office-noisy")
    world.frame(0)  # warm caches outside the timing
    start = time.perf_counter()
    for i in range(frames):
        world.frame(i % world.frame_count)
    elapsed = time.perf_counter() - start
    result: dict[str, float | int | str] = {
        "scenario": world.scenario.name,
        "frames": frames,
        "width": world.scenario.camera.width,
        "height": world.scenario.camera.height,
        "objects": len(world.scenario.objects),
        "frames_per_s": frames / elapsed,
        "ms_per_frame": 1000.0 * elapsed / frames,
    }
    logger.info("render bench: %s", result)
    return result


def benchmark_oracle(width_px: int = 320, height_px: int = 240, frames: int = 200,
                     label_noise: float = 0.1, seed: int = 0) -> dict[str, Any]:
    """Encode time per frame with the default 8x4 + 16x8 tiling, and the query/class margins.

    Frames are blocky synthetic class images over `BENCH_CLASSES`. The margin of a query is the
    cosine to its intended class minus the cosine to the best other class (positive = ranked
    first). The one-time model load is reported apart from the per-frame time.
    """
    started = time.perf_counter()
    embedder = LabelOracleEmbedder(label_noise=label_noise, seed=seed)
    build_s = time.perf_counter() - started
    layout = TileLayout.from_config(TilingConfig(), width_px, height_px)
    rng = np.random.default_rng(seed)
    blocks = rng.integers(0, len(BENCH_CLASSES), size=(frames, 12, 16), dtype=np.int32)
    rows = np.arange(height_px) * 12 // height_px
    cols = np.arange(width_px) * 16 // width_px
    batch = [FrameForEncoding(rgb=np.zeros((height_px, width_px, 3), np.uint8),
                              class_image=blocks[i][rows[:, None], cols[None, :]],
                              class_names=BENCH_CLASSES, stamp_s=0.1 * i)
             for i in range(frames)]
    embedder.embed_tiles(batch[:1], layout)  # first use: class embeddings and pixel map
    times_ms = []
    for frame in batch:
        t0 = time.perf_counter()
        embedder.embed_tiles([frame], layout)
        times_ms.append(1e3 * (time.perf_counter() - t0))

    names = class_embeddings(BENCH_CLASSES)
    queries = embedder.embed_text([q for q, _ in SYNONYM_PAIRS])
    margins = {}
    for (query, target), sims in zip(SYNONYM_PAIRS, queries @ names.T, strict=True):
        i = BENCH_CLASSES.index(target)
        margins[f"{query} -> {target}"] = round(float(sims[i] - np.delete(sims, i).max()), 4)
    return {
        "model_id": embedder.model_id,
        "width_px": width_px, "height_px": height_px, "tiles": layout.tile_count,
        "classes": len(BENCH_CLASSES), "frames": frames, "label_noise": label_noise,
        "model_load_s": round(build_s, 3),
        "ms_per_frame_mean": round(float(np.mean(times_ms)), 3),
        "ms_per_frame_p95": round(float(np.percentile(times_ms, 95)), 3),
        "frames_per_s": round(1e3 / float(np.mean(times_ms)), 1),
        "synonym_margins": margins,
        "synonym_margin_min": min(margins.values()),
    }
