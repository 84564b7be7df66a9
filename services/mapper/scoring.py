"""Language queries against cell layers: per-cell cosine, heatmap H = s * coh, navigation targets.

A map may hold several layers (one per rover and memory), each in its own frame and placed in the
map frame by a planar transform. Scoring composes them exactly: where layers overlap in one map
cell, their accumulators add (S = sum S_l, W = sum W_l, masks OR), so the cosine is
q . sum S_l / |sum S_l|. Only the overlapping cells need their vectors gathered; every other cell
costs one read of its float16 vector per batch of queries: a matrix-vector product per query at
memory speed for a few queries, one float32 matrix product for more (`_dots`).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from concurrent.futures import Executor, Future, wait
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import torch
from numpy.typing import NDArray

from crossmaps.services.mapper import rules
from crossmaps.services.mapper.cells import CellLayer, Chunk, pack_cells
from crossmaps.shared.config import MappingConfig
from crossmaps.shared.geometry import cell_centre, cell_of, yaw_of

T = TypeVar("T")

GEMM_MIN_QUERIES = 4
"""From this many queries on, a pass over a chunk converts its vectors to float32 once and does
one matrix product for all the queries; below it, one matrix-vector product per query in the
storage dtype is cheaper (measured on a 2-core AMD EPYC: even at 3 queries)."""
KTH_SAMPLE = 2048
"""Values sampled to bracket a quantile (`kth_smallest`)."""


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
                      now_s: float, config: MappingConfig,
                      executor: Executor | None = None) -> list[CellScores]:
    """Score every cell against k text embeddings (k x D) in one pass over the map.

    The per-cell bookkeeping (decay, coherence, confidence, overlaps) is done once per layer
    on its chunks' concatenated records and shared by the k queries; the dot products are one
    pass over each chunk's vectors whatever k is (see `_dots`). With an `executor`, the dot
    products run beside the bookkeeping and the k queries' scores are finished in parallel
    (numpy and torch release the GIL): the same numbers, sooner.
    """
    queries = np.stack([unit_query(q) for q in np.atleast_2d(text_embeddings)])
    layers: list[tuple[PlacedLayer, list[Chunk]]] = []
    for p in placed:
        if p.layer.dim != queries.shape[1]:
            raise ValueError(f"query width {queries.shape[1]} != map's {p.layer.dim}")
        chunks = [chunk for chunk in p.layer if chunk.size]
        if chunks:
            layers.append((p, chunks))
    if not layers:
        return [_empty_scores(config.fusion.resolution_m) for _ in queries]
    dots = _start(executor, lambda: np.concatenate(
        [_dots(chunks, queries, p.layer.dtype, sum(c.size for c in chunks))
         for p, chunks in layers], axis=1))
    try:
        state = _cell_state(layers, now_s, config, any(p.decays for p in placed))
    except BaseException:
        wait([dots])  # the caller's lock must cover every read of the map
        raise
    qs = dots.result()
    qs *= state.scale
    if state.alive is not None:
        qs = qs[:, state.alive]
    if state.merge is not None:
        qs = state.merge.apply(qs)
    flat = state.cells
    s_norm = flat["s_norm"]
    coh = rules.shaped_coherence(rules.coherence(s_norm, flat["cohw"]), config.promotion)
    confidence = rules.cell_confidence(flat["weight"], flat["mask"], config.fusion)
    positive = s_norm > 0
    everywhere = bool(np.all(positive))
    quantile = config.query.target_contrast_quantile

    def finish(j: int) -> CellScores:
        with np.errstate(divide="ignore", invalid="ignore"):
            cosine = qs[j] / s_norm
        if not everywhere:
            cosine = np.where(positive, cosine, 0.0)
        np.clip(cosine, -1.0, 1.0, out=cosine)
        background = 0.0
        if quantile is not None and cosine.size:
            k = min(cosine.size - 1, int(quantile * cosine.size))
            background = kth_smallest(cosine, k)
        rank = cosine - background
        np.maximum(rank, 0.0, out=rank)
        rank *= coh
        rank *= confidence
        return CellScores(cells=flat["cells"], cosine=cosine, coherence=coh,
                          confidence=confidence, heat=cosine * coh, rank=rank,
                          resolution_m=config.fusion.resolution_m)

    jobs = range(queries.shape[0])
    return list(executor.map(finish, jobs) if executor is not None and len(jobs) > 1
                else map(finish, jobs))


def _start(executor: Executor | None, work: Callable[[], T]) -> Future[T]:
    """`work` on the executor, or done now without one."""
    if executor is not None:
        return executor.submit(work)
    future: Future[T] = Future()
    future.set_result(work())
    return future


@dataclass(frozen=True)
class _Merge:
    """How the entries' per-query sums fold into map cells (see `_merge_overlaps`)."""

    first: NDArray[np.int64]
    steps: list[tuple[NDArray[np.int64], NDArray[np.int64]]]

    def apply(self, qs: NDArray[np.float32]) -> NDArray[np.float64]:
        merged = qs[:, self.first].astype(np.float64)
        for at, into in self.steps:
            merged[:, into] += qs[:, at]
        return merged


