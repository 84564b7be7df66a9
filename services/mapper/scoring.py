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
from concurrent.futures import Executor, Future, wait
from dataclasses import dataclass, replace
from typing import TypeVar

import numpy as np
import torch
from numpy.typing import NDArray

from crossmaps.services.mapper import rules
from crossmaps.services.mapper.cells import CellLayer, Chunk, pack_cells
from crossmaps.shared.config import FusionConfig, MappingConfig
from crossmaps.shared.geometry import cell_centre, cell_of, yaw_of

T = TypeVar("T")

DOT_PARTS = 2
"""With an executor, the dot products of a pass run as this many parts (one per core here)."""
GEMM_MIN_QUERIES = 4
"""From this many queries on, a pass over a chunk converts its vectors to float32 once and does
one matrix product for all the queries; below it, one matrix-vector product per query in the
storage dtype is cheaper (measured on a 2-core AMD EPYC: even at 3 queries)."""
KTH_SAMPLE = 2048
"""Values sampled to bracket a quantile (`kth_smallest`)."""
SLOT_BITS = 20
"""An entry's uid is its slot's stamp << SLOT_BITS | its slot (so chunk_cells <= 1024)."""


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
                      executor: Executor | None = None,
                      cache: ScoringCache | None = None,
                      candidates: int = 0) -> list[CellScores]:
    """Score every cell against k text embeddings (k x D) in one pass over the map.

    The per-cell bookkeeping (decay, coherence, confidence, overlaps) is done once per layer
    on its chunks' concatenated records and shared by the k queries; the dot products are one
    pass over each chunk's vectors whatever k is (see `_run_dot_jobs`). With an `executor`, the
    dot products run in DOT_PARTS parts beside the bookkeeping, and the k queries' scores are
    finished in parallel (numpy and torch release the GIL): the same numbers, sooner. With a
    `cache`, the bookkeeping is done again only for the layers that changed since its last
    pass (the merge of overlaps for the whole map), and a question asked before is multiplied
    only with the chunks that changed since. With `candidates`, each query's that many
    best-ranked cells are found for all k at once (`best_ranked`).
    """
    queries = np.stack([unit_query(q) for q in np.atleast_2d(text_embeddings)])
    for p in placed:
        if p.layer.dim != queries.shape[1]:
            raise ValueError(f"query width {queries.shape[1]} != map's {p.layer.dim}")
    layers = _occupied(placed)
    if not layers:
        return [_empty_scores(config.fusion.resolution_m) for _ in queries]
    chunks = [chunk for _, layer_chunks in layers for chunk in layer_chunks]
    # Products in the storage dtype, as its matrix-vector product gives them (see _run_dot_jobs).
    dtype = layers[0][0].layer.dtype
    if any(p.layer.dtype != dtype for p, _ in layers):
        raise ValueError("the layers of one map must share one storage dtype")
    products = np.empty((queries.shape[0], sum(chunk.size for chunk in chunks)), dtype)
    jobs = (cache.dots.recall(queries, chunks, products) if cache is not None
            else _all_dot_jobs(chunks))
    parts = _split_jobs(jobs, queries.shape[0], DOT_PARTS if executor is not None else 1)
    dots = [_start(executor, functools.partial(_run_dot_jobs, part, queries, products))
            for part in parts]
    try:
        state = (cache.state(layers, now_s, config) if cache is not None
                 else _cell_state(layers, now_s, config))
    finally:
        wait(dots)  # the caller's lock must cover every read of the map
    for part in dots:
        part.result()
    if cache is not None:
        cache.dots.remember(queries, chunks, products)
    qs = torch.from_numpy(products).float().numpy()  # numpy's float16 casts are 10x slower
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
        k = min(cosine.shape[1] - 1, int(quantile * cosine.shape[1]))
        rows = range(cosine.shape[0])
        backgrounds[:, 0] = list(executor.map(lambda j: kth_smallest(cosine[j], k), rows)
                                 if executor is not None and len(rows) > 1
                                 else (kth_smallest(cosine[j], k) for j in rows))
    rank = cosine - backgrounds
    np.maximum(rank, 0.0, out=rank)
    rank *= state.rank_weight
    heat = cosine * state.coherence
    best = best_ranked(rank, candidates)
    return [CellScores(cells=state.cells["cells"], cosine=cosine[j], coherence=state.coherence,
                       confidence=state.confidence, heat=heat[j], rank=rank[j],
                       resolution_m=config.fusion.resolution_m,
                       candidates=None if best is None else best[j])
            for j in range(len(queries))]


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

    first: NDArray[np.int64]
    steps: list[tuple[NDArray[np.int64], NDArray[np.int64]]]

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
    """cells, s_norm, cohw, weight, mask."""
    scale: NDArray[np.float32]
    """Per entry (every occupied slot, in layer and chunk order): the dot products' factor."""
    alive: NDArray[np.bool_] | None
    """Entries kept, None for all."""
    merge: _Merge | None
    """How kept entries fold into cells, None where each is a cell of its own."""
    norm: NDArray[np.float32]
    """|S| per cell: what the cosines divide the dot products by."""
    coherence: NDArray[np.float32]
    confidence: NDArray[np.float32]
    rank_weight: NDArray[np.float32]
    """coherence x confidence: what a cell's rank is scaled by."""
    everywhere_positive: bool
    """Whether every cell's |S| > 0 (else the cosine is 0 where it is not)."""


