"""Language queries against cell layers: per-cell cosine, heatmap H = s * coh, navigation targets.

A map may hold several layers (one per rover and memory), each in its own frame and placed in the
map frame by a planar transform. Scoring composes them exactly: where layers overlap in one map
cell, their accumulators add (S = sum S_l, W = sum W_l, masks OR), so the cosine is
q . sum S_l / |sum S_l|. Only the overlapping cells need their vectors gathered; every other cell
costs one float16 dot product, done with torch at memory speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray

from crossmaps.services.mapper import rules
from crossmaps.services.mapper.cells import CellLayer, pack_cells
from crossmaps.shared.config import MappingConfig
from crossmaps.shared.geometry import cell_centre, cell_of, yaw_of


@dataclass(frozen=True)
class PlacedLayer:
    """A layer and the 4x4 pose of its frame in the map frame (`map_T_layer`)."""

    layer: CellLayer
    map_T_layer: NDArray[np.float64]
    decays: bool
    """STM layers decay with sensor time; LTM layers do not."""


@dataclass(frozen=True)
class CellScores:
    """Per map cell: what a query found."""

    cells: NDArray[np.int64]
    """(N, 2) map-frame cells."""
    cosine: NDArray[np.float64]
    coherence: NDArray[np.float64]
    """Shaped coherence (the raw one when shaping is off)."""
    confidence: NDArray[np.float64]
    heat: NDArray[np.float64]
    """H = cosine * coherence."""
    rank: NDArray[np.float64]
    """max(0, cosine - background) * coherence * confidence: how targets are ordered."""
    resolution_m: float

    def __len__(self) -> int:
        return int(self.cells.shape[0])


@dataclass(frozen=True)
class Target:
    x_m: float
    y_m: float
    score: float
    confidence: float
    memory: str


@dataclass(frozen=True)
class Heatmap:
    """A dense raster of H over the observed extent; NaN where unobserved.

    Row r, column c is the cell (origin_cell + (c, r)); origin_m is that cell's lower-left corner.
    """

    origin_m: tuple[float, float]
    resolution_m: float
    values: NDArray[np.float32]

    @property
    def width(self) -> int:
        return int(self.values.shape[1])

    @property
    def height(self) -> int:
        return int(self.values.shape[0])


def unit_query(text_embedding: NDArray[np.floating]) -> NDArray[np.float32]:
    q = np.asarray(text_embedding, np.float64).reshape(-1)
    norm = np.linalg.norm(q)
    if not np.all(np.isfinite(q)) or norm == 0:
        raise ValueError("query embedding must be finite and non-zero")
    return (q / norm).astype(np.float32)


def score_layers(placed: list[PlacedLayer], text_embedding: NDArray[np.floating],
                 now_s: float, config: MappingConfig) -> CellScores:
    """Score every cell of the layers in the map frame against a text embedding."""
    return score_layers_many(placed, np.asarray(text_embedding)[None, :], now_s, config)[0]


def score_layers_many(placed: list[PlacedLayer], text_embeddings: NDArray[np.floating],
                      now_s: float, config: MappingConfig) -> list[CellScores]:
    """Score every cell against k text embeddings (k x D) in one pass over the map.

    The per-cell bookkeeping (decay, coherence, confidence, overlaps) is shared by the k
    queries; the dot products are k float16 matrix-vector products per chunk, which torch runs
    at memory speed on a CPU (a float16 matrix-matrix product there is 5x slower than k of them).
    """
    queries = np.stack([unit_query(q) for q in np.atleast_2d(text_embeddings)])
    fusion = config.fusion
    parts: dict[str, list[NDArray]] = {k: [] for k in (
        "cells", "qs", "s_norm", "cohw", "weight", "mask", "entry_chunk", "entry_slot")}
    chunk_table: list[tuple[int, tuple[int, int]]] = []
    for layer_index, p in enumerate(placed):
        layer = p.layer
        if layer.dim != queries.shape[1]:
            raise ValueError(f"query width {queries.shape[1]} != map's {layer.dim}")
        q_t = [torch.from_numpy(q.astype(layer.dtype)) for q in queries]
        shift = _bin_shift(p.map_T_layer, fusion.viewpoint_bins)
        in_place = np.array_equal(p.map_T_layer, np.eye(4))
        for chunk in layer:
            if chunk.size == 0:
                continue
            n = chunk.size
            directions = torch.from_numpy(chunk.direction[:n])
            if len(q_t) == 1:
                dots = (directions @ q_t[0]).numpy().astype(np.float32)[:, None]
            else:
                dots = np.stack([(directions @ q).numpy() for q in q_t], axis=1).astype(
                    np.float32)
            lam = (rules.decay_factor(now_s - chunk.last_seen_s[:n], fusion.stm_half_life_s)
                   if p.decays else np.ones(n))
            lam_s = lam if (p.decays and fusion.decay_embedding) else np.ones(n)
            s_norm = chunk.s_norm[:n] * lam_s
            parts["cells"].append(chunk.cells() if in_place else
                                  _to_map(chunk.cells(), layer.resolution_m, p.map_T_layer))
            parts["qs"].append(dots * s_norm[:, None].astype(np.float32))
            parts["s_norm"].append(s_norm)
            parts["cohw"].append(chunk.coherence_weight[:n] * lam_s)
            parts["weight"].append(chunk.weight[:n] * lam)
            mask = chunk.viewpoints[:n]
            parts["mask"].append(rules.rotate_mask(mask, shift, fusion.viewpoint_bins)
                                 if shift else mask)
            parts["entry_chunk"].append(np.full(n, len(chunk_table), np.int32))
            parts["entry_slot"].append(np.arange(n, dtype=np.int32))
            chunk_table.append((layer_index, chunk.key))
    if not parts["cells"]:
        return [_empty_scores(config.fusion.resolution_m) for _ in queries]
    flat = {k: np.concatenate(v) for k, v in parts.items()}
    alive = flat["weight"] >= (fusion.stm_min_weight if any(p.decays for p in placed) else 0.0)
    alive &= flat["s_norm"] > 0
    if not np.all(alive):
        flat = {k: v[alive] for k, v in flat.items()}
    # One layer moved without rotation keeps distinct cells distinct: nothing to merge.
    single = len(placed) == 1 and np.allclose(placed[0].map_T_layer[:2, :2], np.eye(2))
    merged = flat if single else _merge_overlaps(flat, placed, chunk_table)

    coh = rules.shaped_coherence(rules.coherence(merged["s_norm"], merged["cohw"]),
                                 config.promotion)
    confidence = rules.cell_confidence(merged["weight"], merged["mask"], fusion)
    quantile = config.query.target_contrast_quantile
    out = []
    for j in range(queries.shape[0]):
        with np.errstate(divide="ignore", invalid="ignore"):
            cosine = np.where(merged["s_norm"] > 0, merged["qs"][:, j] / merged["s_norm"], 0.0)
        cosine = np.clip(cosine, -1.0, 1.0)
        background = 0.0
        if quantile is not None and cosine.size:
            k = min(cosine.size - 1, int(quantile * cosine.size))
            background = float(np.partition(cosine, k)[k])
        out.append(CellScores(
            cells=merged["cells"], cosine=cosine, coherence=coh, confidence=confidence,
            heat=cosine * coh, rank=np.maximum(cosine - background, 0.0) * coh * confidence,
            resolution_m=config.fusion.resolution_m))
    return out


def fuse_memories(stm: CellScores, ltm: CellScores) -> CellScores:
    """The fused view: per cell, whichever memory ranks it higher."""
    if len(stm) == 0:
        return ltm
    if len(ltm) == 0:
        return stm
    fields = ("cosine", "coherence", "confidence", "heat", "rank")
    cells = np.concatenate([stm.cells, ltm.cells])
    values = {f: np.concatenate([getattr(stm, f), getattr(ltm, f)]) for f in fields}
    # Better rank first, then a stable sort by cell: each cell's first entry is its best.
    by_rank = np.argsort(-values["rank"], kind="stable")
    keys = pack_cells(cells[by_rank])
    by_cell = np.argsort(keys, kind="stable")
    order, sorted_keys = by_rank[by_cell], keys[by_cell]
    first = np.r_[True, sorted_keys[1:] != sorted_keys[:-1]]
    chosen = order[first]
    return CellScores(cells=cells[chosen], resolution_m=stm.resolution_m,
                      **{f: v[chosen] for f, v in values.items()})


def restrict(scores: CellScores, region_m: tuple[float, float, float, float]) -> CellScores:
    """Only the cells whose centres lie in (x_min, y_min, x_max, y_max)."""
    x0, y0, x1, y1 = region_m
    centre = cell_centre(scores.cells, scores.resolution_m)
    inside = ((centre[:, 0] >= x0) & (centre[:, 0] <= x1)
              & (centre[:, 1] >= y0) & (centre[:, 1] <= y1))
    return CellScores(cells=scores.cells[inside], resolution_m=scores.resolution_m,
                      **{f: getattr(scores, f)[inside] for f in (
                          "cosine", "coherence", "confidence", "heat", "rank")})


def top_targets(scores: CellScores, k: int, separation_m: float, memory: str) -> list[Target]:
    """The k best distinct places: greedy by rank, skipping cells within `separation_m` of a
    better target."""
    if len(scores) == 0 or k <= 0:
        return []
    candidates = min(len(scores), max(64, 64 * k))
    best = np.argpartition(-scores.rank, candidates - 1)[:candidates]
    best = best[np.lexsort((scores.cells[best, 1], scores.cells[best, 0], -scores.rank[best]))]
    centres = cell_centre(scores.cells[best], scores.resolution_m)
    chosen: list[int] = []
    for i in range(best.size):
        if scores.rank[best[i]] <= 0:
            break
        if chosen:
            d = np.linalg.norm(centres[chosen] - centres[i], axis=1)
            if np.any(d < separation_m):
                continue
        chosen.append(i)
        if len(chosen) == k:
            break
    return [Target(x_m=float(centres[i, 0]), y_m=float(centres[i, 1]),
                   score=float(scores.heat[best[i]]), confidence=float(scores.confidence[best[i]]),
                   memory=memory) for i in chosen]


def heatmap(scores: CellScores) -> Heatmap:
    """Rasterise H over the bounding box of the scored cells."""
    if len(scores) == 0:
        return Heatmap((0.0, 0.0), scores.resolution_m, np.zeros((0, 0), np.float32))
    xs, ys = scores.cells[:, 0], scores.cells[:, 1]
    lo = np.array([xs.min(), ys.min()])
    hi = np.array([xs.max(), ys.max()])
    values = np.full((int(hi[1] - lo[1] + 1), int(hi[0] - lo[0] + 1)), np.nan, np.float32)
    rel = scores.cells - lo
    values[rel[:, 1], rel[:, 0]] = scores.heat
    res = scores.resolution_m
    return Heatmap((float(lo[0] * res), float(lo[1] * res)), res, values)


def _to_map(cells: NDArray[np.int64], resolution_m: float,
            map_T_layer: NDArray[np.float64]) -> NDArray[np.int64]:
    if np.array_equal(map_T_layer, np.eye(4)):
        return cells
    if np.allclose(map_T_layer[:2, :2], np.eye(2)):
        centres = cell_centre(cells, resolution_m) + map_T_layer[:2, 3]
        return cell_of(centres, resolution_m)
    centres = cell_centre(cells, resolution_m)
    rotation = map_T_layer[:2, :2]
    moved = centres @ rotation.T + map_T_layer[:2, 3]
    return cell_of(moved, resolution_m)


def _bin_shift(map_T_layer: NDArray[np.float64], bins: int) -> int:
    return round(yaw_of(map_T_layer) / (2.0 * math.pi / bins)) % bins


def _merge_overlaps(flat: dict[str, NDArray], placed: list[PlacedLayer],
                    chunk_table: list[tuple[int, tuple[int, int]]]) -> dict[str, NDArray]:
    """Sum the accumulators of entries that land in the same map cell."""
    cells = flat["cells"]
    if cells.shape[0] == 0:
        return flat
    keys = pack_cells(cells)
    unique, first, inverse, counts = np.unique(keys, return_index=True, return_inverse=True,
                                               return_counts=True)
    if unique.size == keys.size:
        return flat
    qs = np.stack([np.bincount(inverse, weights=flat["qs"][:, j], minlength=unique.size)
                   for j in range(flat["qs"].shape[1])], axis=1)
    out = {
        "cells": cells[first],
        "qs": qs,
        "cohw": np.bincount(inverse, weights=flat["cohw"], minlength=unique.size),
        "weight": np.bincount(inverse, weights=flat["weight"], minlength=unique.size),
        "s_norm": flat["s_norm"][first].astype(np.float64),
        "mask": np.zeros(unique.size, np.uint8),
    }
    np.bitwise_or.at(out["mask"], inverse, flat["mask"])
    shared = counts[inverse] > 1
    if np.any(shared):
        entries = np.flatnonzero(shared)
        dim = placed[0].layer.dim
        vectors = np.zeros((entries.size, dim), np.float32)
        entry_chunk = flat["entry_chunk"][entries]
        for chunk_id in np.unique(entry_chunk):
            rows = np.flatnonzero(entry_chunk == chunk_id)
            layer_index, key = chunk_table[chunk_id]
            chunk = placed[layer_index].layer.chunks[key]
            slots = flat["entry_slot"][entries[rows]]
            vectors[rows] = (chunk.direction[slots].astype(np.float32)
                             * flat["s_norm"][entries[rows]].astype(np.float32)[:, None])
        groups, group_of_entry = np.unique(inverse[entries], return_inverse=True)
        sums = np.zeros((groups.size, dim), np.float32)
        np.add.at(sums, group_of_entry, vectors)
        out["s_norm"][groups] = np.linalg.norm(sums, axis=1)
    return out


def _empty_scores(resolution_m: float) -> CellScores:
    z = np.zeros(0)
    return CellScores(cells=np.zeros((0, 2), np.int64), cosine=z, coherence=z, confidence=z,
                      heat=z, rank=z, resolution_m=resolution_m)