@dataclass(frozen=True)
class _CellState:
    """What a pass needs of the cells whatever the queries: one entry per map cell."""

    cells: dict[str, NDArray]
    """cells, s_norm, cohw, weight, mask."""
    scale: NDArray[np.float32]
    """Per entry (every occupied slot, in layer and chunk order): the dot products' factor."""
    alive: NDArray[np.bool_] | None
    """Entries kept, None for all."""
    merge: _Merge | None
    """How kept entries fold into cells, None where each is a cell of its own."""


def _cell_state(layers: list[tuple[PlacedLayer, list[Chunk]]], now_s: float,
                config: MappingConfig, any_decays: bool) -> _CellState:
    fusion = config.fusion
    parts: dict[str, list[NDArray]] = {k: [] for k in ("cells", "s_norm", "cohw", "weight",
                                                       "mask")}
    chunk_table: list[Chunk] = []
    rotated = False
    for p, chunks in layers:
        layer = p.layer
        # As bytes: numpy concatenates (and copies) record arrays field by field, 10x slower.
        records = np.concatenate([chunk.scalars[:chunk.size].view(np.uint8)
                                  for chunk in chunks]).view(chunks[0].scalars.dtype)
        cells = np.concatenate([chunk.cells() for chunk in chunks])
        if not np.array_equal(p.map_T_layer, np.eye(4)):
            cells = _to_map(cells, layer.resolution_m, p.map_T_layer)
        rotated |= not np.allclose(p.map_T_layer[:2, :2], np.eye(2))
        s_norm = records["s_norm"].astype(np.float64)
        cohw = records["coherence_weight"].astype(np.float64)
        weight = records["weight"].astype(np.float64)
        if p.decays:
            lam = rules.decay_factor(now_s - records["last_seen_s"], fusion.stm_half_life_s)
            weight *= lam
            if fusion.decay_embedding:
                s_norm *= lam
                cohw *= lam
        shift = _bin_shift(p.map_T_layer, fusion.viewpoint_bins)
        mask = records["viewpoints"]
        parts["cells"].append(cells)
        parts["s_norm"].append(s_norm)
        parts["cohw"].append(cohw)
        parts["weight"].append(weight)
        parts["mask"].append(rules.rotate_mask(mask, shift, fusion.viewpoint_bins)
                             if shift else mask)
        chunk_table += chunks
    flat = {k: np.concatenate(v) for k, v in parts.items()}
    scale = flat["s_norm"].astype(np.float32)
    entries = np.arange(scale.size)
    alive: NDArray[np.bool_] | None = flat["weight"] >= (fusion.stm_min_weight if any_decays
                                                         else 0.0)
    alive &= flat["s_norm"] > 0
    if np.all(alive):
        alive = None
    else:
        flat = {k: v[alive] for k, v in flat.items()}
        entries = entries[alive]
    merge = None
    # One layer moved without rotation keeps distinct cells distinct: nothing to merge.
    if len(layers) > 1 or rotated:
        flat, merge = _merge_overlaps(flat, entries, chunk_table)
    return _CellState(flat, scale, alive, merge)