def _occupied(placed: list[PlacedLayer]) -> list[tuple[PlacedLayer, list[Chunk]]]:
    """The layers that hold cells, each with its occupied chunks."""
    layers = []
    for p in placed:
        chunks = [chunk for chunk in p.layer if chunk.size]
        if chunks:
            layers.append((p, chunks))
    return layers


@dataclass
class _LayerPart:
    """One placed layer's entries as a pass needs them, in its chunks' order (read-only)."""

    chunks: list[Chunk]
    cells: NDArray[np.int64]
    """(n, 2) map-frame cells."""
    s_norm: NDArray[np.float64]
    cohw: NDArray[np.float64]
    weight: NDArray[np.float64]
    """Decayed to the pass's time where the layer decays, as s_norm and cohw may be."""
    mask: NDArray[np.integer]
    """Viewpoint bins turned to the map frame."""
    rotated: bool
    _order: NDArray[np.int64] | None = None
    _uids: NDArray[np.int64] | None = None

    def order(self) -> NDArray[np.int64]:
        """A stable argsort of the cells' packed keys (computed once, when overlaps are
        merged): the whole map's sort merges these runs."""
        if self._order is None:
            self._order = np.argsort(pack_cells(self.cells), kind="stable")
            self._order.flags.writeable = False
        return self._order

    def uids(self) -> NDArray[np.int64]:
        """Per entry, its vector's version: its slot's stamp << SLOT_BITS | its slot (computed
        when overlaps are first merged; a part is used only while its chunks keep their
        stamps, and so their slots' stamps)."""
        if self._uids is None:
            self._uids = np.concatenate([(chunk.slot_stamps[:chunk.size] << SLOT_BITS)
                                         | np.arange(chunk.size) for chunk in self.chunks])
            self._uids.flags.writeable = False
        return self._uids


def _layer_part(p: PlacedLayer, chunks: list[Chunk], now_s: float,
                fusion: FusionConfig) -> _LayerPart:
    layer = p.layer
    # As bytes: numpy concatenates (and copies) record arrays field by field, 10x slower.
    records = np.concatenate([chunk.scalars[:chunk.size].view(np.uint8)
                              for chunk in chunks]).view(chunks[0].scalars.dtype)
    cells = np.concatenate([chunk.cells() for chunk in chunks])
    if not np.array_equal(p.map_T_layer, np.eye(4)):
        cells = _to_map(cells, layer.resolution_m, p.map_T_layer)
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
    if shift:
        mask = rules.rotate_mask(mask, shift, fusion.viewpoint_bins)
    part = _LayerPart(chunks, cells, s_norm, cohw, weight, mask,
                      not np.allclose(p.map_T_layer[:2, :2], np.eye(2)))
    for array in (cells, s_norm, cohw, weight, mask):
        array.flags.writeable = False
    return part


