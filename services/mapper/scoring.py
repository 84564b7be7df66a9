"""Language queries against cell layers: per-cell cosine, heatmap H = s * coh, navigation targets.

A map may hold several layers (one per rover and memory), each in its own frame and placed in the
map frame by a planar transform. Scoring composes them exactly: where layers overlap in one map
cell, their accumulators add (S = sum S_l, W = sum W_l, masks OR), so the cosine is
q . sum S_l / |sum S_l|. Only the overlapping cells need their vectors gathered; every other cell
costs one read of its float16 vector per batch of queries: a matrix-vector product per query at
memory speed for a few queries, one float32 matrix product for more (`_run_dot_jobs`), and none
for a question asked again while the cell's chunk is unchanged (`DotCache`).
"""

from __future__ import annotations

import functools
import itertools
import math
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Executor, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, replace
from typing import TypeVar

import numpy as np
import torch
from numpy.typing import NDArray

from crossmaps.services.mapper import rules
from crossmaps.services.mapper.cells import (
    PRODUCT_DTYPES,
    CellLayer,
    Chunk,
    codes_float16,
    pack_cells,
)
from crossmaps.shared.calibration import TargetCalibration, load_calibration
from crossmaps.shared.config import FusionConfig, MappingConfig
from crossmaps.shared.geometry import cell_centre, cell_of, yaw_of
from crossmaps.shared.memory import give_back_freed

T = TypeVar("T")
_LN2 = math.log(2.0)

DOT_PARTS = 2
"""With an executor, the dot products of a pass run as this many parts (one per core here)."""


def pass_pool(threads: int, name: str) -> ThreadPoolExecutor:
    """The executor a pass runs its parts on: each thread keeps torch (and OpenMP under it) to
    itself. The pool's threads are the parallelism; a matrix product fanning out to OpenMP's
    threads as well would oversubscribe the cores, and its last bits would depend on the team
    it got (OpenMP's thread count is per calling thread), so a question asked alone and in a
    batch would not score the same."""
    return ThreadPoolExecutor(threads, thread_name_prefix=name,
                              initializer=torch.set_num_threads, initargs=(1,))


GEMM_MIN_QUERIES = 4
"""From this many queries on, a pass over a chunk converts its vectors to float32 once and does
one matrix product for all the queries; below it, one matrix-vector product per query in the
storage dtype is cheaper (measured on a 2-core AMD EPYC: even at 3 queries)."""
KTH_SAMPLE = 2048
"""Values sampled to bracket a quantile (`kth_smallest`)."""
SLOT_BITS = 20
"""An entry's uid is its slot's stamp << SLOT_BITS | its slot (so chunk_cells <= 1024)."""
TILE_CELLS = 8
"""Where layers overlap or turn, cells compose in map-frame tiles of this many cells a side
(`_MapChunk`), each composed again only when an entry landing in it changed: a frame rewrites
a few cells of a storage chunk, and a tile of 64 cells bounds what that costs (a tile the
size of a 32-cell storage chunk made a frame recompose 40 % of a four-rover map)."""
COMPOSE_BATCH_TILES = 2048
"""Map tiles composed in one batch (`ScoringCache._compose`): ~130k cells, whose working
arrays (~500 bytes an entry) stay near 70 MB whatever the map's size."""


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
    cosine: NDArray[np.float32]
    """float32, as every per-cell score here: a pass over 100k cells per query moves half the
    bytes, and scores need no more than 7 digits."""
    coherence: NDArray[np.float32]
    """Shaped coherence (the raw one when shaping is off)."""
    confidence: NDArray[np.float32]
    heat: NDArray[np.float32]
    """H = cosine * coherence."""
    rank: NDArray[np.float32]
    """max(0, cosine - background) * coherence * confidence: how targets are ordered."""
    resolution_m: float
    candidates: NDArray[np.int64] | None = None
    """Where known, the indices of the best-ranked cells in no order (`best_ranked`), found
    for a whole batch of queries in one call: `top_targets` looks among them."""
    rank_weight: NDArray[np.float32] | None = None
    """Where known (a memory's pass), coherence x confidence as `rank` was weighted with, so
    that a mapper shard ranks again with a background taken over every shard's cells
    (`services/mapper/sharding.py`), exactly as one map would."""

    def __len__(self) -> int:
        return int(self.cells.shape[0])


@dataclass(frozen=True)
class Target:
    """A place to go: a cell centre, its score H and confidence, and the calibrated probability
    that it is the thing asked for (`crossmaps.shared.calibration`)."""

    x_m: float
    y_m: float
    score: float
    confidence: float
    memory: str
    probability: float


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
                      executor: Executor | None = None,
                      cache: ScoringCache | None = None,
                      candidates: int = 0,
                      region_m: tuple[float, float, float, float] | None = None
                      ) -> list[CellScores]:
    """Score every cell against k text embeddings (k x D) in one pass over the map.

    The per-cell bookkeeping (decay, coherence, confidence, overlaps) is done once per chunk
    and map tile and shared by the k queries; the dot products are one pass over each chunk's
    vectors whatever k is (see `_run_dot_jobs`). With an `executor`, the dot products run in
    DOT_PARTS parts beside the bookkeeping, and the k queries' scores are finished in parallel
    (numpy and torch release the GIL): the same numbers, sooner. With a `cache`, the
    bookkeeping is done again only for the chunks that changed since its last pass and the map
    chunks their cells land in (`ScoringCache`), and a question asked before is multiplied only
    with the chunks that changed since. With `candidates`, each query's that many best-ranked
    cells are found for all k at once (`best_ranked`).

    With `region_m`, only the chunks whose placed footprint meets that box are read, and the
    bookkeeping is done for them alone: every cell inside the box composes from exactly those
    chunks, so its cosine, coherence, confidence and heat are the full pass's; the cells
    around it are partial and the background of `rank` is the region's, so the caller keeps
    the box's cells and draws their heat (an XYZ tile), at a cost that follows the box, not
    the map. A `cache` then serves that region only (one per box: the caller keeps them).
    """
    queries = np.stack([unit_query(q) for q in np.atleast_2d(text_embeddings)])
    for p in placed:
        if p.layer.dim != queries.shape[1]:
            raise ValueError(f"query width {queries.shape[1]} != map's {p.layer.dim}")
    layers = _occupied(placed)
    if region_m is not None:
        layers = chunks_meeting(layers, region_m)
    if not layers:
        return [_empty_scores(config.fusion.resolution_m) for _ in queries]
    chunks = [chunk for _, layer_chunks in layers for chunk in layer_chunks]
    # Products in the storage dtype, as its matrix-vector product gives them (see _run_dot_jobs).
    dtype = layers[0][0].layer.dtype
    if any(p.layer.dtype != dtype for p, _ in layers):
        raise ValueError("the layers of one map must share one storage dtype")
    products = np.empty((queries.shape[0], sum(chunk.size for chunk in chunks)),
                        PRODUCT_DTYPES[np.dtype(dtype)])
    jobs = (cache.dots.recall(queries, chunks, products) if cache is not None
            else _all_dot_jobs(chunks))
    parts = _split_jobs(jobs, queries.shape[0], DOT_PARTS if executor is not None else 1)
    dots = [_start(executor, functools.partial(_run_dot_jobs, part, queries, products))
            for part in parts]
    try:
        state = (cache if cache is not None else ScoringCache()).state(layers, now_s, config)
    finally:
        wait(dots)  # the caller's lock must cover every read of the map
    for part in dots:
        part.result()
    if cache is not None:
        cache.dots.remember(queries, chunks, products)
    if state.columns is not None:  # the kept entries in merge order
        qs = torch.from_numpy(products).index_select(
            1, torch.from_numpy(state.columns)).float().numpy()
    else:
        qs = torch.from_numpy(products).float().numpy()  # numpy's float16 casts: 10x slower
    qs *= state.scale
    if state.alive is not None:
        qs = np.compress(state.alive, qs, axis=1)
    if state.merge is not None:
        qs = state.merge.apply(qs)
    # The k queries' scores as rows of one array each: a handful of numpy calls for all.
    with np.errstate(divide="ignore", invalid="ignore"):
        cosine = np.divide(qs, state.norm, out=qs)
    if not state.everywhere_positive:
        cosine = np.where(state.norm > 0, cosine, np.float32(0.0))
    np.clip(cosine, -1.0, 1.0, out=cosine)
    quantile = config.query.target_contrast_quantile
    backgrounds = np.zeros((cosine.shape[0], 1), np.float32)
    if quantile is not None and cosine.shape[1]:
        sample = cosine[:, ::contrast_stride(cosine.shape[1], config)]
        k = min(sample.shape[1] - 1, int(quantile * sample.shape[1]))
        rows = range(cosine.shape[0])
        backgrounds[:, 0] = list(executor.map(lambda j: kth_smallest(sample[j], k), rows)
                                 if executor is not None and len(rows) > 1
                                 else (kth_smallest(sample[j], k) for j in rows))
    rank = cosine - backgrounds
    np.maximum(rank, 0.0, out=rank)
    rank *= state.rank_weight
    heat = cosine * state.coherence
    best = best_ranked(rank, candidates)
    return [CellScores(cells=state.cells["cells"], cosine=cosine[j], coherence=state.coherence,
                       confidence=state.confidence, heat=heat[j], rank=rank[j],
                       resolution_m=config.fusion.resolution_m,
                       candidates=None if best is None else best[j],
                       rank_weight=state.rank_weight)
            for j in range(len(queries))]


