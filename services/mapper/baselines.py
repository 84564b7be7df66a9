"""Baseline fusions for the evaluation harness, fed the very same projected points as CrossMaps.

- `mean` (the VLMaps way): per cell, the unweighted average of every point embedding that ever
  fell into it. No confidence, no consistency gate, no decay, no long-term memory.
- `latest`: per cell, the last frame that saw it wins; its embedding is the average of that
  frame's points in the cell (a frame is one observation).

Both reuse `fusion.project_frame` for the geometry (depth sampling, back-projection, cells and
the coarse/fine point embedding), so any difference in the figures comes from the fusion rule
alone. Each keeps its rovers' evidence in the same submaps as `FleetMap` (`submaps.Track`: the
same spans, the same corrections, the same splits by the mean time of a cell's evidence),
placed in the map by their own map <- odom when scored. A baseline has a single map: it answers
every memory name (`stm`, `ltm`, `fused`) with it. Its `CellScores` use H = cosine (coherence 1) and
confidence 1, as VLMaps ranks by cosine alone; the scoring and metric code of CrossMaps then runs
on them unchanged.
"""

from __future__ import annotations

import abc
import logging
import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from crossmaps.services.mapper import scoring
from crossmaps.services.mapper.cells import pack_cells
from crossmaps.services.mapper.fleet import IDENTITY, MEMORIES, QueryResult, query_result
from crossmaps.services.mapper.fusion import ProjectedFrame, project_frame
from crossmaps.services.mapper.submaps import Track
from crossmaps.shared.config import MappingConfig
from crossmaps.shared.geometry import Intrinsics, validate_pose
from crossmaps.shared.tiles import TileLayout

logger = logging.getLogger(__name__)


class BaselineLayer:
    """Baseline cells in one odom frame: an embedding vector, a last-seen stamp and the mean
stamp of the cell's points per cell (the mean keeps the sum of its points' embeddings: the sum's
direction is the mean's)."""

    def __init__(self, dim: int) -> None:
        self.dim = dim
        self.size = 0
        self._keys = np.zeros(0, np.int64)
        """Packed cell key of each row, in insertion order."""
        self._order = np.zeros(0, np.int64)
        """Rows sorted by key, for vectorised lookups."""
        self.cells = np.zeros((16, 2), np.int64)
        self.vector = np.zeros((16, dim), np.float32)
        self.last_seen_s = np.zeros(16, np.float64)
        self.mean_seen_s = np.zeros(16, np.float64)
        """Mean stamp of the points fused (of the last frame's, for `latest`)."""
        self.points = np.zeros(16, np.int64)
        """Points fused (of the last frame, for `latest`)."""

    def __len__(self) -> int:
        return self.size

    def rows(self, cells: NDArray[np.int64]) -> NDArray[np.int64]:
        """Rows of distinct cells, creating empty rows for cells never seen."""
        keys = pack_cells(cells)
        sorted_keys = self._keys[self._order]
        pos = np.searchsorted(sorted_keys, keys)
        found = pos < self.size
        found[found] = sorted_keys[pos[found]] == keys[found]
        rows = np.empty(keys.size, np.int64)
        rows[found] = self._order[pos[found]]
        fresh = np.flatnonzero(~found)
        if fresh.size:
            start = self.size
            self._grow(start + fresh.size)
            rows[fresh] = np.arange(start, start + fresh.size)
            self.cells[start:start + fresh.size] = cells[fresh]
            self._keys = np.concatenate([self._keys, keys[fresh]])
            self._order = np.argsort(self._keys, kind="stable")
            self.size += fresh.size
        return rows

    def _grow(self, needed: int) -> None:
        capacity = self.cells.shape[0]
        if needed <= capacity:
            return
        while capacity < needed:
            capacity *= 2
        for name in ("cells", "vector", "last_seen_s", "mean_seen_s", "points"):
            old = getattr(self, name)
            new = np.zeros((capacity, *old.shape[1:]), old.dtype)
            new[: self.size] = old[: self.size]
            setattr(self, name, new)

    def subset(self, rows: NDArray[np.int64]) -> BaselineLayer:
        """A new layer of some of this one's rows (in their order)."""
        out = BaselineLayer(self.dim)
        out.rows(self.cells[rows])
        for name in ("vector", "last_seen_s", "mean_seen_s", "points"):
            getattr(out, name)[:rows.size] = getattr(self, name)[rows]
        return out


