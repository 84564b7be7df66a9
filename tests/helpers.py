"""Small builders shared by the core tests (random frames, layouts, configs)."""

from __future__ import annotations

import numpy as np

from crossmaps.shared.config import MappingConfig, TileScale, TilingConfig
from crossmaps.shared.geometry import Intrinsics, pose_matrix
from crossmaps.shared.tiles import TileLayout


def small_config(**sections) -> MappingConfig:
    """The default rules with a small layout and float32 storage (exact comparisons)."""
    config = MappingConfig(tiling=TilingConfig(
        coarse=TileScale("coarse", 4, 2, 0.6), fine=TileScale("fine", 8, 4, 1.0)))
    config = config.replace(fusion={"embedding_dtype": "float32", "chunk_cells": 8,
                                    "resolution_m": 0.25})
    return config.replace(**sections) if sections else config


def random_frame(rng: np.random.Generator, config: MappingConfig, dim: int,
                 width: int = 64, height: int = 48, nan_fraction: float = 0.1):
    """A random but plausible frame: depth 0.3-6 m with holes, a camera looking along +x."""
    intrinsics = Intrinsics(fx=50.0, fy=50.0, cx=(width - 1) / 2, cy=(height - 1) / 2,
                            width=width, height=height)
    depth = rng.uniform(0.3, 6.0, size=(height, width)).astype(np.float32)
    depth[rng.random(depth.shape) < nan_fraction] = np.nan
    yaw = rng.uniform(-np.pi, np.pi)
    # optical (z fwd, x right, y down) -> body (x fwd, y left, z up), then yaw about z
    optical_to_body = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ optical_to_body
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = [rng.uniform(-1, 1), rng.uniform(-1, 1), 0.5]
    layout = TileLayout.from_config(config.tiling, width, height)
    embeddings = rng.normal(size=(layout.tile_count, dim)).astype(np.float32)
    return depth, intrinsics, pose, embeddings, layout


def identity_pose() -> np.ndarray:
    return pose_matrix((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