def _dots(chunks: list[Chunk], queries: NDArray[np.float32], dtype: np.dtype,
          total: int) -> NDArray[np.float32]:
    """(Q, total) dot products of each query with each occupied slot's direction, in chunk order.

    One query: a torch matrix-vector product per chunk in the storage dtype (for float16 it
    converts and multiplies in one pass at memory speed). Several: each chunk's vectors are
    converted once into a reused float32 buffer and multiplied by all the queries in one BLAS
    matrix product, so Q queries cost about one conversion pass (a float16 matrix product is
    5x slower on a CPU, and torch's float32 one is slow for narrow right-hand sides: numpy's
    BLAS is used). Queries and products are rounded to the storage dtype, as the
    matrix-vector product rounds them, so that a query scores the same (to one rounding step
    of that dtype) however it is batched.
    """
    count = queries.shape[0]
    stored = torch.from_numpy(np.zeros(0, dtype)).dtype
    if count < GEMM_MIN_QUERIES:
        out = torch.empty((count, total), dtype=stored)
        for j, query in enumerate(queries):
            q = torch.from_numpy(query.astype(dtype))
            start = 0
            for chunk in chunks:
                n = chunk.size
                torch.mv(torch.from_numpy(chunk.direction[:n]), q, out=out[j, start:start + n])
                start += n
        return out.float().numpy()
    rounds = stored != torch.float32
    q_t = torch.from_numpy(queries).to(stored).float().numpy().T.copy()
    products = np.empty((total, count), np.float32)
    buffer = torch.empty((max(chunk.size for chunk in chunks), queries.shape[1])) if rounds \
        else None
    start = 0
    for chunk in chunks:
        n = chunk.size
        if buffer is None:
            block = chunk.direction[:n]
        else:
            buffer[:n].copy_(torch.from_numpy(chunk.direction[:n]))
            block = buffer[:n].numpy()
        np.matmul(block, q_t, out=products[start:start + n])
        start += n
    if rounds:
        products = torch.from_numpy(products).to(stored).float().numpy()
    return np.ascontiguousarray(products.T)