def contrast_stride(cells: int, config: MappingConfig) -> int:
    """Every how many cells the background quantile samples (`target_contrast_cells`)."""
    most = config.query.target_contrast_cells
    return 1 if most is None or cells <= most else -(-cells // most)


def candidate_count(k: int) -> int:
    """How many of the best-ranked cells `top_targets` looks among for k targets: enough that
    cells skipped for lying near a better target rarely exhaust them."""
    return max(64, 64 * k)


def best_ranked(rank: NDArray[np.float32], count: int) -> NDArray[np.int64] | None:
    """Per row of (k, N) ranks, the indices of its `count` (at most N) highest, in no order;
    None for no count. One torch top-k over the rows is 2x faster than one call per row, and
    4x faster than argpartition."""
    count = min(count, rank.shape[1])
    if count <= 0:
        return None
    return torch.topk(torch.from_numpy(rank), count, dim=1, sorted=False).indices.numpy()


def with_candidates(scores: list[CellScores], count: int) -> list[CellScores]:
    """`scores` with their `count` best-ranked cells found in one call (rows of one size)."""
    if count <= 0 or not scores or len({len(s) for s in scores}) != 1 or len(scores[0]) == 0:
        return scores
    best = best_ranked(np.stack([s.rank for s in scores]), count)
    assert best is not None
    return [replace(s, candidates=b) for s, b in zip(scores, best, strict=True)]


@dataclass(frozen=True)
class _DotJob:
    """Dot products still to compute: some queries (`rows`, None for all) with one chunk's
    occupied slots, into the pass's products from column `start`."""

    chunk: Chunk
    start: int
    rows: NDArray[np.int64] | None

    def cost(self, queries: int) -> int:
        return self.chunk.size * (queries if self.rows is None else self.rows.size)


def _all_dot_jobs(chunks: list[Chunk]) -> list[_DotJob]:
    """Every query with every chunk: a pass without a `DotCache`."""
    jobs, start = [], 0
    for chunk in chunks:
        jobs.append(_DotJob(chunk, start, None))
        start += chunk.size
    return jobs


def _split_jobs(jobs: list[_DotJob], queries: int, parts: int) -> list[list[_DotJob]]:
    """`jobs` in order, cut into at most `parts` runs of about as much work each."""
    costs = np.cumsum([job.cost(queries) for job in jobs])
    if not jobs or costs[-1] == 0:
        return [jobs] if jobs else []
    part_of = np.minimum(parts - 1, (costs - 1) * parts // costs[-1])
    return [[job for job, at in zip(jobs, part_of, strict=True) if at == part]
            for part in range(parts) if np.any(part_of == part)]


def _run_dot_jobs(jobs: list[_DotJob], queries: NDArray[np.float32],
                  products: NDArray[np.floating]) -> None:
    """Each job's products into `products` (the jobs' columns only: jobs never overlap).

    Queries and products are in the storage dtype. Few queries: a torch matrix-vector product
    per query in that dtype (for float16 it converts and multiplies in one pass at memory
    speed). More: each chunk's vectors are converted once into a reused float32 buffer (it
    stays in cache) and multiplied by all the queries in one BLAS matrix product (a float16
    matrix product is 5x slower on a CPU; queries x vectors^T is 3x faster in torch than
    vectors x queries^T, and 10 % faster than numpy's), whose products are rounded to the
    storage dtype as the matrix-vector product rounds them: a query scores the same (to one
    rounding step of that dtype) however it is batched. One loop, no call per chunk: a pass
    over a 100k-cell map is a hundred chunks.
    """
    out = torch.from_numpy(products)
    rounded = torch.from_numpy(queries).to(out.dtype)
    rows_of_all = list(rounded)
    buffer = torch.empty((max((job.chunk.size for job in jobs), default=0), queries.shape[1]))
    for job in jobs:
        n = job.chunk.size
        block = torch.from_numpy(job.chunk.direction[:n])
        if block.dtype == torch.int8:  # codes are exact in float16 (see `cells.quantize`)
            block = codes_float16(block)
        if job.rows is None:
            target, q, rows = out[:, job.start:job.start + n], rounded, rows_of_all
        else:
            q = rounded[torch.from_numpy(job.rows)]
            target, rows = torch.empty((q.shape[0], n), dtype=out.dtype), list(q)
        if len(rows) < GEMM_MIN_QUERIES:
            for j, row in enumerate(rows):
                torch.mv(block, row, out=target[j])
        elif block.dtype == torch.float32:
            torch.mm(q, block.T, out=target)
        else:
            target.copy_(torch.mm(q.float(), buffer[:n].copy_(block).T))
        if job.rows is not None:
            out[torch.from_numpy(job.rows), job.start:job.start + n] = target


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

    first: NDArray[np.integer]
    steps: list[tuple[NDArray[np.integer], NDArray[np.integer]]]

    def apply(self, qs: NDArray[np.float32]) -> NDArray[np.float32]:
        # np.take and torch's index_add_ (one addition per cell and step, as += does): 2-3x
        # faster than numpy's indexing along the second axis.
        merged = np.take(qs, self.first, axis=1)
        into_cells, entries = torch.from_numpy(merged), torch.from_numpy(qs)
        for at, into in self.steps:
            into_cells.index_add_(1, torch.from_numpy(into),
                                  torch.index_select(entries, 1, torch.from_numpy(at)))
        return merged


@dataclass(frozen=True)
class _CellState:
    """What a pass needs of the cells whatever the queries: one entry per map cell."""

    cells: dict[str, NDArray]
    """cells, s_norm (float32: the cosines' divisor, `norm`), weight, mask (the coherence
    weights are spent in `coherence`)."""
    scale: NDArray[np.float32]
    """Per entry the pass gathers: the dot products' factor."""
    alive: NDArray[np.bool_] | None
    """Entries kept of every occupied slot (in layer and chunk order), None for all."""
    columns: NDArray[np.integer] | None
    """Where overlaps are composed: the product column of each entry, in merge order (the
    entries `alive` would keep, gathered instead; int32 where the columns fit); None: every
    slot in order."""
    merge: _Merge | None
    """How kept entries fold into cells, None where each is a cell of its own."""
    norm: NDArray[np.float32]
    """|S| per cell (relative to the pass's reference time): the cosines' divisor."""
    coherence: NDArray[np.float32]
    confidence: NDArray[np.float32]
    rank_weight: NDArray[np.float32]
    """coherence x confidence: what a cell's rank is scaled by."""
    everywhere_positive: bool
    """Whether every cell's |S| > 0 (else the cosine is 0 where it is not)."""
    layout: CellLayout | None = None
    """How the cells fall into groups, for a pass that scores only some (`pruning`)."""


@dataclass(frozen=True)
class CellLayout:
    """How a pass's cells and entries fall into groups: one per chunk of a single layer (its
    alive slots are its cells), one per map tile (`TILE_CELLS`) where layers compose. A
    group's cells are a contiguous range of the pass's cells, its entries a contiguous range
    of the entries the pass gathers (slots of the pass's chunks in order for a single layer;
    merge order where layers compose), so a pass over some groups computes their cells
    exactly as a full pass."""

    cell_bounds: NDArray[np.int64]
    """(G + 1,) group g's cells are [cell_bounds[g], cell_bounds[g + 1])."""
    entry_bounds: NDArray[np.int64]
    """(G + 1,) group g's entries are [entry_bounds[g], entry_bounds[g + 1])."""
    entry_cell: NDArray[np.integer] | None = None
    """Where layers compose: each entry's cell (an index into the pass's cells; int32 where
    they fit)."""
    position: NDArray[np.int16] | None = None
    """Where layers compose: each entry's place among its cell's entries."""


def chunks_meeting(layers: list[tuple[PlacedLayer, list[Chunk]]],
                   region_m: tuple[float, float, float, float]
                   ) -> list[tuple[PlacedLayer, list[Chunk]]]:
    """Of each layer, the chunks whose placed footprint (grown by a cell: placing a cell's
    centre moves it by up to half a diagonal) meets the box [x0, y0, x1, y1]. A layer placed
    by whole cells (no turn, a shift of whole cells) moves each cell's centre onto its map
    cell's: there the footprint is its cells' centres (half a cell inside its edges), and a
    box on the chunk grid (an XYZ tile) reads its own chunks, not the ring around them too
    (64 chunks, not 100, for a tile of 8 x 8)."""
    x0, y0, x1, y1 = region_m
    kept = []
    for p, chunks in layers:
        resolution = p.layer.resolution_m
        side_m = p.layer.chunk_cells * resolution
        keys = np.array([chunk.key for chunk in chunks], np.float64).reshape(-1, 2)
        corners = np.stack([keys + offset for offset in ((0, 0), (1, 0), (0, 1), (1, 1))],
                           axis=1) * side_m
        placed_corners = corners @ p.map_T_layer[:2, :2].T + p.map_T_layer[:2, 3]
        shift = p.map_T_layer[:2, 3] / resolution
        whole_cells = (np.array_equal(p.map_T_layer[:2, :2], np.eye(2))
                       and bool(np.all(np.abs(shift - np.round(shift)) < 1e-6)))
        # Half a cell in, less a millionth of a cell for the arithmetic of placing.
        margin = (-0.5 + 1e-6) * resolution if whole_cells else resolution
        low = placed_corners.min(axis=1) - margin
        high = placed_corners.max(axis=1) + margin
        meets = (low[:, 0] <= x1) & (high[:, 0] >= x0) & (low[:, 1] <= y1) & (high[:, 1] >= y0)
        inside = [chunk for chunk, hit in zip(chunks, meets.tolist(), strict=True) if hit]
        if inside:
            kept.append((p, inside))
    return kept


def _occupied(placed: list[PlacedLayer]) -> list[tuple[PlacedLayer, list[Chunk]]]:
    """The layers that hold cells, each with its occupied chunks."""
    layers = []
    for p in placed:
        chunks = [chunk for chunk in p.layer if chunk.size]
        if chunks:
            layers.append((p, chunks))
    return layers


REFERENCE_HALF_LIVES = 64
"""Decaying accumulators are kept relative to a reference time: the pass's time rounded down to
this many half-lives. Decay factorises, 2^(-(now - t)/h) = 2^(-(now - ref)/h) 2^((t - ref)/h), so
a cell's composed S, W and coherence weight are sums of terms that do not depend on `now` but
through one common factor, which cancels in the cosine and the coherence: the composed state
survives the clock moving on. The terms' factors stay within 2^64 (float64 and float32 hold
them); the state is rebuilt when the reference moves (every 32 min at a 30 s half-life)."""


def reference_time(now_s: float, half_life_s: float) -> float:
    """The reference time of a pass at `now_s` (see REFERENCE_HALF_LIVES)."""
    if not math.isfinite(half_life_s):
        return 0.0
    period = REFERENCE_HALF_LIVES * half_life_s
    return math.floor(now_s / period) * period


def _pid(layer: CellLayer, chunk: Chunk) -> int:
    """A chunk of a layer as one integer, ordered as layers and chunks were made."""
    return (layer.serial << 32) | chunk.serial


_COMPOSED_FIELDS = ("x", "y", "keys", "uids", "mask", "s_norm", "cohw", "weight", "dot_scale")
"""The columns of `_ChunkPart.rows`: int64 to "mask", float64 bits from "s_norm" on."""


@dataclass
class _ChunkPart:
    """One chunk's entries as a pass needs them, under one placement (read-only arrays)."""

    pid: int
    order_key: tuple
    """Where its entries stand among a cell's (its layer's `order_key`, then its chunk key)."""
    chunk: Chunk
    version: tuple
    cells: NDArray[np.int32]
    """(n, 2) map-frame cells, int32 (`pack_cells` takes 32-bit indices: 8 bytes an entry
    saved; read as int64 where packed)."""
    s_norm: NDArray[np.floating]
    cohw: NDArray[np.floating]
    weight: NDArray[np.floating]
    """Relative to the reference time where the layer decays (see REFERENCE_HALF_LIVES):
    float64 where decay scaled them, else the stored float32 (exact in float64, and half the
    bytes: 12 an entry); every use reads them as float64 (`rows`, `alive`)."""
    mask: NDArray[np.integer]
    """Viewpoint bins turned to the map frame."""
    decays: bool
    uids: NDArray[np.int64]
    """Per entry, its vector's version when the part was made: its slot's stamp <<
    SLOT_BITS | its slot (kept, not read later: the chunk's stamps move on with its writes)."""
    _by_map_chunk: dict[int, NDArray[np.int32]] | None = None
    _sorted_weight: NDArray[np.float64] | None = None
    _coherence: NDArray[np.float32] | None = None

    def coherence(self, config: MappingConfig) -> NDArray[np.float32]:
        """Each entry's shaped coherence on its own (what a cell of one entry has), made when
        first read and kept: only a single layer's state reads it (where layers compose it
        comes from the composed sums), so a composed map keeps none (4 bytes an entry). The
        config is the part's cache's, whose parts are dropped when it changes."""
        if self._coherence is None:
            coherence = rules.shaped_coherence(
                rules.coherence(self.s_norm.astype(np.float64), self.cohw.astype(np.float64)),
                config.promotion).astype(np.float32)
            coherence.flags.writeable = False
            self._coherence = coherence
        return self._coherence

    @property
    def keys(self) -> NDArray[np.int64]:
        """Packed map cells (made when read: 8 bytes an entry not kept)."""
        return pack_cells(self.cells.astype(np.int64))

    @property
    def dot_scale(self) -> NDArray[np.float64]:
        """What an entry's stored dot product is multiplied by: s_norm, times the code scale
        of int8 storage (whose products are of the codes). Made when read from the chunk's
        scales, which are this part's while the part is current (its version is the
        chunk's); an older part's are never read (`changed_since` compares s_norm and the
        uids, which a new code scale changes)."""
        s_norm = self.s_norm.astype(np.float64)
        code_scale = self.chunk.code_scale
        return s_norm if code_scale is None else s_norm * code_scale[:self.s_norm.size]

    def rows(self) -> NDArray[np.int64]:
        """Per entry, everything composing reads of it as one row of 64-bit words
        (`_COMPOSED_FIELDS`; floats as their bits, the mask widened): a tile's entries are
        gathered with one index per part, not one per field. Made for each composition, not
        kept: 72 bytes an entry, a gigabyte for a 10 M-cell map."""
        rows = np.empty((self.keys.size, len(_COMPOSED_FIELDS)), np.int64)
        rows[:, 0:2] = self.cells
        rows[:, 2] = self.keys
        rows[:, 3] = self.uids
        rows[:, 4] = self.mask
        for j, name in enumerate(("s_norm", "cohw", "weight", "dot_scale"), start=5):
            rows[:, j] = getattr(self, name).astype(np.float64).view(np.int64)
        return rows

    def alive(self, threshold: float) -> NDArray[np.bool_]:
        # A numpy float64 threshold: float32 weights compare as float64 (a Python float
        # would be cast to float32 under NEP 50).
        return (self.weight >= np.float64(threshold)) & (self.s_norm > 0)

    def changed_since(self, old: _ChunkPart) -> tuple[NDArray[np.int64], NDArray[np.int64]] | None:
        """The entries whose part in the composition differs from `old`'s (an earlier part
        of the same chunk): of this part and of `old`, those whose cell, vector (uid) or any
        composed figure differs bit for bit, and the slots only one of them has. None where
        the parts cannot be compared entry by entry (another placement or order): all differ.
        A tile whose entries are all unchanged composes to the same bits (see
        `_compose_map_chunks`), so only the tiles these land in need composing again."""
        if old.version[2:4] != self.version[2:4] or old.order_key != self.order_key:
            return None
        m = min(old.uids.size, self.uids.size)
        differ = (old.uids[:m] != self.uids[:m]) | (old.cells[:m] != self.cells[:m]).any(axis=1)
        for name in ("s_norm", "cohw", "weight"):  # dot_scale: s_norm and the uid's code
            a, b = getattr(old, name)[:m], getattr(self, name)[:m]
            bits = np.int64 if a.itemsize == 8 else np.int32
            differ |= a.view(bits) != b.view(bits)
        differ |= old.mask[:m] != self.mask[:m]
        changed = np.flatnonzero(differ)
        return (np.concatenate([changed, np.arange(m, self.uids.size)]),
                np.concatenate([changed, np.arange(m, old.uids.size)]))

    def tiles_of(self, entries: NDArray[np.int64]) -> list[int]:
        """The packed tiles (`TILE_CELLS`) the given entries land in."""
        return np.unique(_tile_keys(self.cells[entries])).tolist()

    def by_map_chunk(self) -> dict[int, NDArray[np.int64]]:
        """Entries (ascending) per packed map tile (`TILE_CELLS`) they land in."""
        if self._by_map_chunk is None:
            where = _tile_keys(self.cells)
            order = np.argsort(where, kind="stable")
            bounds = np.flatnonzero(np.diff(where[order], prepend=where[order[0]] - 1,
                                            append=where[order[-1]] + 1))
            order = order.astype(np.int32)  # slots < 2^SLOT_BITS: 4 bytes an entry saved
            self._by_map_chunk = {int(where[order[lo]]): order[lo:hi]
                                  for lo, hi in itertools.pairwise(bounds)}
        return self._by_map_chunk

    def crossing(self, a: float, b: float) -> NDArray[np.int64]:
        """Entries whose weight lies in [min(a, b), max(a, b)): those alive at one threshold
        and not at the other."""
        if self._sorted_weight is None:
            order = np.argsort(self.weight, kind="stable")
            self._sorted_weight = np.stack([self.weight[order], order.astype(np.float64)])
        lo, hi = min(a, b), max(a, b)
        at = np.searchsorted(self._sorted_weight[0], [lo, hi])
        return self._sorted_weight[1, at[0]:at[1]].astype(np.int64)


def _tile_keys(cells: NDArray[np.integer]) -> NDArray[np.int64]:
    """The packed map tile (`TILE_CELLS`) of each (n, 2) cell."""
    return pack_cells(np.floor_divide(cells.astype(np.int64), TILE_CELLS))


def _chunk_part(p: PlacedLayer, chunk: Chunk, version: tuple, reference_s: float,
                now_s: float, config: MappingConfig) -> _ChunkPart:
    fusion = config.fusion
    n = chunk.size
    records = chunk.scalars[:n]
    # The chunk's cells are not cached on it (the part keeps its own, in int32).
    cells = place_cells(chunk.cells(keep=False), p.layer.resolution_m,
                        p.map_T_layer).astype(np.int32)
    kept = {name: records[field].copy() for name, field in (
        ("s_norm", "s_norm"), ("cohw", "coherence_weight"), ("weight", "weight"))}
    s_norm, cohw, weight = (kept[name].astype(np.float64) for name in kept)
    if p.decays and math.isfinite(fusion.stm_half_life_s):
        # A stamp after `now` decays nothing, as `rules.decay_factor` has it.
        stamps = np.minimum(records["last_seen_s"], now_s)
        factor = np.exp((stamps - reference_s) * (_LN2 / fusion.stm_half_life_s))
        weight *= factor
        kept["weight"] = weight
        if fusion.decay_embedding:
            s_norm *= factor
            cohw *= factor
            kept["s_norm"], kept["cohw"] = s_norm, cohw
    shift = bin_shift(p.map_T_layer, fusion.viewpoint_bins)
    mask = records["viewpoints"].copy()  # a snapshot: the chunk's records change in place
    if shift:
        mask = rules.rotate_mask(mask, shift, fusion.viewpoint_bins)
    uids = (chunk.slot_stamps[:n] << SLOT_BITS) | np.arange(n)
    part = _ChunkPart(_pid(p.layer, chunk), (p.layer.order_key, chunk.key), chunk, version,
                      cells, kept["s_norm"], kept["cohw"], kept["weight"], mask, p.decays, uids)
    for array in (cells, *kept.values(), mask, uids):
        array.flags.writeable = False
    return part


_CELL_FIELDS = ("cells", "s_norm", "weight", "mask", "coherence")
_ENTRY_FIELDS = ("entry_part", "entry_slot", "entry_scale", "entry_position")
_PAIR_FIELDS = ("pair_uids", "pair_cosine")


@dataclass(frozen=True)
class _TileBlock:
    """The composed state of some map-frame tiles (`TILE_CELLS` a side, the unit a change
    recomposes) laid end to end, by tile: per cell the sums over every entry landing there,
    and the entries in merge order (cell by cell, each cell's in the canonical order of
    layers, chunks and slots). Tile i's cells are [cell_bounds[i], cell_bounds[i + 1]), its
    entries and pairs alike."""

    cells: NDArray[np.int64]
    s_norm: NDArray[np.float32]
    """|S| (in float32, as the cosines divide by it)."""
    weight: NDArray[np.float64]
    mask: NDArray[np.integer]
    coherence: NDArray[np.float32]
    entry_part: NDArray[np.int32]
    """Each entry's part, by its number in the cache (`ScoringCache._numbers`: 4 bytes an
    entry, where its pid took 8)."""
    entry_slot: NDArray[np.int32]
    """Each entry's slot in its chunk (< 2^SLOT_BITS)."""
    entry_scale: NDArray[np.float32]
    entry_position: NDArray[np.int16]
    """Each entry's place among its cell's entries (0 for the first: a cell's entries come
    together, cell by cell, so this is also where each entry's cell is)."""
    pair_uids: NDArray[np.int64]
    """(2, pairs) the uids of the two terms of each pair of entries sharing a cell."""
    pair_cosine: NDArray[np.float64]
    cell_bounds: NDArray[np.int64]
    entry_bounds: NDArray[np.int64]
    pair_bounds: NDArray[np.int64]

    def field(self, name: str, lo: int, hi: int) -> NDArray:
        """Field `name` of tiles lo..hi-1 (a view)."""
        if name in _CELL_FIELDS:
            return getattr(self, name)[self.cell_bounds[lo]:self.cell_bounds[hi]]
        if name in _ENTRY_FIELDS:
            return getattr(self, name)[self.entry_bounds[lo]:self.entry_bounds[hi]]
        return getattr(self, name)[..., self.pair_bounds[lo]:self.pair_bounds[hi]]


class _MapChunk:
    """One map-frame tile's composed state: its place in a `_TileBlock` (its batch's, then
    the assembled state's). One small object a tile, not a view a field: a 10 M-cell map has
    160,000 tiles, and eleven views each were ~18 bytes a cell."""

    __slots__ = ("at", "block")

    def __init__(self, block: _TileBlock, at: int) -> None:
        self.block, self.at = block, at

    def __getattr__(self, name: str) -> NDArray:
        if name in _CELL_FIELDS or name in _ENTRY_FIELDS or name in _PAIR_FIELDS:
            return self.block.field(name, self.at, self.at + 1)
        raise AttributeError(name)


def _tile_runs(tiles: list[_MapChunk]) -> list[tuple[_TileBlock, int, int]]:
    """The tiles as runs of consecutive tiles of one block: (block, first, end)."""
    runs: list[tuple[_TileBlock, int, int]] = []
    for m in tiles:
        if runs and runs[-1][0] is m.block and runs[-1][2] == m.at:
            runs[-1] = (m.block, runs[-1][1], m.at + 1)
        else:
            runs.append((m.block, m.at, m.at + 1))
    return runs


class PairCosines:
    """How many cosines between the stored directions of entries sharing a cell were reused
    from the last pass (a pair is reused while both its terms are the same vectors: see
    `_ChunkPart.uids`) or computed. The cosines themselves live with their map tile."""

    def __init__(self, count: Callable[[], int] = lambda: 0) -> None:
        self.hits = 0
        self.misses = 0
        self._count = count

    def __len__(self) -> int:
        """Pairs kept (the current state's)."""
        return self._count()


class ScoringCache:
    """What the passes over one memory of a map share, so that a pass costs what changed.

    Per chunk and placement, its entries as a pass needs them (`_ChunkPart`, kept while the
    chunk's stamp and size, the placement and the reference time stay); where layers overlap
    or turn, the composed state of every map-frame tile (`_MapChunk`, `TILE_CELLS` a side),
    computed again only for the tiles where an entry changed, came, went or crossed the weight
    threshold as the
    clock moved; the last pass's state while nothing changed at all (`prepare` lets a server
    compute it while a batch of queries gathers); and the recent questions' dot products
    (`DotCache`). A pass with a cache scores exactly (array_equal) as one without: both run
    the same composition, one over what changed, the other over everything. One pass at a
    time.
    """

    def __init__(self, cosines_from: ScoringCache | None = None) -> None:
        self.dots = DotCache()
        self._cosines_from = cosines_from
        """Another cache of the same map (a region's: its memory's whole-map cache) whose
        tiles' pair cosines a tile composed here reuses: a pair is its two vectors' uids, the
        same in any cache of the map, so a cold region costs no cosine the map has."""
        self._parts: dict[int, _ChunkPart] = {}
        self._map_chunks: dict[int, _MapChunk] = {}
        self._members: dict[int, set[int]] = {}
        """Per map tile, the parts with entries there."""
        self._numbers: dict[int, int] = {}
        """A number per part pid that a tile's entries name (`_MapChunk.entry_part`), given
        in turn and kept while the tiles are; dropped with them."""
        self._thresholds: dict[bool, float] = {}
        self._composed = False
        """Whether the tiles' states are those of `_parts` (the last pass composed)."""
        self._context: tuple | None = None
        self._signature: tuple | None = None
        self._state: _CellState | None = None
        self.cosines = PairCosines(lambda: sum(
            int(block.pair_bounds[hi] - block.pair_bounds[lo])
            for block, lo, hi in _tile_runs(list(self._map_chunks.values()))))
        self.reused = 0
        """Passes that found the state ready."""
        self.map_chunks_composed = 0
        """Map tiles whose composed state was computed (again)."""

    def prepare(self, placed: list[PlacedLayer], now_s: float, config: MappingConfig) -> None:
        """Compute now the state that a pass at `now_s` will need."""
        layers = _occupied(placed)
        if layers:
            self._refresh(layers, now_s, config)

    def state(self, layers: list[tuple[PlacedLayer, list[Chunk]]], now_s: float,
              config: MappingConfig) -> _CellState:
        if not self._refresh(layers, now_s, config):
            self.reused += 1
        assert self._state is not None
        return self._state

    def _refresh(self, layers: list[tuple[PlacedLayer, list[Chunk]]], now_s: float,
                 config: MappingConfig) -> bool:
        """Make the state current; whether that took computing anything."""
        fusion = config.fusion
        any_decays = any(p.decays for p, _ in layers)
        half_life = fusion.stm_half_life_s
        reference_s = reference_time(now_s, half_life) if any_decays else 0.0
        # A pass's now matters only through the threshold, the confidence, and the stamps
        # after it (which decay nothing): `late` names the chunks holding any.
        signature = (config, now_s if any_decays else None, tuple(
            (p.layer.serial, p.map_T_layer.tobytes(), p.decays,
             tuple((chunk.serial, chunk.stamp, chunk.size) for chunk in chunks))
            for p, chunks in layers))
        if self._state is not None and signature == self._signature:
            return False
        context = (config, reference_s)
        if context != self._context:
            self._parts, self._map_chunks, self._members = {}, {}, {}
            self._thresholds, self._composed, self._numbers = {}, False, {}
            self._context = context
        parts: dict[int, _ChunkPart] = {}
        order: list[_ChunkPart] = []
        for p, chunks in layers:
            pose = p.map_T_layer.tobytes()
            for chunk in chunks:
                late = p.decays and float(chunk.last_seen_s[:chunk.size].max()) > now_s
                version = (chunk.stamp, chunk.size, pose, p.decays, now_s if late else None,
                           p.layer.order_key)
                pid = _pid(p.layer, chunk)
                part = self._parts.get(pid)
                if part is None or part.version != version:
                    part = _chunk_part(p, chunk, version, reference_s, now_s, config)
                parts[pid] = part
                order.append(part)
        thresholds = {True: _threshold(True, any_decays, now_s, reference_s, fusion),
                      False: _threshold(False, any_decays, now_s, reference_s, fusion)}
        g = (math.exp((reference_s - now_s) * (_LN2 / half_life))
             if any_decays and math.isfinite(half_life) else 1.0)
        single = len(layers) == 1 and np.allclose(layers[0][0].map_T_layer[:2, :2], np.eye(2))
        if single:
            self._state = _single_layer_state(order, thresholds, g, config)
            self._map_chunks, self._members, self._composed = {}, {}, False
            self._numbers = {}
        else:
            if not self._composed:  # the tiles' states describe no earlier parts
                self._parts, self._map_chunks, self._members = {}, {}, {}
                self._numbers = {}
            self._compose(parts, thresholds, config)
            self._composed = True
            self._state = self._assemble(order, g, config)
        self._parts = parts
        self._thresholds = thresholds
        self._signature = signature
        return True

    def _compose(self, parts: dict[int, _ChunkPart], thresholds: dict[bool, float],
                 config: MappingConfig) -> None:
        """Bring every tile's composed state up to date with `parts` at `thresholds`: again
        only the tiles where an entry changed, came or went (`_ChunkPart.changed_since`), or
        crossed the weight threshold as the clock moved."""
        dirty: set[int] = set()
        for pid, old in self._parts.items():
            new = parts.get(pid)
            if new is not old:
                for key in old.by_map_chunk():
                    self._members[key].discard(pid)
                if new is None:  # gone: wherever it was
                    dirty.update(old.by_map_chunk())
        for pid, part in parts.items():
            old = self._parts.get(pid)
            if old is not part:
                for key in part.by_map_chunk():
                    self._members.setdefault(key, set()).add(pid)
                changed = None if old is None else part.changed_since(old)
                if changed is None:
                    dirty.update(part.by_map_chunk())
                    if old is not None:
                        dirty.update(old.by_map_chunk())
                    continue
                dirty.update(part.tiles_of(changed[0]))
                dirty.update(old.tiles_of(changed[1]))  # type: ignore[union-attr]
            # Unchanged entries alive at one threshold and not at the other.
            before = self._thresholds.get(part.decays)
            now = thresholds[part.decays]
            if before is not None and before != now:
                crossed = part.crossing(before, now)
                if crossed.size:
                    dirty.update(part.tiles_of(crossed))
        for key in [k for k, members in self._members.items() if not members]:
            del self._members[key]
        if dirty:
            # In batches of tiles: a batch's working arrays are ~500 bytes an entry, a whole
            # map's at once several gigabytes at 10 M cells. A tile composes to the same bits
            # in any batch (see `_compose_map_chunks`).
            keys = sorted(dirty)
            computed: dict[int, _MapChunk] = {}
            donor = {} if self._cosines_from is None else self._cosines_from._map_chunks
            for lo in range(0, len(keys), COMPOSE_BATCH_TILES):
                batch = keys[lo:lo + COMPOSE_BATCH_TILES]
                previous = {k: m for k in batch
                            if (m := self._map_chunks.get(k, donor.get(k))) is not None}
                computed.update(_compose_map_chunks(batch, self._members, parts, thresholds,
                                                    previous, config, self.cosines,
                                                    self._numbers))
                if len(keys) > COMPOSE_BATCH_TILES:
                    # The batch's working arrays, freed among the tiles' kept ones, would
                    # stay resident (`shared.memory`): 138 MB at 1 M cells.
                    give_back_freed()
            for key in dirty:
                self._map_chunks.pop(key, None)
            self._map_chunks.update(computed)
            self.map_chunks_composed += len(dirty)

    def _assemble(self, order: list[_ChunkPart], g: float, config: MappingConfig) -> _CellState:
        """The pass's state: the tiles' states laid end to end (by tile)."""
        keys = sorted(self._map_chunks)
        chunks = [self._map_chunks[k] for k in keys]
        start_of = np.zeros(len(order), np.int64)
        np.cumsum([part.chunk.size for part in order[:-1]], out=start_of[1:])
        if not chunks:
            z = np.zeros(0)
            return _finish({"cells": np.zeros((0, 2), np.int64), "s_norm": z, "weight": z,
                            "mask": np.zeros(0, np.uint8)},
                           np.zeros(0, np.float32), None, np.zeros(0, np.int64), None,
                           np.zeros(0, np.float32), g, config)
        runs = _tile_runs(chunks)

        def laid(name: str) -> NDArray:  # one slice a run of tiles, not one a tile
            return np.concatenate([block.field(name, lo, hi) for block, lo, hi in runs],
                                  axis=-1 if name == "pair_uids" else 0)

        entry_part = laid("entry_part")
        # Each part's first column, by its number (a part no tile names has none).
        first_column = np.zeros(len(self._numbers), np.int64)
        numbered = [(self._numbers[part.pid], at) for part, at in zip(
            order, start_of.tolist(), strict=True) if part.pid in self._numbers]
        if numbered:
            number, at = np.array(numbered, np.int64).T
            first_column[number] = at
        entry_slot = laid("entry_slot")
        # int32 where the products' columns fit (4 bytes an entry, twice over, kept).
        index = index_dtype(int(start_of[-1]) + order[-1].chunk.size)
        columns = (first_column[entry_part] + entry_slot).astype(index, copy=False)
        position = laid("entry_position")
        # Entries come cell by cell, each cell's first at position 0.
        entry_cell = (np.cumsum(position == 0, dtype=index_dtype(position.size)) - 1)
        flat = {k: laid(k) for k in ("cells", "s_norm", "weight", "mask")}
        coherence = laid("coherence")
        merge = _position_merge(entry_cell, position, flat["cells"].shape[0])

        def bounds(name: str) -> NDArray[np.int64]:
            sizes = [np.diff(getattr(block, name)[lo:hi + 1]) for block, lo, hi in runs]
            return np.concatenate([[0], np.cumsum(np.concatenate(sizes))]).astype(np.int64)

        layout = CellLayout(bounds("cell_bounds"), bounds("entry_bounds"), entry_cell, position)
        scale = laid("entry_scale")
        # The tiles point into the state's arrays, not arrays of their own: one copy of the
        # composed cells, not two (~50 bytes a cell), and no batch's arrays kept by its tiles
        # not composed again. A tile composed again has its batch's until the next state is
        # laid out.
        block = _TileBlock(flat["cells"], flat["s_norm"], flat["weight"], flat["mask"],
                           coherence, entry_part, entry_slot, scale, position,
                           laid("pair_uids"), laid("pair_cosine"), layout.cell_bounds,
                           layout.entry_bounds, bounds("pair_bounds"))
        for i, m in enumerate(chunks):
            m.block, m.at = block, i
        return _finish(flat, scale, None, columns, merge, coherence, g, config, layout)


def _threshold(decays: bool, any_decays: bool, now_s: float, reference_s: float,
               fusion: FusionConfig) -> float:
    """The least stored weight an entry keeps in this pass: a decayed entry's W at now must
    reach `stm_min_weight` (its stored weight is relative to the reference time)."""
    if not any_decays:
        return 0.0
    if not decays or not math.isfinite(fusion.stm_half_life_s):
        return fusion.stm_min_weight
    return fusion.stm_min_weight * math.exp((now_s - reference_s)
                                            * (_LN2 / fusion.stm_half_life_s))


def _single_layer_state(order: list[_ChunkPart], thresholds: dict[bool, float], g: float,
                        config: MappingConfig) -> _CellState:
    """One layer without rotation keeps distinct cells distinct: its chunks' entries laid end
    to end are the cells, nothing to merge."""
    alive_parts = [part.alive(thresholds[part.decays]) for part in order]
    alive: NDArray[np.bool_] | None = np.concatenate(alive_parts)
    flat = {"cells": np.concatenate([part.cells for part in order], dtype=np.int64),
            "mask": np.concatenate([part.mask for part in order]),
            # |S| as the cosines divide by it, float32 (see `_finish`).
            "s_norm": np.concatenate([part.s_norm for part in order], dtype=np.float32),
            "weight": np.concatenate([part.weight for part in order], dtype=np.float64)}
    coherence = np.concatenate([part.coherence(config) for part in order])
    scale = np.concatenate([part.dot_scale for part in order]).astype(np.float32)
    assert alive is not None
    if np.all(alive):
        alive = None
    else:
        # np.compress: 10x faster than indexing on (n, 2) cells.
        flat = {k: np.compress(alive, v, axis=0) for k, v in flat.items()}
        coherence = np.compress(alive, coherence)
    layout = CellLayout(np.cumsum([0] + [int(np.count_nonzero(a)) for a in alive_parts]),
                        np.cumsum([0] + [a.size for a in alive_parts]))
    return _finish(flat, scale, alive, None, None, coherence, g, config, layout)


def _finish(flat: dict[str, NDArray], scale: NDArray[np.float32],
            alive: NDArray[np.bool_] | None, columns: NDArray[np.int64] | None,
            merge: _Merge | None, coherence: NDArray[np.float32], g: float,
            config: MappingConfig, layout: CellLayout | None = None) -> _CellState:
    """The state from the cells' composed sums: the confidence of their W at the pass's time
    (g: the decay from the reference time to it)."""
    weight = flat["weight"] * g if g != 1.0 else flat["weight"]
    confidence = rules.cell_confidence(weight, flat["mask"], config.fusion)
    # The cells' |S| is kept in float32 alone (`flat["s_norm"]`, made so): the cosines'
    # divisor, and nothing reads it wider.
    norm = flat["s_norm"].astype(np.float32, copy=False)
    state = _CellState(flat, scale, alive, columns, merge, norm, coherence,
                       confidence.astype(np.float32), (coherence * confidence).astype(np.float32),
                       bool(np.all(norm > 0)), layout)
    for array in (*flat.values(), scale, norm, state.coherence, state.confidence,
                  state.rank_weight):
        array.flags.writeable = False
    return state


_INT32_MAX = int(np.iinfo(np.int32).max)


def index_dtype(size: int) -> type[np.signedinteger]:
    """The index dtype of arrays of `size` elements: int32 where it holds every index (half
    the bytes of numpy's int64; numpy and torch index with either)."""
    return np.int32 if size <= _INT32_MAX else np.int64


def _position_merge(entry_cell: NDArray[np.integer], position: NDArray[np.int16],
                    cells: int) -> _Merge | None:
    """How entries (in merge order) fold into cells: each cell's first, then one step per
    position (a step has no cell twice: index_add adds in position order). Its indices are
    copies in `index_dtype` (a slice of the argsort would keep all of it: 8 bytes an entry)."""
    index = index_dtype(entry_cell.size)
    if entry_cell.size == cells:
        return None if np.array_equal(entry_cell, np.arange(cells)) else _Merge(
            np.argsort(entry_cell, kind="stable").astype(index), [])
    by_position = np.argsort(position, kind="stable")
    bounds = np.searchsorted(position[by_position], np.arange(int(position.max()) + 2))
    first = by_position[bounds[0]:bounds[1]].astype(index)
    steps = [(by_position[lo:hi].astype(index), entry_cell[by_position[lo:hi]].astype(index))
             for lo, hi in itertools.pairwise(bounds[1:])]
    return _Merge(first, steps)


def _compose_map_chunks(keys: list[int], members: dict[int, set[int]],
                        parts: dict[int, _ChunkPart], thresholds: dict[bool, float],
                        previous: dict[int, _MapChunk], config: MappingConfig,
                        stats: PairCosines, numbers: dict[int, int]) -> dict[int, _MapChunk]:
    """The composed state of the map tiles `keys` (ascending), all in one batch: the sums of
    entries that share a cell run in the canonical order (layers by `order_key`, their chunks
    by key, slots in order) one position at a time, so a tile composes to the same bits
    whatever else is in the batch, in whichever process; cosines of pairs are reused from
    `previous` where both terms are the same vectors. A part met for the first time takes
    the next number in `numbers`."""
    pieces: list[tuple[int, _ChunkPart, NDArray[np.int64]]] = []
    alive: dict[int, NDArray[np.bool_]] = {}
    for key in keys:
        for pid in sorted(members.get(key, ()), key=lambda pid: parts[pid].order_key):
            part = parts[pid]
            entries = part.by_map_chunk()[key]
            if pid not in alive:
                alive[pid] = part.alive(thresholds[part.decays])
            entries = entries[alive[pid][entries]]
            if entries.size:
                pieces.append((key, part, entries))
    if not pieces:
        return {}
    sizes = [e.size for _, _, e in pieces]
    map_key = np.repeat([key for key, _, _ in pieces], sizes)
    pid = np.repeat([part.pid for _, part, _ in pieces], sizes)
    slot = np.concatenate([e for _, _, e in pieces])
    part_rows: dict[int, NDArray[np.int64]] = {}  # a part's entries land in several tiles
    for _, part, _ in pieces:
        if part.pid not in part_rows:
            part_rows[part.pid] = part.rows()
    rows = np.concatenate([part_rows[part.pid][e] for _, part, e in pieces])
    del part_rows
    take = {name: np.ascontiguousarray(rows[:, j]).view(np.float64)
            for j, name in enumerate(("s_norm", "cohw", "weight", "dot_scale"), start=5)}
    take["keys"] = np.ascontiguousarray(rows[:, 2])
    take["mask"] = rows[:, 4].astype(np.result_type(*{part.mask.dtype for _, part, _ in pieces}))
    cells = np.ascontiguousarray(rows[:, 0:2])
    uids = np.ascontiguousarray(rows[:, 3])
    # By tile, then cell; a cell's entries stay in canonical order (lexsort is stable).
    order = np.lexsort((take["keys"], map_key))
    sorted_keys = take["keys"][order]
    starts_new = np.r_[True, sorted_keys[1:] != sorted_keys[:-1]]
    starts = np.flatnonzero(starts_new)
    first = order[starts]
    group = np.cumsum(starts_new) - 1
    position = (np.arange(order.size) - starts[group]).astype(np.int16)
    out = {"cells": cells[first], "cohw": take["cohw"][first].copy(),
           "weight": take["weight"][first].copy(), "s_norm": take["s_norm"][first].copy(),
           "mask": take["mask"][first].copy()}
    later = np.flatnonzero(position)
    later = later[np.argsort(position[later], kind="stable")]
    bounds = np.searchsorted(position[later], np.arange(1, int(position.max()) + 2))
    steps = [(order[later[lo:hi]], group[later[lo:hi]]) for lo, hi in itertools.pairwise(bounds)]
    for at, into in steps:  # one position at a time: `into` has no cell twice
        out["cohw"][into] += take["cohw"][at]
        out["weight"][into] += take["weight"][at]
        out["mask"][into] |= take["mask"][at]
    # |sum S| of a cell seen by several entries, from the terms' norms s_i and the cosines of
    # their unit directions: |sum s_i d_i|^2 = sum s_i^2 + 2 sum_{i<j} s_i s_j (d_i . d_j).
    s = take["s_norm"]
    square = out["s_norm"] ** 2
    pair_a, pair_b, pair_cell = [], [], []
    for r, (at, into) in enumerate(steps, start=1):
        square[into] += s[at] ** 2
        for p in range(r):  # the term at position r with each earlier one
            pair_a.append(order[starts[into] + p])
            pair_b.append(at)
            pair_cell.append(into)
    if pair_a:
        a, b, cell = (np.concatenate(x) for x in (pair_a, pair_b, pair_cell))
        cosine = _reused_cosines(uids[a], uids[b], [previous[k] for k in keys if k in previous],
                                 pid, slot, a, b, parts, stats)
        square += 2.0 * np.bincount(cell, weights=s[a] * s[b] * cosine, minlength=square.size)
    else:
        a = b = cell = np.zeros(0, np.int64)
        cosine = np.zeros(0)
    out["s_norm"] = np.sqrt(np.maximum(square, 0.0))
    coherence = rules.shaped_coherence(rules.coherence(out["s_norm"], out["cohw"]),
                                       config.promotion).astype(np.float32)
    # Read again only as the cosines' divisor |S|, which is float32: 4 bytes a cell kept,
    # and the state's norm is this array, not a copy (4 more).
    out["s_norm"] = out["s_norm"].astype(np.float32)
    # Split the batch back into its tiles (cells, entries and pairs come in their order).
    cell_chunk = map_key[first]
    chunk_bounds = np.flatnonzero(np.r_[True, cell_chunk[1:] != cell_chunk[:-1], True])
    entry_bounds = [*starts[chunk_bounds[:-1]].tolist(), order.size]
    pair_chunk = cell_chunk[cell]
    pair_order = np.argsort(pair_chunk, kind="stable")
    pair_bounds = np.searchsorted(pair_chunk[pair_order], cell_chunk[chunk_bounds[:-1]])
    pair_bounds = [*pair_bounds.tolist(), pair_order.size]
    # The batch's arrays in tile order, each tile a view of them: a few blocks a batch, not
    # five more a tile among the batch's working arrays (re-viewed by `_assemble`).
    number = np.repeat([numbers.setdefault(part.pid, len(numbers)) for _, part, _ in pieces],
                       sizes).astype(np.int32)
    entry_part, entry_slot = number[order], slot[order].astype(np.int32)
    entry_scale = take["dot_scale"][order].astype(np.float32)
    pair_uids = np.stack([uids[a[pair_order]], uids[b[pair_order]]])
    pair_cosine = cosine[pair_order]
    block = _TileBlock(out["cells"], out["s_norm"], out["weight"], out["mask"], coherence,
                       entry_part, entry_slot, entry_scale, position, pair_uids, pair_cosine,
                       chunk_bounds.astype(np.int64), np.asarray(entry_bounds, np.int64),
                       np.asarray(pair_bounds, np.int64))
    result = {int(cell_chunk[c0]): _MapChunk(block, i)
              for i, c0 in enumerate(chunk_bounds[:-1].tolist())}
    return result


def _reused_cosines(uid_a: NDArray[np.int64], uid_b: NDArray[np.int64],
                    previous: list[_MapChunk], pid: NDArray[np.int64],
                    slot: NDArray[np.int64], a: NDArray[np.int64], b: NDArray[np.int64],
                    parts: dict[int, _ChunkPart], stats: PairCosines) -> NDArray[np.float64]:
    """d_a . d_b of each pair: the previous pass's cosine where it had the very pair (both
    uids), computed from the stored vectors otherwise."""
    cosine = np.zeros(uid_a.size)
    found = np.zeros(uid_a.size, bool)
    if previous:
        old = np.concatenate([m.pair_uids for m in previous], axis=1)
        old_cosine = np.concatenate([m.pair_cosine for m in previous])
        if old_cosine.size:
            # Dense ranks of every uid seen make each pair one sortable integer.
            ranks, inverse = np.unique(np.concatenate([old[0], old[1], uid_a, uid_b]),
                                       return_inverse=True)
            m, k = old_cosine.size, uid_a.size
            inverse = inverse.reshape(-1)
            old_key = inverse[:m] * ranks.size + inverse[m:2 * m]
            new_key = inverse[2 * m:2 * m + k] * ranks.size + inverse[2 * m + k:]
            by_key = np.argsort(old_key, kind="stable")
            at = np.minimum(np.searchsorted(old_key[by_key], new_key), m - 1)
            found = old_key[by_key[at]] == new_key
            cosine[found] = old_cosine[by_key[at[found]]]
    stats.hits += int(np.count_nonzero(found))
    stats.misses += int(found.size - np.count_nonzero(found))
    missing = np.flatnonzero(~found)
    if missing.size:
        involved = np.unique(np.concatenate([pid[a[missing]], pid[b[missing]]]))
        table = [parts[int(p)].chunk for p in involved]
        starts = np.concatenate([[0], np.cumsum([chunk.size for chunk in table])])
        position = starts[:-1]
        at_a = position[np.searchsorted(involved, pid[a[missing]])] + slot[a[missing]]
        at_b = position[np.searchsorted(involved, pid[b[missing]])] + slot[b[missing]]
        # COSINE_PAIRS at a time: the distinct terms' vectors are gathered in float32 (3 kB
        # each at D = 768), 800 MB for a batch of tiles in the rovers' overlap at once.
        for lo in range(0, missing.size, COSINE_PAIRS):
            hi = lo + COSINE_PAIRS
            cosine[missing[lo:hi]] = _direction_cosines(at_a[lo:hi], at_b[lo:hi], table, starts)
    return cosine


def kth_smallest(values: NDArray[np.floating], k: int) -> float:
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


def fuse_memories_many(stm: list[CellScores], ltm: list[CellScores]) -> list[CellScores]:
    """`fuse_memories` of each pair, the cells matched once for the whole batch where every
    query's STM scores share one cells array and so do the LTM's (the queries of one pass):
    only the choice of the better rank is done per query (a batch of 100 questions, as views
    ask, then sorts its cells once instead of 100 times)."""
    if not stm:
        return []
    shared = (all(x.cells is stm[0].cells for x in stm)
              and all(x.cells is ltm[0].cells for x in ltm))
    if not shared or len(stm[0]) == 0 or len(ltm[0]) == 0:
        return [fuse_memories(s, m) for s, m in zip(stm, ltm, strict=True)]
    cells = np.concatenate([stm[0].cells, ltm[0].cells])
    keys = pack_cells(cells)
    order = np.argsort(keys, kind="stable")  # a cell's STM entry before its LTM entry
    sorted_keys = keys[order]
    starts = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]])
    second = starts + 1
    paired = np.zeros(starts.size, bool)
    inside = second < keys.size
    paired[inside] = sorted_keys[second[inside]] == sorted_keys[starts[inside]]
    first_entry = order[starts]
    other_entry = np.where(paired, order[np.minimum(second, keys.size - 1)], first_entry)
    fields = ("cosine", "coherence", "confidence", "heat", "rank")
    # A cell's two entries are the same cell: every query's fused cells are these, in this
    # order, whichever memory it chose, so they share one array (and a region's mask of it,
    # `views._restricted`).
    fused_cells = cells[first_entry]
    fused_cells.flags.writeable = False
    out = []
    for s, m in zip(stm, ltm, strict=True):
        rank = np.concatenate([s.rank, m.rank])
        a, b = rank[first_entry], rank[other_entry]
        # The better rank wins, STM on ties; a rank that is a number beats NaN (as the sort
        # of `fuse_memories` puts NaN last).
        better = paired & ((b > a) | (np.isnan(a) & ~np.isnan(b)))
        chosen = np.where(better, other_entry, first_entry)
        out.append(CellScores(cells=fused_cells, resolution_m=s.resolution_m, **{
            f: np.concatenate([getattr(s, f), getattr(m, f)])[chosen] for f in fields}))
    return out