def _cell_state(layers: list[tuple[PlacedLayer, list[Chunk]]], now_s: float,
                config: MappingConfig, cosines: PairCosines | None = None,
                parts: list[_LayerPart] | None = None) -> _CellState:
    """The queries' shared part of a pass: per map cell, its composed accumulators, coherence
    and confidence; per entry, the factor of its dot products (read-only arrays: a cache may
    hand them to many passes). `parts` are the layers' `_layer_part`s where already known."""
    fusion = config.fusion
    any_decays = any(p.decays for p, _ in layers)
    if parts is None:
        parts = [_layer_part(p, chunks, now_s, fusion) for p, chunks in layers]
    fields = ("cells", "s_norm", "cohw", "weight", "mask")
    flat = {k: np.concatenate([getattr(part, k) for part in parts]) for k in fields}
    scale = flat["s_norm"].astype(np.float32)
    entries = np.arange(scale.size)
    alive: NDArray[np.bool_] | None = flat["weight"] >= (fusion.stm_min_weight if any_decays
                                                         else 0.0)
    alive &= flat["s_norm"] > 0
    if np.all(alive):
        alive = None
    else:
        # np.compress (and np.take below): 10x faster than indexing on (n, 2) cells.
        flat = {k: np.compress(alive, v, axis=0) for k, v in flat.items()}
        entries = entries[alive]
    merge = None
    # One layer moved without rotation keeps distinct cells distinct: nothing to merge.
    if len(layers) > 1 or any(part.rotated for part in parts):
        offsets = np.cumsum([0] + [part.s_norm.size for part in parts])
        presorted = np.concatenate([part.order() + offset
                                    for part, offset in zip(parts, offsets, strict=False)])
        if alive is not None:
            presorted = (np.cumsum(alive) - 1)[presorted[alive[presorted]]]
        chunk_table = [chunk for part in parts for chunk in part.chunks]
        uids = np.concatenate([part.uids() for part in parts])
        flat, merge = _merge_overlaps(flat, entries, chunk_table, uids, cosines, presorted)
    coherence = rules.shaped_coherence(rules.coherence(flat["s_norm"], flat["cohw"]),
                                       config.promotion)
    confidence = rules.cell_confidence(flat["weight"], flat["mask"], fusion)
    state = _CellState(flat, scale, alive, merge, flat["s_norm"].astype(np.float32),
                       coherence.astype(np.float32), confidence.astype(np.float32),
                       (coherence * confidence).astype(np.float32),
                       bool(np.all(flat["s_norm"] > 0)))
    for array in (*flat.values(), scale, state.norm, state.coherence, state.confidence,
                  state.rank_weight):
        array.flags.writeable = False
    return state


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


def restrict(scores: CellScores, region_m: tuple[float, float, float, float]) -> CellScores:
    """Only the cells whose centres lie in (x_min, y_min, x_max, y_max)."""
    x0, y0, x1, y1 = region_m
    centre = cell_centre(scores.cells, scores.resolution_m)
    inside = ((centre[:, 0] >= x0) & (centre[:, 0] <= x1)
              & (centre[:, 1] >= y0) & (centre[:, 1] <= y1))
    return CellScores(cells=np.compress(inside, scores.cells, axis=0),
                      resolution_m=scores.resolution_m,
                      **{f: getattr(scores, f)[inside] for f in (
                          "cosine", "coherence", "confidence", "heat", "rank")})