class BaselineLayerOps:
    """How a `submaps.Track` splits, merges and measures a baseline's pieces."""

    def __init__(self, owner: BaselineMap) -> None:
        self.owner = owner

    def new(self) -> dict[str, BaselineLayer]:
        return {"map": BaselineLayer(self.owner.dim)}

    def split(self, layers: dict[str, BaselineLayer],
              starts_s: NDArray[np.float64]) -> list[dict[str, BaselineLayer]]:
        layer = layers["map"]
        run = np.clip(np.searchsorted(starts_s, layer.mean_seen_s[:layer.size], side="right") - 1,
                      0, len(starts_s) - 1)
        return [{"map": layer.subset(np.flatnonzero(run == r))} for r in range(len(starts_s))]

    def merge(self, into: dict[str, BaselineLayer], layers: dict[str, BaselineLayer],
              into_T_layers: NDArray[np.float64]) -> None:
        """Add a settled piece to `into` by the baseline's own rule for cells that meet (as
        its scores would compose the two)."""
        source, target = layers["map"], into["map"]
        n, m = source.size, target.size
        if n == 0:
            return
        res = self.owner.config.fusion.resolution_m
        cells = np.concatenate([target.cells[:m],
                                scoring.place_cells(source.cells[:n], res, into_T_layers)])
        keys = pack_cells(cells)

        def both(name: str) -> NDArray:
            return np.concatenate([getattr(target, name)[:m], getattr(source, name)[:n]])

        last, mean, points = both("last_seen_s"), both("mean_seen_s"), both("points")
        index, vectors = self.owner._merge(keys, both("vector"), last)
        merged = BaselineLayer(target.dim)
        rows = merged.rows(cells[index])
        merged.vector[rows] = vectors
        by_key = np.argsort(keys[index])
        row_of = rows[by_key][np.searchsorted(keys[index][by_key], keys)]
        size = merged.size
        merged.last_seen_s[:size] = -np.inf
        np.maximum.at(merged.last_seen_s, row_of, last)
        weight = np.maximum(points, 1).astype(np.float64)
        timed, total = np.zeros(size), np.zeros(size)
        np.add.at(timed, row_of, weight * mean)
        np.add.at(total, row_of, weight)
        merged.mean_seen_s[:size] = timed / total
        np.add.at(merged.points, row_of, points)
        into["map"] = merged

    def extent_m(self, layers: dict[str, BaselineLayer]
                 ) -> tuple[float, float, float, float] | None:
        layer = layers["map"]
        if layer.size == 0:
            return None
        res = self.owner.config.fusion.resolution_m
        lo, hi = layer.cells[:layer.size].min(axis=0), layer.cells[:layer.size].max(axis=0)
        return (float(lo[0] * res), float(lo[1] * res), float((hi[0] + 1) * res),
                float((hi[1] + 1) * res))


def frame_cell_sums(frame: ProjectedFrame) -> tuple[NDArray[np.int64], NDArray[np.float32],
                                                    NDArray[np.int64]]:
    """Per distinct cell of a frame: the cell, the sum of its points' embeddings, its points.

    All points of one (cell, tile pair) group share an embedding, so the sum is one small matrix
    product of the per-group point counts with the tile-pair embeddings.
    """
    _, first, inverse = np.unique(pack_cells(frame.cells), return_index=True,
                                  return_inverse=True)
    n_cells, n_pairs = first.size, frame.pair_embeddings.shape[0]
    counts = np.bincount(inverse * n_pairs + frame.pair,
                         minlength=n_cells * n_pairs).reshape(n_cells, n_pairs)
    sums = counts.astype(np.float32) @ frame.pair_embeddings
    return frame.cells[first], sums, counts.sum(axis=1)