def inside_region(cells: NDArray[np.int64], resolution_m: float,
                  region_m: tuple[float, ...]) -> NDArray[np.bool_]:
    """Whether each cell's centre lies in the closed box (x_min, y_min, x_max, y_max)."""
    x0, y0, x1, y1 = region_m
    centre = cell_centre(cells, resolution_m)
    return ((centre[:, 0] >= x0) & (centre[:, 0] <= x1)
            & (centre[:, 1] >= y0) & (centre[:, 1] <= y1))


def restrict(scores: CellScores, region_m: tuple[float, float, float, float],
             inside: NDArray[np.bool_] | None = None) -> CellScores:
    """Only the cells whose centres lie in (x_min, y_min, x_max, y_max); `inside`, where
    known, is `inside_region` of the scores' cells (views of one region share it)."""
    if inside is None:
        inside = inside_region(scores.cells, scores.resolution_m, region_m)
    return CellScores(cells=np.compress(inside, scores.cells, axis=0),
                      resolution_m=scores.resolution_m,
                      **{f: getattr(scores, f)[inside] for f in (
                          "cosine", "coherence", "confidence", "heat", "rank")})


def top_targets(scores: CellScores, k: int, separation_m: float, memory: str,
                calibration: TargetCalibration | None = None) -> list[Target]:
    """The k best distinct places: greedy by rank, skipping cells within `separation_m` of a
    better target; each with its probability by `calibration` (the shipped one by default) of
    its score and confidence alone (`without_agreement`: the mapper has no text model; the
    query service gives it the agreement's, `shared/negatives.py`)."""
    if len(scores) == 0 or k <= 0:
        return []
    candidates = min(len(scores), candidate_count(k))
    best = scores.candidates
    if best is None or best.size < candidates:
        best = best_ranked(scores.rank[None, :], candidates)[0]  # type: ignore[index]
    # torch's top-k puts NaN ranks first and argpartition last: those take the slow road.
    if np.isnan(scores.rank[best]).any():
        best = np.argpartition(-scores.rank, candidates - 1)[:candidates]
    # Best first (ties by cell); candidates found for a larger k are cut to this k's own.
    best = best[np.lexsort((scores.cells[best, 1], scores.cells[best, 0],
                            -scores.rank[best]))][:candidates]
    centres = cell_centre(scores.cells[best], scores.resolution_m)
    # Greedy by rank down to the first rank <= 0: each pick blocks the candidates within
    # `separation_m` of it (one vector step per target, not one per candidate).
    stop = np.flatnonzero(scores.rank[best] <= 0)
    limit = int(stop[0]) if stop.size else best.size
    blocked = np.zeros(limit, bool)
    chosen: list[int] = []
    i = 0
    while len(chosen) < k:
        free = np.flatnonzero(~blocked[i:])
        if free.size == 0:
            break
        i += int(free[0])
        chosen.append(i)
        blocked |= np.linalg.norm(centres[:limit] - centres[i], axis=1) < separation_m
        i += 1
    calibration = (calibration or load_calibration()).without_agreement()  # no text here
    out = []
    for i in chosen:
        score, confidence = float(scores.heat[best[i]]), float(scores.confidence[best[i]])
        out.append(Target(x_m=float(centres[i, 0]), y_m=float(centres[i, 1]), score=score,
                          confidence=confidence, memory=memory,
                          probability=calibration.probability(score, confidence)))
    return out