def top_targets(scores: CellScores, k: int, separation_m: float, memory: str) -> list[Target]:
    """The k best distinct places: greedy by rank, skipping cells within `separation_m` of a
    better target."""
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
                    chunk_table: list[Chunk], uids: NDArray[np.int64],
                    cosines: PairCosines | None,
                    presorted: NDArray[np.int64]) -> tuple[dict[str, NDArray], _Merge | None]:
    """Sum the accumulators of entries that land in the same map cell.

    `entries` gives each entry's position in `chunk_table`'s slots laid end to end, whose
    vectors' versions are `uids` (`_LayerPart.uids`). Entries are
    grouped by a stable sort of their cells, so each group's sums run in entry order (as a
    `bincount` would add them) one position at a time: cells seen by one layer are copied.
    `presorted` orders the entries as runs (one per layer, in entry order) of ascending cells,
    each run stable: the stable sort of the whole then merges runs instead of sorting anew.
    """
    cells = flat["cells"]
    if cells.shape[0] == 0:
        return flat, None
    keys = pack_cells(cells)
    order = presorted[np.argsort(keys[presorted], kind="stable")]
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
        "cells": np.take(cells, first, axis=0),
        "cohw": flat["cohw"][first],
        "weight": flat["weight"][first],
        "s_norm": flat["s_norm"][first],
        "mask": flat["mask"][first],
    }
    # Entries past their cell's first, by position (a stable sort keeps them in cell order).
    later = np.flatnonzero(position)
    later = later[np.argsort(position[later], kind="stable")]
    bounds = np.searchsorted(position[later], np.arange(1, position.max() + 2))
    steps = [(order[later[lo:hi]], group[later[lo:hi]]) for lo, hi in itertools.pairwise(bounds)]
    for at, into in steps:  # one position at a time: `into` has no cell twice
        out["cohw"][into] += flat["cohw"][at]
        out["weight"][into] += flat["weight"][at]
        out["mask"][into] |= flat["mask"][at]
    # |sum S_l| of a cell seen by several entries, from the terms' norms s_i and the cosines of
    # their unit directions: |sum s_i d_i|^2 = sum s_i^2 + 2 sum_{i<j} s_i s_j (d_i . d_j).
    s = flat["s_norm"]
    square = out["s_norm"] ** 2
    blocks: list[tuple[tuple[int, int], int]] = []
    pair_a, pair_b, pair_cell = [], [], []
    for r, (at, into) in enumerate(steps, start=1):
        square[into] += s[at] ** 2
        for p in range(r):  # the term at position r with each earlier one
            blocks.append(((p, r), at.size))
            pair_a.append(order[starts[into] + p])
            pair_b.append(at)
            pair_cell.append(into)
    a, b, cell = (np.concatenate(x) for x in (pair_a, pair_b, pair_cell))
    cosine = _pair_cosines(blocks, entries[a], entries[b], sorted_keys[starts][cell],
                           chunk_table, uids, cosines)
    square += 2.0 * np.bincount(cell, weights=s[a] * s[b] * cosine, minlength=square.size)
    out["s_norm"] = np.sqrt(np.maximum(square, 0.0))
    return out, _Merge(first, steps)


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


class ScoringCache:
    """What the passes over one memory of a map share: the last pass's per-cell state (see
    `_cell_state`) while the map is unchanged; where it changed, the parts of the layers that
    did not (`_LayerPart`) and the cosines of overlapping cells' vectors (`PairCosines`); and
    the recent questions' dot products (`DotCache`).

    The state depends on the layers' chunks (their stamps and sizes), their placement, the
    configuration and, where layers decay, the time; a pass with all of these as before reuses
    it, and `prepare` lets a server compute it while a batch of queries gathers. One pass at
    a time.
    """

    def __init__(self) -> None:
        self.cosines = PairCosines()
        self.dots = DotCache()
        self._signature: tuple | None = None
        self._state: _CellState | None = None
        self._parts: dict[tuple, _LayerPart] = {}
        """The last pass's layers' parts by the layer's signature (see `_refresh`)."""
        self.reused = 0
        """Passes that found the state ready."""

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
        """Make the state current; whether that took computing it."""
        signature = (config, now_s if any(p.decays for p, _ in layers) else None,
                     tuple((p.layer, p.map_T_layer.tobytes(), p.decays,
                            now_s if p.decays else None,
                            tuple((chunk.stamp, chunk.size) for chunk in chunks))
                           for p, chunks in layers))
        if self._state is not None and signature == self._signature:
            return False
        parts = []
        for (p, chunks), layer_signature in zip(layers, signature[2], strict=True):
            part = self._parts.get(layer_signature)
            parts.append(part if part is not None
                         else _layer_part(p, chunks, now_s, config.fusion))
        self._parts = dict(zip(signature[2], parts, strict=True))
        self._state = _cell_state(layers, now_s, config, self.cosines, parts)
        self._signature = signature
        return True