def kth_smallest(values: NDArray[np.float64], k: int) -> float:
    """`np.partition(values, k)[k]`, about 4x faster on large arrays: a strided sample brackets
    the k-th value, one pass counts what lies below the bracket and only the values inside it
    are partitioned. A bracket that missed (unlucky sample, NaN) falls back to the full
    partition, so the answer is always exact."""
    n = values.size
    if n < KTH_SAMPLE * 8:
        return float(np.partition(values, k)[k])
    sample = np.sort(values[:: n // KTH_SAMPLE])
    at = k * sample.size // n
    margin = 2 * int(math.sqrt(sample.size)) + 1  # >= 4 standard deviations of a sample rank
    lo = sample[max(0, at - margin)]
    hi = sample[min(sample.size - 1, at + margin)]
    below = int(np.count_nonzero(values < lo))
    inside = np.compress((values >= lo) & (values <= hi), values)  # 3x faster than [mask]
    if below <= k < below + inside.size:
        return float(np.partition(inside, k - below)[k - below])
    return float(np.partition(values, k)[k])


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
    # torch's top-k is 4x faster than a full argpartition; NaN ranks (which it puts first
    # and argpartition last) take the slow road.
    best = torch.topk(torch.from_numpy(scores.rank), candidates, sorted=False).indices.numpy()
    if np.isnan(scores.rank[best]).any():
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


def _merge_overlaps(flat: dict[str, NDArray], entries: NDArray[np.int64],
                    chunk_table: list[Chunk]) -> tuple[dict[str, NDArray], _Merge | None]:
    """Sum the accumulators of entries that land in the same map cell.

    `entries` gives each entry's position in `chunk_table`'s slots laid end to end. Entries are
    grouped by a stable sort of their cells, so each group's sums run in entry order (as a
    `bincount` would add them) one position at a time: cells seen by one layer are copied.
    """
    cells = flat["cells"]
    if cells.shape[0] == 0:
        return flat, None
    keys = pack_cells(cells)
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    starts_new = np.empty(keys.size, bool)
    starts_new[0] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=starts_new[1:])
    if np.all(starts_new):
        return flat, None
    starts = np.flatnonzero(starts_new)
    first = order[starts]
    # Per entry in sorted order: its group (map cell) and its place in the group.
    group = np.cumsum(starts_new) - 1
    position = np.arange(keys.size) - starts[group]
    out = {
        "cells": cells[first],
        "cohw": flat["cohw"][first],
        "weight": flat["weight"][first],
        "s_norm": flat["s_norm"][first],
        "mask": np.bitwise_or.reduceat(flat["mask"][order], starts),
    }
    steps = [(order[position == r], group[position == r]) for r in range(1, position.max() + 1)]
    for at, into in steps:
        out["cohw"][into] += flat["cohw"][at]
        out["weight"][into] += flat["weight"][at]
    # |sum S_l| needs the vectors of the cells seen by several layers.
    counts = np.diff(np.append(starts, keys.size))
    several = counts > 1
    in_shared = np.flatnonzero(several[group])
    out["s_norm"][several] = _shared_norms(
        flat["s_norm"], entries, chunk_table, order[in_shared], position[in_shared],
        (np.cumsum(several) - 1)[group[in_shared]], int(np.count_nonzero(several)))
    return out, _Merge(first, steps)


def _shared_norms(s_norm: NDArray[np.float64], entries: NDArray[np.int64],
                  chunk_table: list[Chunk], rows: NDArray[np.int64],
                  position: NDArray[np.int64], target: NDArray[np.int64],
                  count: int) -> NDArray[np.float32]:
    """|sum of S = s_norm * direction| (float32) over the `rows` of each of `count` cells.

    Row i goes into cell `target[i]` as its `position[i]`-th term. The vectors are gathered
    one chunk and one position at a time (first terms copied, later ones added in position
    order), so no (rows x D) array is ever built: each block is converted and added in cache.
    """
    starts = np.cumsum([0] + [chunk.size for chunk in chunk_table])
    where = entries[rows]
    chunk_of = np.searchsorted(starts, where, side="right") - 1
    by = np.lexsort((chunk_of, position))
    chunk_of, position = chunk_of[by], position[by]
    bounds = np.flatnonzero(np.diff(position * len(chunk_table) + chunk_of, prepend=-1,
                                    append=-1))
    local = torch.from_numpy(where[by] - starts[chunk_of])
    scale = torch.from_numpy(s_norm[rows[by]].astype(np.float32))
    into = torch.from_numpy(target[by])
    sums = torch.empty((count, chunk_table[0].dim))
    for lo, hi in itertools.pairwise(bounds):
        block = torch.from_numpy(chunk_table[int(chunk_of[lo])].direction).index_select(
            0, local[lo:hi]).float()
        block *= scale[lo:hi, None]
        if position[lo] == 0:
            sums.index_copy_(0, into[lo:hi], block)
        else:
            sums.index_add_(0, into[lo:hi], block)
    return np.linalg.norm(sums.numpy(), axis=1)


def _empty_scores(resolution_m: float) -> CellScores:
    z = np.zeros(0)
    return CellScores(cells=np.zeros((0, 2), np.int64), cosine=z, coherence=z, confidence=z,
                      heat=z, rank=z, resolution_m=resolution_m)