def cell_directions(placed: list[PlacedLayer], cells: NDArray[np.int64], now_s: float,
                    config: MappingConfig, dim: int) -> NDArray[np.float32]:
    """(M, D) the unit direction S / |S| of each of M map cells as a query sees it (the
    layers composed, STM decayed to `now_s`, the entries a pass keeps); zero where a cell
    holds no vector.

    A target's direction is what `shared/negatives.py` contrasts a query with. The composed
    vector is never stored: it is summed here from the entries that land in each cell, with
    the factors the pass's dot products take (`_chunk_part`: s_norm, decayed where the layer
    decays, times the codes' scale), over the chunks that meet a small box around the cell
    only, so its cost follows the number of targets, not the map."""
    cells = np.asarray(cells, np.int64).reshape(-1, 2)
    if any(p.layer.dim != dim for p in placed):
        raise ValueError(f"the layers of the map must be {dim} wide")
    res = config.fusion.resolution_m
    wanted, inverse = np.unique(pack_cells(cells), return_inverse=True)
    row = {key: i for i, key in enumerate(wanted.tolist())}
    occupied = _occupied(placed)
    any_decays = any(p.decays for p, _ in occupied)
    reference = reference_time(now_s, config.fusion.stm_half_life_s)
    seen: dict[tuple[int, int], tuple[PlacedLayer, Chunk]] = {}
    for x, y in cell_centre(cells, res):
        box = (x - res / 4, y - res / 4, x + res / 4, y + res / 4)
        for p, chunks in chunks_meeting(occupied, box):
            seen.update(((id(p), id(chunk)), (p, chunk)) for chunk in chunks)
    sums = np.zeros((wanted.size, dim), np.float64)
    for p, chunk in seen.values():
        part = _chunk_part(p, chunk, (), reference, now_s, config)
        threshold = _threshold(p.decays, any_decays, now_s, reference, config.fusion)
        keys, dot_scale = part.keys, part.dot_scale
        hits = np.flatnonzero(np.isin(keys, wanted) & part.alive(threshold))
        for e in hits.tolist():
            sums[row[int(keys[e])]] += dot_scale[e] * chunk.direction[e].astype(np.float64)
    norms = np.linalg.norm(sums, axis=1, keepdims=True)
    unit = np.divide(sums, norms, out=np.zeros_like(sums), where=norms > 0)
    return unit[inverse.reshape(-1)].astype(np.float32)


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