class PairCosines:
    """Cosines between the stored directions of entries that share a map cell, kept from one
    pass over the map to the next.

    Where layers overlap, every pass needs d_i . d_j for each pair of entries in a cell (see
    `_merge_overlaps`); gathering those vectors costs more than the pass's dot products with
    the queries. Between passes only the chunks that fused a frame change, so nearly every
    cosine can be reused. A pair is found by its cell and the two terms' positions there, and
    reused only while both terms are the same vectors: an entry's uid is its slot's stamp
    (new whenever fusion stores that slot, see `Chunk.slot_stamps`) and its slot, so a frame
    that writes a few cells of a chunk costs the cosines of those cells' pairs alone. The
    cache holds the last pass's pairs and nothing else. One pass at a time.
    """

    def __init__(self) -> None:
        self._blocks: dict[tuple[int, int], tuple[NDArray[np.int64], NDArray[np.int64],
                                                  NDArray[np.int64], NDArray[np.float64]]] = {}
        """Per (p, r): cells (ascending), uid at p, uid at r, cosine."""
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return sum(block[0].size for block in self._blocks.values())

    def lookup(self, positions: tuple[int, int], cells: NDArray[np.int64],
               uid_p: NDArray[np.int64], uid_r: NDArray[np.int64]
               ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """(cosine, found) per pair; the cosine is meaningless where not found."""
        cached = self._blocks.get(positions)
        if cached is None or cached[0].size == 0:
            return np.zeros(cells.size), np.zeros(cells.size, bool)
        cached_cells, cached_p, cached_r, cached_cosine = cached
        at = np.minimum(np.searchsorted(cached_cells, cells), cached_cells.size - 1)
        found = (cached_cells[at] == cells) & (cached_p[at] == uid_p) & (cached_r[at] == uid_r)
        return cached_cosine[at], found

    def replace(self, blocks: dict[tuple[int, int], tuple[NDArray[np.int64], NDArray[np.int64],
                                                          NDArray[np.int64], NDArray[np.float64]]]
                ) -> None:
        """Keep exactly these pairs (the current pass's)."""
        self._blocks = blocks


def _pair_cosines(blocks: list[tuple[tuple[int, int], int]], at_p: NDArray[np.int64],
                  at_r: NDArray[np.int64], cells: NDArray[np.int64], chunk_table: list[Chunk],
                  uids: NDArray[np.int64], cache: PairCosines | None) -> NDArray[np.float64]:
    """d . d' of each pair of terms sharing a cell: from the cache where both vectors are
    unchanged since its last pass, computed otherwise.

    The pairs come in `blocks` of (positions (p, r) in their cells, how many), each with its
    cells' packed keys ascending; `at_p` and `at_r` give the two terms' positions in
    `chunk_table`'s slots laid end to end, whose versions are `uids`."""
    starts = np.concatenate([[0], np.cumsum([chunk.size for chunk in chunk_table])])
    uid_p, uid_r = uids[at_p], uids[at_r]
    bounds = np.cumsum([0] + [count for _, count in blocks])
    spans = [(positions, slice(lo, hi))
             for (positions, _), lo, hi in zip(blocks, bounds[:-1], bounds[1:], strict=True)]
    cosine = np.zeros(at_p.size)
    found = np.zeros(at_p.size, bool)
    if cache is not None:
        for positions, span in spans:
            cosine[span], found[span] = cache.lookup(positions, cells[span], uid_p[span],
                                                     uid_r[span])
        cache.hits += int(np.count_nonzero(found))
        cache.misses += int(found.size - np.count_nonzero(found))
    missing = np.flatnonzero(~found)
    if missing.size:
        cosine[missing] = _direction_cosines(at_p[missing], at_r[missing], chunk_table, starts)
    if cache is not None:
        cache.replace({positions: (cells[span], uid_p[span], uid_r[span], cosine[span])
                       for positions, span in spans})
    return cosine


PAIR_BLOCK = 2048
"""Pairs whose cosines are computed together (two float32 blocks that stay in cache)."""


def _direction_cosines(a: NDArray[np.int64], b: NDArray[np.int64], chunk_table: list[Chunk],
                       starts: NDArray[np.int64]) -> NDArray[np.float64]:
    """d_a . d_b (float32 products of the stored vectors) for entries given by position.

    The distinct entries' vectors are gathered once, one chunk at a time (sorted positions
    come in chunk runs), then multiplied in blocks of PAIR_BLOCK pairs."""
    distinct, inverse = np.unique(np.concatenate([a, b]), return_inverse=True)
    of = np.searchsorted(starts, distinct, side="right") - 1
    bounds = np.flatnonzero(np.diff(of, prepend=-1, append=-1))
    dim = chunk_table[0].dim
    rows = torch.empty((distinct.size, dim), dtype=torch.from_numpy(
        chunk_table[0].direction[:0]).dtype)
    slots = torch.from_numpy(distinct - starts[of])
    for lo, hi in itertools.pairwise(bounds):
        torch.index_select(torch.from_numpy(chunk_table[int(of[lo])].direction), 0,
                           slots[lo:hi], out=rows[lo:hi])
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