class BaselineMap(abc.ABC):
    """A fleet map fused by a baseline rule; the same calls and answers as `FleetMap`."""

    name = "baseline"

    def __init__(self, config: MappingConfig, dim: int,
                 default_map_T_odom: NDArray[np.floating] | None = IDENTITY) -> None:
        self.config = config
        self.dim = dim
        self.default_map_T_odom = default_map_T_odom
        self.tracks: dict[str, Track[dict[str, BaselineLayer]]] = {}
        self.last_update_s: float = -math.inf
        self._ops = BaselineLayerOps(self)
        self._last_stamp: dict[str, float] = {}

    def track(self, rover_id: str) -> Track[dict[str, BaselineLayer]]:
        if rover_id not in self.tracks:
            self.tracks[rover_id] = Track(self._ops, self.config.submaps,
                                          self.default_map_T_odom)
        return self.tracks[rover_id]

    def set_map_T_odom(self, rover_id: str, map_T_odom: NDArray[np.floating]) -> None:
        """All of a rover's evidence placed by one map <- odom (as `FleetMap.set_map_T_odom`)."""
        self.correct(rover_id, map_T_odom, None, self._last_stamp.get(rover_id, -math.inf))

    def correct(self, rover_id: str, map_T_odom: NDArray[np.floating],
                applies_from_s: float | None = None, stamp_s: float = -math.inf) -> None:
        self.track(rover_id).correct(map_T_odom, applies_from_s, stamp_s)

    def correct_trajectory(self, rover_id: str, stamps_s: Sequence[float],
                           map_T_odom: Sequence[NDArray[np.floating]], stamp_s: float) -> int:
        return self.track(rover_id).correct_trajectory(stamps_s, map_T_odom, stamp_s)

    def integrate(self, rover_id: str, stamp_s: float, depth_m: NDArray[np.float32],
                  intrinsics: Intrinsics, odom_T_camera: NDArray[np.floating],
                  tile_embeddings: NDArray[np.floating], layout: TileLayout) -> int:
        """Fuse one frame of a rover with the baseline rule; returns the points fused."""
        if not math.isfinite(stamp_s):
            raise ValueError("frame stamp must be finite")
        pose = validate_pose(odom_T_camera)
        frame = project_frame(depth_m, intrinsics, pose, tile_embeddings, layout, self.config,
                              stamp_s)
        track = self.track(rover_id)
        piece = track.note_frame(stamp_s, pose)
        if len(frame):
            layer = piece.layers["map"]
            cells, sums, points = frame_cell_sums(frame)
            rows = layer.rows(cells)
            self._update(layer, rows, sums, points, stamp_s)
            layer.last_seen_s[rows] = np.maximum(layer.last_seen_s[rows], stamp_s)
        self.last_update_s = max(self.last_update_s, stamp_s)
        self._last_stamp[rover_id] = max(self._last_stamp.get(rover_id, -math.inf), stamp_s)
        track.settle(self._last_stamp[rover_id])
        return len(frame)

    @abc.abstractmethod
    def _update(self, layer: BaselineLayer, rows: NDArray[np.int64], sums: NDArray[np.float32],
                points: NDArray[np.int64], stamp_s: float) -> None:
        """Fold one frame's per-cell point sums and counts into the layer's rows (and their
        mean stamps)."""

    @abc.abstractmethod
    def _merge(self, keys: NDArray[np.int64], vectors: NDArray[np.float32],
               stamps: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
        """Combine entries (of several rovers, or cells a rotation folds together) that land in
        one map cell: for each map cell, the index of one entry and the combined vector."""

    def _cell_vectors(self) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
        """Every map cell and its combined vector (the rovers' pieces placed and merged)."""
        res = self.config.fusion.resolution_m
        parts: dict[str, list[NDArray]] = {"cells": [], "vector": [], "stamp": []}
        for track in self.tracks.values():
            placed = [(piece.layers["map"], piece.map_T_odom) for piece in track.pieces]
            assert track.settled is not None
            placed.append((track.settled["map"], track.settled_T))
            for layer, pose in placed:
                n = layer.size
                if n == 0 or pose is None:
                    continue
                parts["cells"].append(scoring.place_cells(layer.cells[:n], res, pose))
                parts["vector"].append(layer.vector[:n])
                parts["stamp"].append(layer.last_seen_s[:n])
        if not parts["cells"]:
            return np.zeros((0, 2), np.int64), np.zeros((0, self.dim), np.float32)
        cells = np.concatenate(parts["cells"])
        index, vectors = self._merge(pack_cells(cells), np.concatenate(parts["vector"]),
                                     np.concatenate(parts["stamp"]))
        return cells[index], vectors

    def scores(self, text_embedding: NDArray[np.floating], memory: str = "ltm",
               now_s: float | None = None) -> scoring.CellScores:
        """Per map cell: cosine to the query (H = rank = cosine, confidence 1). `memory` and
        `now_s` are accepted for `FleetMap` compatibility; a baseline has one timeless map."""
        if memory not in MEMORIES:
            raise ValueError(f"unknown memory {memory!r}; expected one of {MEMORIES}")
        q = scoring.unit_query(text_embedding)
        if q.shape[0] != self.dim:
            raise ValueError(f"query width {q.shape[0]} != map's {self.dim}")
        res = self.config.fusion.resolution_m
        cells, vectors = self._cell_vectors()
        if not cells.shape[0]:
            z = np.zeros(0, np.float32)
            return scoring.CellScores(np.zeros((0, 2), np.int64), z, z, z, z, z, res)
        norms = np.linalg.norm(vectors, axis=1)
        dots = vectors @ q
        cosine = np.clip(np.divide(dots, norms, out=np.zeros_like(dots, np.float64),
                                   where=norms > 0), -1.0, 1.0).astype(np.float32)
        ones = np.ones(cells.shape[0], np.float32)  # float32, as the fleet's scores
        return scoring.CellScores(cells=cells, cosine=cosine, coherence=ones, confidence=ones,
                                  heat=cosine.copy(), rank=np.maximum(cosine, 0.0),
                                  resolution_m=res)

    def directions(self, cells: NDArray[np.int64], memory: str,
                   text_embedding: NDArray[np.floating], now_s: float | None = None
                   ) -> NDArray[np.float32]:
        """(M, D) unit directions of map cells (as `FleetMap.directions`; one map for every
        memory); zero where a cell holds no vector."""
        if memory not in MEMORIES:
            raise ValueError(f"unknown memory {memory!r}; expected one of {MEMORIES}")
        cells = np.asarray(cells, np.int64).reshape(-1, 2)
        have, vectors = self._cell_vectors()
        row = dict(zip(pack_cells(have).tolist(), range(have.shape[0]), strict=True))
        out = np.zeros((cells.shape[0], self.dim), np.float32)
        for i, key in enumerate(pack_cells(cells).tolist()):
            if key in row:
                v = vectors[row[key]].astype(np.float64)
                norm = np.linalg.norm(v)
                if norm > 0:
                    out[i] = v / norm
        return out

    def query(self, text_embedding: NDArray[np.floating], memory: str = "ltm",
              top_k: int | None = None, region_m: tuple[float, float, float, float] | None = None,
              now_s: float | None = None) -> QueryResult:
        return query_result(self.scores(text_embedding, memory, now_s), memory, self.config,
                            top_k, region_m)

    def cell_counts(self) -> dict[str, int]:
        cells = sum(len(piece.layers["map"]) for track in self.tracks.values()
                    for piece in track.pieces)
        cells += sum(len(track.settled["map"]) for track in self.tracks.values()
                     if track.settled is not None)
        return {"stm": cells, "ltm": cells}


class MeanMap(BaselineMap):
    """VLMaps-style fusion: the cell embedding is the plain mean of all its point embeddings."""

    name = "mean"

    def _update(self, layer: BaselineLayer, rows: NDArray[np.int64], sums: NDArray[np.float32],
                points: NDArray[np.int64], stamp_s: float) -> None:
        layer.vector[rows] += sums
        before = layer.points[rows]
        layer.mean_seen_s[rows] = ((before * layer.mean_seen_s[rows] + points * stamp_s)
                                   / (before + points))
        layer.points[rows] = before + points

    def _merge(self, keys: NDArray[np.int64], vectors: NDArray[np.float32],
               stamps: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
        unique, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
        if unique.size == keys.size:
            return first, vectors[first]
        # Sums of point embeddings add across rovers: the merged cell is the mean of all points.
        order = np.argsort(inverse, kind="stable")
        starts = np.flatnonzero(np.r_[True, np.diff(inverse[order]) != 0])
        return first, np.add.reduceat(vectors[order], starts, axis=0)


class LatestMap(BaselineMap):
    """Last observation wins: a cell holds the mean embedding of the latest frame that saw it."""

    name = "latest"

    def _update(self, layer: BaselineLayer, rows: NDArray[np.int64], sums: NDArray[np.float32],
                points: NDArray[np.int64], stamp_s: float) -> None:
        layer.vector[rows] = sums / points[:, None].astype(np.float32)
        layer.mean_seen_s[rows] = stamp_s
        layer.points[rows] = points

    def _merge(self, keys: NDArray[np.int64], vectors: NDArray[np.float32],
               stamps: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
        # Latest stamp first within each key (later entries win ties): one entry per cell.
        order = np.lexsort((-np.arange(keys.size), -stamps, keys))
        sorted_keys = keys[order]
        first = order[np.r_[True, sorted_keys[1:] != sorted_keys[:-1]]]
        return first, vectors[first]


BASELINES: dict[str, type[BaselineMap]] = {"mean": MeanMap, "latest": LatestMap}
"""Baseline fusions by the name `--fusion` takes."""