def pooled_heatmap(scores: CellScores, origin_m: tuple[float, float], cell_m: float,
                   width: int, height: int) -> Heatmap:
    """H on a grid of its own (`wire.HeatmapGrid`): each pixel the best heat of the cells whose
    centres fall in it, NaN where none does. The cost is one pass over the scored cells,
    whatever the grid's resolution."""
    values = np.full((height, width), np.nan, np.float32)
    if len(scores):
        centre = cell_centre(scores.cells, scores.resolution_m)
        column = np.floor((centre[:, 0] - origin_m[0]) / cell_m).astype(np.int64)
        row = np.floor((centre[:, 1] - origin_m[1]) / cell_m).astype(np.int64)
        inside = (column >= 0) & (column < width) & (row >= 0) & (row < height)
        heat = scores.heat[inside].astype(np.float32)
        flat = row[inside] * width + column[inside]
        # fmax ignores the NaN that marks an empty pixel; a NaN heat never wins either
        np.fmax.at(values.reshape(-1), flat, heat)
    return Heatmap((float(origin_m[0]), float(origin_m[1])), float(cell_m), values)


def place_cells(cells: NDArray[np.int64], resolution_m: float,
                map_T_layer: NDArray[np.float64]) -> NDArray[np.int64]:
    """The map cells of a layer's cells: the cell holding each cell centre once placed. Under
    a rotation two cells may land in one, and a cell moves by at most half a cell's diagonal
    from where its centre lands."""
    if np.array_equal(map_T_layer, np.eye(4)):
        return cells
    if np.allclose(map_T_layer[:2, :2], np.eye(2)):
        centres = cell_centre(cells, resolution_m) + map_T_layer[:2, 3]
        return cell_of(centres, resolution_m)
    centres = cell_centre(cells, resolution_m)
    rotation = map_T_layer[:2, :2]
    moved = centres @ rotation.T + map_T_layer[:2, 3]
    return cell_of(moved, resolution_m)


def bin_shift(map_T_layer: NDArray[np.float64], bins: int) -> int:
    """Viewpoint bins a layer's masks turn by when placed in the map."""
    return round(yaw_of(map_T_layer) / (2.0 * math.pi / bins)) % bins


DOT_CACHE_BYTES = 64 << 20
"""Most bytes of dot products a `DotCache` keeps (a 100k-cell float16 memory's are 200 kB a
question)."""


@dataclass(frozen=True)
class _KnownDots:
    """One query's products with every slot of a pass, and where each chunk's begin."""

    values: NDArray[np.floating]
    """In the storage dtype, as a pass computes them."""
    start_of: dict[tuple[int, int], int]
    """(stamp, size) of a chunk -> its first column in `values`."""


class DotCache:
    """The dot products of the last questions with the map's vectors, reused while a chunk is
    unchanged.

    Planners ask the same questions again and again (a target list refreshed every second, a
    page that polls), and between two asks of a question only the chunks that fused a frame
    change. A query's products are kept per chunk version, its (stamp, size) as `Chunk.stamp`
    says, so a question asked again is multiplied only with the chunks that changed. Whole
    queries are kept, the least recently asked leaving first, up to `budget_bytes`. One pass
    at a time.
    """

    def __init__(self, budget_bytes: int = DOT_CACHE_BYTES) -> None:
        self.budget_bytes = budget_bytes
        self._known: OrderedDict[bytes, _KnownDots] = OrderedDict()
        self.hits = 0
        """Products of a chunk with a query reused."""
        self.misses = 0

    def __len__(self) -> int:
        return len(self._known)

    @property
    def nbytes(self) -> int:
        return sum(known.values.nbytes for known in self._known.values())

    def recall(self, queries: NDArray[np.float32], chunks: list[Chunk],
               products: NDArray[np.floating]) -> list[_DotJob]:
        """Fill `products` (queries x every chunk's slots in order) where known, and return
        the jobs that compute the rest."""
        missing: list[list[int]] = [[] for _ in chunks]
        for j, query in enumerate(queries):
            key = query.tobytes()
            known = self._known.get(key)
            if known is None:
                for rows in missing:
                    rows.append(j)
                continue
            self._known.move_to_end(key)
            runs: list[list[int]] = []  # [to, from, length]: unchanged chunks copy in runs
            start = 0
            for c, chunk in enumerate(chunks):
                at = known.start_of.get((chunk.stamp, chunk.size))
                if at is None:
                    missing[c].append(j)
                elif runs and runs[-1][0] + runs[-1][2] == start and \
                        runs[-1][1] + runs[-1][2] == at:
                    runs[-1][2] += chunk.size
                else:
                    runs.append([start, at, chunk.size])
                start += chunk.size
            for to, source, length in runs:
                products[j, to:to + length] = known.values[source:source + length]
        jobs = []
        start = 0
        for chunk, rows in zip(chunks, missing, strict=True):
            self.hits += queries.shape[0] - len(rows)
            self.misses += len(rows)
            if rows:
                jobs.append(_DotJob(chunk, start, None if len(rows) == queries.shape[0]
                                    else np.array(rows)))
            start += chunk.size
        return jobs

    def remember(self, queries: NDArray[np.float32], chunks: list[Chunk],
                 products: NDArray[np.floating]) -> None:
        """Keep each query's products of this pass (all of them: `recall` filled the rest)."""
        if products.shape[1] * products.itemsize > self.budget_bytes:
            return
        start_of: dict[tuple[int, int], int] = {}
        start = 0
        for chunk in chunks:
            start_of[(chunk.stamp, chunk.size)] = start
            start += chunk.size
        for j, query in enumerate(queries):
            key = query.tobytes()
            self._known[key] = _KnownDots(products[j].copy(), start_of)
            self._known.move_to_end(key)
        while self.nbytes > self.budget_bytes:
            self._known.popitem(last=False)


PAIR_BLOCK = 2048
"""Pairs whose cosines are computed together (two float32 blocks that stay in cache)."""
COSINE_PAIRS = 16384
"""Pairs whose terms' vectors are gathered at once (`_reused_cosines`): at most 32,768
float32 rows, 100 MB at D = 768. A pair's cosine is the same bits in any slice."""


def _direction_cosines(a: NDArray[np.int64], b: NDArray[np.int64], chunk_table: list[Chunk],
                       starts: NDArray[np.int64]) -> NDArray[np.float64]:
    """d_a . d_b (float32 products of the stored vectors) for entries given by position.

    The distinct entries' vectors are gathered once, one chunk at a time (sorted positions
    come in chunk runs), then multiplied in blocks of PAIR_BLOCK pairs."""
    distinct, inverse = np.unique(np.concatenate([a, b]), return_inverse=True)
    of = np.searchsorted(starts, distinct, side="right") - 1
    bounds = np.flatnonzero(np.diff(of, prepend=-1, append=-1))
    dim = chunk_table[0].dim
    coded = chunk_table[0].code_scale is not None
    rows = torch.empty((distinct.size, dim), dtype=torch.float32 if coded else torch.from_numpy(
        chunk_table[0].direction[:0]).dtype)
    slots = torch.from_numpy(distinct - starts[of])
    for lo, hi in itertools.pairwise(bounds):
        chunk = chunk_table[int(of[lo])]
        if coded:  # int8: the decoded directions (`Chunk.vectors`)
            rows[lo:hi] = torch.from_numpy(chunk.vectors(slots[lo:hi].numpy()))
        else:
            torch.index_select(torch.from_numpy(chunk.direction), 0, slots[lo:hi],
                               out=rows[lo:hi])
    ia = torch.from_numpy(inverse[:a.size])
    ib = torch.from_numpy(inverse[a.size:])
    out = torch.empty(a.size)
    for lo in range(0, a.size, PAIR_BLOCK):
        hi = min(lo + PAIR_BLOCK, a.size)
        block = rows.index_select(0, ia[lo:hi]).float()
        block *= rows.index_select(0, ib[lo:hi])
        torch.sum(block, 1, out=out[lo:hi])
    return out.numpy().astype(np.float64)


def _empty_scores(resolution_m: float) -> CellScores:
    z = np.zeros(0, np.float32)
    return CellScores(cells=np.zeros((0, 2), np.int64), cosine=z, coherence=z, confidence=z,
                      heat=z, rank=z, resolution_m=resolution_m)
