"""Exact navigation targets without scoring every cell: per-chunk bounds, best bound first.

A question's targets are the best-ranked cells (`scoring.top_targets` looks among the
`candidate_count(k)` best), and rank = max(0, cosine - b) * coherence * confidence, with b a
quantile of the cosine over the map. Neither needs every cell's cosine if a cheap bound says
which groups of cells cannot matter:

- Per chunk of stored vectors, a `ChunkBound`: its directions in up to BOUND_CLUSTERS
  clusters (farthest-point pivots, each direction with its nearest), and per cluster its mean
  c, an orthonormal basis B (r x D) of the r directions its deviations e = d - c spread most
  along (pivoted Gram-Schmidt), the box [lo, hi] of the deviations' coordinates B e and the
  largest residual R = max |e - B^T B e|, c and B kept in float16 and the box and residual
  taken against the rounded ones. For any query q, with p = B q,
      q.d = q.c + p.(B e) + q.(e - B^T B e)  lies in  q.c + sum_j min/max(p_j lo_j, p_j hi_j)
      -/+ |q| R,
  and the chunk's interval is the union of its clusters': (r + 1) products of length D per
  cluster and query, not one per cell.
- A map cell's cosine is sum_i s_i (q.d_i) / |sum_i s_i d_i| over the entries that land in it
  (one for a single layer). With every q.d_i in [L, U] and rho = sum_i s_i / |sum_i s_i d_i|
  (>= 1, by the triangle inequality), the cosine lies in [min(L, L rho), max(U, U rho)]; a
  group of cells (a chunk of a single layer, a map tile where layers compose) takes the
  extremes of its chunks' bounds and its largest rho, and its rank is at most
  max(0, hi - b) * max(coherence * confidence).

The quantile b: on a map of at most `target_contrast_cells` cells it is over every cell, and
found exactly from the bounds (groups whose whole interval lies below or above where it can be
are only counted; the others are scored). Floor cells sit at it in nearly every chunk, so that
prunes little; a bigger map takes it over an evenly strided sample of cells (the full pass
too), and only the sample's cells are scored for it. Then the groups are scored best rank
bound first until every cell ranked above the next bound is known and, in rank order, they
give k targets or fill the candidate_count(k) candidates the full pass looks among (or no
group can rank above 0). Scoring a group runs the full pass's own arithmetic on its cells
(the same matrix-vector product per chunk, the same elementwise steps, the same merge order;
a sample's rows are gathered, which float16 products allow bit for bit), so the targets are
identical to the full pass's (tests/test_pruning.py checks it against `scoring.top_targets`).

What it costs where it cannot prune: on a map whose cells point every way (uniform noise) every
chunk's interval reaches the best cell's rank, so every group is scored, plus the bounds
(8 x 3 products per chunk: 2-3 % of a full pass at 1,024 cells a chunk), the background's
sample and a Python step per batch of groups (`bench bigmap` reports it as `uniform_*`).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from numpy.typing import NDArray

from crossmaps.services.mapper.cells import PRODUCT_DTYPES, Chunk, codes_float16
from crossmaps.services.mapper.scoring import (
    CellLayout,
    PlacedLayer,
    ScoringCache,
    Target,
    _CellState,
    _occupied,
    _position_merge,
    candidate_count,
    contrast_stride,
    kth_smallest,
    unit_query,
)
from crossmaps.shared.calibration import TargetCalibration, load_calibration
from crossmaps.shared.config import MappingConfig
from crossmaps.shared.geometry import cell_centre

BOUND_CLUSTERS = 8
"""Clusters per chunk bound: a chunk of a room holds a few kinds of thing (floor, wall, an
object or two) and the cells that blend two of them."""
BOUND_RANK = 2
"""Basis vectors per cluster: a blend of two kinds lies along one direction from its mean."""
CLUSTER_RADIUS = 0.05
"""Clustering stops once every direction lies this close to a pivot (a chord length)."""
GATHER_ROWS = 4096
"""Rows gathered and multiplied at a time for a sample of scattered cells (`_Scorer`)."""
PRODUCT_MARGIN = 2e-3
"""Added to every bound of q.d: the stored products, q.c and the p_j are float16 matrix-vector
products (float32 sums, rounded once: half an ulp is 2.4e-4 below 1), four such roundings at
most (1e-3), with room for the float32 arithmetic of the bounds."""
RELATIVE_MARGIN = 1e-5
"""Relative widening of a cell's bounds for the float32 steps from products to cosine."""
BATCH_GROUPS = 8
"""Groups scored per step of the best-first loop (fewer Python steps, a little more work)."""


@dataclass(frozen=True)
class ChunkBound:
    """Where the unit directions of one chunk's slots lie: per cluster of them, its mean, an
    orthonormal basis of the directions its deviations spread most along, the box of their
    coordinates there and the largest residual (see the module docstring)."""

    centre: NDArray[np.float32]
    """(m, D) the clusters' means."""
    basis: NDArray[np.float32]
    """(m, r, D) orthonormal rows per cluster (zero rows past a cluster's rank)."""
    lo: NDArray[np.float32]
    hi: NDArray[np.float32]
    """(m, r) the box of the deviations' coordinates in the basis."""
    residual: NDArray[np.float64]
    """(m,) the largest norm of a deviation's part outside the basis."""


def chunk_bound(directions: NDArray[np.floating], rank: int = BOUND_RANK,
                clusters: int = BOUND_CLUSTERS) -> ChunkBound:
    """The bound of a chunk's stored directions (n x D, n >= 1): farthest-point pivots, each
    direction in the cluster of its nearest pivot, then per cluster its mean, basis and box.
    Float32 throughout (its rounding is far inside PRODUCT_MARGIN); distances come from one
    matrix-vector product per pivot."""
    d = torch.from_numpy(np.ascontiguousarray(directions, np.float32))
    n, dim = d.shape
    square = (d * d).sum(1)
    mean = d.mean(0)
    first = int(torch.argmax(square - 2.0 * torch.mv(d, mean)))
    pivots = [first]
    nearest = square + square[first] - 2.0 * torch.mv(d, d[first])
    owner = torch.zeros(n, dtype=torch.int64)
    while len(pivots) < min(clusters, n):
        far = int(torch.argmax(nearest))
        if float(nearest[far]) <= CLUSTER_RADIUS ** 2:
            break
        distance = square + square[far] - 2.0 * torch.mv(d, d[far])
        closer = distance < nearest
        owner[closer] = len(pivots)
        nearest = torch.minimum(nearest, distance)
        pivots.append(far)
    centre = np.zeros((clusters, dim), np.float16)
    basis = np.zeros((clusters, rank, dim), np.float16)
    lo = np.zeros((clusters, rank), np.float32)
    hi = np.zeros((clusters, rank), np.float32)
    residual = np.full(clusters, -np.inf)
    for c in range(len(pivots)):
        members = d[owner == c]
        if members.shape[0] == 0:
            continue
        # Kept in float16 (half the bytes): the deviations, coordinates and residuals are
        # taken against the rounded centre and basis, so the bound holds for what is kept.
        mu = members.mean(0).half().float()
        centre[c] = mu.numpy()
        dev = members - mu
        # Pivoted Gram-Schmidt without rewriting the deviations: a row's squared residual
        # after each basis vector is its last one less its coordinate's square.
        left = (dev * dev).sum(1)
        rows: list[torch.Tensor] = []
        coordinates: list[torch.Tensor] = []
        for _ in range(min(rank, members.shape[0])):
            pivot = int(torch.argmax(left))
            v = dev[pivot].clone()
            for u, along in zip(rows, coordinates, strict=True):
                v -= along[pivot] * u
            for u in rows:  # once more against the basis: orthonormal to float32 precision
                v = v - (v @ u) * u
            length = torch.linalg.vector_norm(v)
            if float(length) ** 2 < 1e-10:  # what is left of the best row, computed again
                break
            v = v / length
            rows.append(v)
            coordinates.append(torch.mv(dev, v))
            left = left - coordinates[-1] * coordinates[-1]
        if rows:
            b = torch.stack(rows).half().float()
            coords = dev @ b.T
            outside = dev - coords @ b
            basis[c, :len(rows)] = b.numpy()
            lo[c, :len(rows)] = coords.min(0).values.numpy()
            hi[c, :len(rows)] = coords.max(0).values.numpy()
        else:
            outside = dev
        residual[c] = float(torch.sqrt((outside * outside).sum(1).max()))
    return ChunkBound(centre, basis, lo, hi, residual)


def product_bounds(bounds: list[ChunkBound],
                   query: NDArray[np.float32]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per chunk, [L, U] holding q.d for every direction d of the chunk (the margin added)."""
    return _product_bounds(np.stack([b.centre for b in bounds]),
                           np.stack([b.basis for b in bounds]), np.stack([b.lo for b in bounds]),
                           np.stack([b.hi for b in bounds]),
                           np.stack([b.residual for b in bounds]), query)


def _product_bounds(centres: NDArray[np.float32], basis: NDArray[np.float32],
                    lo: NDArray[np.float32], hi: NDArray[np.float32],
                    residual: NDArray[np.float64],
                    query: NDArray[np.float32]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The bounds of stacked chunk bounds: centres (K, m, D), basis (K, m, r, D), lo and hi
    (K, m, r), residual (K, m), -inf for a cluster that is not there."""
    q = torch.from_numpy(np.ascontiguousarray(query, np.float32)).half()
    k, m, rank, dim = basis.shape
    centre_dot = torch.mv(torch.from_numpy(centres).view(k * m, dim), q).double().numpy()
    centre_dot = centre_dot.reshape(k, m)
    p = torch.mv(torch.from_numpy(basis).view(k * m * rank, dim), q).double().numpy()
    p = p.reshape(k, m, rank)
    low = np.minimum(p * lo, p * hi).sum(axis=2)
    high = np.maximum(p * lo, p * hi).sum(axis=2)
    # The residual is not orthogonal to a rounded basis: |q . e| <= |q| |e|.
    q_norm = float(np.linalg.norm(query.astype(np.float64)))
    present = np.isfinite(residual)
    slack = q_norm * np.where(present, residual, 0.0) + PRODUCT_MARGIN
    upper = np.where(present, centre_dot + high + slack, -np.inf).max(axis=1)
    lower = np.where(present, centre_dot + low - slack, np.inf).min(axis=1)
    return lower, upper


class BoundIndex:
    """The chunk bounds of a memory, kept while a chunk's vectors are unchanged, stacked so
    that a query bounds every chunk in two matrix-vector products; and the groups of the last
    pass state seen. One pass at a time."""

    def __init__(self, rank: int = BOUND_RANK, clusters: int = BOUND_CLUSTERS) -> None:
        self.rank = rank
        self.clusters = clusters
        self._row_of: dict[int, tuple[tuple[int, int], int]] = {}
        """Chunk serial -> ((stamp, size), row in the stacked arrays)."""
        self._reset(0)
        self._groups: tuple[object, _Groups] | None = None
        self.built = 0
        """Chunk bounds computed (again)."""

    def _reset(self, dim: int) -> None:
        self._row_of = {}
        self._free: list[int] = []
        self._dim = dim
        m, r = self.clusters, self.rank
        self._centres = np.zeros((0, m, dim), np.float16)
        self._basis = np.zeros((0, m, r, dim), np.float16)
        self._lo = np.zeros((0, m, r), np.float32)
        self._hi = np.zeros((0, m, r), np.float32)
        self._residual = np.zeros((0, m), np.float64)

    @property
    def nbytes(self) -> int:
        """Bytes of the chunks' bounds (the rows in use, not the spare capacity)."""
        arrays = (self._centres, self._basis, self._lo, self._hi, self._residual)
        return len(self._row_of) * sum(a[0].nbytes for a in arrays if a.shape[0])

    def rows(self, chunks: list[Chunk]) -> NDArray[np.int64]:
        """The stacked row of each chunk's bound, computing those that changed."""
        if chunks and chunks[0].dim != self._dim:
            self._reset(chunks[0].dim)
        live = {chunk.serial for chunk in chunks}
        for serial in [s for s in self._row_of if s not in live]:
            self._free.append(self._row_of.pop(serial)[1])
        self._reserve(sum(chunk.serial not in self._row_of for chunk in chunks))
        out = np.empty(len(chunks), np.int64)
        for i, chunk in enumerate(chunks):
            known = self._row_of.get(chunk.serial)
            out[i] = (known[1] if known is not None and known[0] == (chunk.stamp, chunk.size)
                      else self._make(chunk))
        return out

    def _make(self, chunk: Chunk) -> int:
        """Compute a chunk's bound into its row (a new one for a chunk never seen)."""
        known = self._row_of.get(chunk.serial)
        row = known[1] if known is not None else self._take_row()
        self._store(row, chunk_bound(chunk.vectors(slice(0, chunk.size)), self.rank,
                                     self.clusters))
        self._row_of[chunk.serial] = ((chunk.stamp, chunk.size), row)
        self.built += 1
        return row

    def stale(self, chunks: list[Chunk]) -> list[Chunk]:
        """The chunks whose bound is not current (made for another stamp or size, or never)."""
        out = []
        for chunk in chunks:
            known = self._row_of.get(chunk.serial)
            if known is None or known[0] != (chunk.stamp, chunk.size):
                out.append(chunk)
        return out

    def warm(self, chunks: list[Chunk], budget: int) -> int:
        """Make the bounds of at most `budget` of the chunks whose bound is not current (as
        `rows` would, ahead of the question that needs them); how many were made."""
        if chunks and chunks[0].dim != self._dim:
            self._reset(chunks[0].dim)
        todo = self.stale(chunks)[:budget]
        for chunk in todo:
            self._make(chunk)
        return len(todo)

    def _take_row(self) -> int:
        self._reserve(1)
        return self._free.pop()

    def _reserve(self, rows: int) -> None:
        """Room for `rows` new chunks: the rows a batch needs, all at once (a row is ~37 kB
        at D = 768; doubling, 11,000 chunks took 16,384 rows and held 24,576 while copying),
        and at least an eighth more than held (so growing a chunk at a time stays amortised)."""
        if rows <= len(self._free):
            return
        row = self._centres.shape[0]
        grow = max(rows - len(self._free), 16, row // 8)
        self._centres = _grown(self._centres, grow)
        self._basis = _grown(self._basis, grow)
        self._lo = _grown(self._lo, grow)
        self._hi = _grown(self._hi, grow)
        self._residual = _grown(self._residual, grow, -np.inf)  # no cluster
        self._free.extend(range(row + grow - 1, row - 1, -1))  # popped lowest first

    def _store(self, row: int, bound: ChunkBound) -> None:
        self._centres[row] = bound.centre
        self._basis[row] = bound.basis
        self._lo[row], self._hi[row] = bound.lo, bound.hi
        self._residual[row] = bound.residual

    def product_bounds(self, query: NDArray[np.float32]) -> tuple[NDArray[np.float64],
                                                                   NDArray[np.float64]]:
        """[L, U] of q.d per stacked row (rows of no chunk give numbers nobody reads)."""
        return _product_bounds(self._centres, self._basis, self._lo, self._hi,
                               self._residual, query)

    def groups(self, state: object, make: Callable[[], _Groups]) -> _Groups:
        """The groups of a pass state, made again when the state is another."""
        if self._groups is None or self._groups[0] is not state:
            self._groups = (state, make())
        return self._groups[1]


def _grown(array: NDArray, extra: int, fill: float = 0.0) -> NDArray:
    out = np.full((array.shape[0] + extra, *array.shape[1:]), fill, array.dtype)
    out[:array.shape[0]] = array
    return out


@dataclass
class _Groups:
    """What the pruned pass needs of a state's groups, whatever the query."""

    layout: CellLayout
    columns: NDArray[np.integer]
    """Per entry (in the layout's entry order), its column among the pass's products."""
    scale: NDArray[np.float32]
    """Per entry, its product's factor."""
    pair_bounds: NDArray[np.int64]
    pair_chunk: NDArray[np.int64]
    """Group g draws on chunks pair_chunk[pair_bounds[g]:pair_bounds[g + 1]]."""
    rho: NDArray[np.float64]
    """Per group, the largest sum s_i / |sum s_i d_i| of its cells (1 for single entries)."""
    zero_norm: NDArray[np.bool_]
    """Per group, whether a cell has |S| = 0 (its cosine is 0)."""
    best_weight: NDArray[np.float64]
    """Per group, the largest coherence x confidence of its cells."""
    merges: dict[int, object] = field(default_factory=dict)


GROUP_BLOCK_ENTRIES = 1 << 18
"""Entries `_make_groups` works on at a time (whole groups): its working arrays, ~55 bytes an
entry, were made for every entry at once, 600 MB at 10 M cells on the first question."""


def _make_groups(state: _CellState, chunks: list[Chunk]) -> _Groups:
    layout = state.layout
    assert layout is not None
    starts = np.concatenate([[0], np.cumsum([c.size for c in chunks])]).astype(np.int64)
    groups = layout.cell_bounds.size - 1
    if state.columns is None:  # single layer: entries are slots, cells the alive ones
        columns = (np.flatnonzero(state.alive) if state.alive is not None
                   else np.arange(starts[-1]))
        scale = state.scale[columns]
        # For a single layer the group's cells are its alive slots, so its entry range in
        # `columns` is its cell range.
        entry_bounds = layout.cell_bounds
        code_scale = None
    else:
        columns, scale, entry_bounds = state.columns, state.scale, layout.entry_bounds
        code_scale = (np.concatenate([c.code_scale[:c.size] for c in chunks])
                      if chunks[0].code_scale is not None else None)
    cell_bounds = layout.cell_bounds
    rho = np.ones(groups)
    best_weight = np.zeros(groups)
    zero_norm = np.zeros(groups, bool)
    pair_group, pair_chunk = [], []
    # Whole groups at a time, GROUP_BLOCK_ENTRIES entries or one group: every cell's entries
    # lie in its group's range, so each block gives its groups' figures as one pass would.
    g0 = 0
    while g0 < groups:
        g1 = max(g0 + 1, int(np.searchsorted(entry_bounds, entry_bounds[g0] + GROUP_BLOCK_ENTRIES,
                                             side="right")) - 1)
        g1 = min(g1, groups)
        e0, e1 = int(entry_bounds[g0]), int(entry_bounds[g1])
        c0, c1 = int(cell_bounds[g0]), int(cell_bounds[g1])
        block_columns = columns[e0:e1]
        chunk_of_entry = np.searchsorted(starts, block_columns, side="right") - 1
        entry_group = np.repeat(np.arange(g0, g1), np.diff(entry_bounds[g0:g1 + 1]))
        pairs = np.unique(entry_group * (len(chunks) + 1) + chunk_of_entry)
        del chunk_of_entry, entry_group
        block_group, block_chunk = np.divmod(pairs, len(chunks) + 1)
        pair_group.append(block_group)
        pair_chunk.append(block_chunk)
        norm = state.norm[c0:c1].astype(np.float64)
        if state.columns is None:
            ratio = np.ones(norm.size)
        else:
            # s_i of each entry: its product's factor, less int8 storage's code scale.
            weight = scale[e0:e1].astype(np.float64)
            if code_scale is not None:
                entry_code = code_scale[block_columns]
                weight = np.divide(weight, entry_code, out=np.zeros_like(weight),
                                   where=entry_code > 0)
            sums = np.bincount(layout.entry_cell[e0:e1] - c0, weights=weight,
                               minlength=norm.size)
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where(norm > 0, sums / norm, 1.0)
        local = cell_bounds[g0:g1 + 1] - c0
        nonempty = np.flatnonzero(np.diff(local) > 0)
        if nonempty.size:
            at = local[:-1][nonempty]
            rho[g0 + nonempty] = np.maximum.reduceat(ratio, at)
            best_weight[g0 + nonempty] = np.maximum.reduceat(
                state.rank_weight[c0:c1].astype(np.float64), at)
            zero_norm[g0 + nonempty] = np.maximum.reduceat((norm <= 0).astype(np.int8), at) > 0
        g0 = g1
    all_group = np.concatenate(pair_group) if pair_group else np.zeros(0, np.int64)
    pair_bounds = np.searchsorted(all_group, np.arange(groups + 1))
    rho = rho * (1.0 + RELATIVE_MARGIN)
    return _Groups(layout, columns, scale, pair_bounds,
                   np.concatenate(pair_chunk) if pair_chunk else np.zeros(0, np.int64), rho,
                   zero_norm, best_weight * (1.0 + RELATIVE_MARGIN))


@dataclass
class PruneStats:
    """What one pruned pass did."""

    groups: int = 0
    groups_scored: int = 0
    cells: int = 0
    cells_scored: int = 0
    chunks_multiplied: int = 0
    cells_sampled: int = 0
    """Cells whose cosine the background's sample needed (see `target_contrast_cells`)."""
    background: float | None = None


class _Pass:
    """One query's scoring of some groups, with the exhaustive pass's arithmetic."""

    def __init__(self, state: _CellState, groups: _Groups, chunks: list[Chunk],
                 query: NDArray[np.float32], stats: PruneStats) -> None:
        self.state, self.groups, self.chunks, self.stats = state, groups, chunks, stats
        dtype = PRODUCT_DTYPES[chunks[0].direction.dtype]
        self.starts = np.concatenate([[0], np.cumsum([c.size for c in chunks])]).astype(np.int64)
        self.products = np.empty(int(self.starts[-1]), dtype)
        self.done = np.zeros(len(chunks), bool)
        self.row = torch.from_numpy(query[None, :]).to(torch.from_numpy(self.products[:0]).dtype)[0]
        self.cosine: dict[int, NDArray[np.float32]] = {}

    def _multiply(self, chunk_index: NDArray[np.int64]) -> None:
        out = torch.from_numpy(self.products)
        for c in chunk_index[~self.done[chunk_index]].tolist():
            chunk = self.chunks[c]
            n, start = chunk.size, int(self.starts[c])
            block = torch.from_numpy(chunk.direction[:n])
            if block.dtype == torch.int8:  # as the full pass multiplies codes
                block = codes_float16(block)
            torch.mv(block, self.row, out=out[start:start + n])
            self.done[c] = True
            self.stats.chunks_multiplied += 1

    def cells_cosine(self, cells: NDArray[np.int64]) -> NDArray[np.float32]:
        """The exact cosines of some cells (ascending indices), as a full pass has them: their
        entries' products (gathered rows of float16 chunks; the whole chunks where a float32
        product of a few rows may round otherwise), the same factor, merge order and steps."""
        g, layout = self.groups, self.groups.layout
        if layout.entry_cell is None:
            entries = cells
            merge = None
        else:
            first = np.searchsorted(layout.entry_cell, cells, side="left")
            count = np.searchsorted(layout.entry_cell, cells, side="right") - first
            local = np.repeat(np.arange(cells.size), count)
            entries = np.repeat(first - np.cumsum(count) + count, count) + np.arange(local.size)
            merge = _position_merge(local, layout.position[entries], cells.size)
        columns = g.columns[entries]
        chunk_of = np.searchsorted(self.starts, columns, side="right") - 1
        if self.products.dtype == np.float16:
            values = self._gathered_products(columns, chunk_of)
        else:
            self._multiply(np.unique(chunk_of))
            values = torch.from_numpy(self.products[columns])
        qs = values.float().numpy()
        qs *= g.scale[entries]
        if merge is not None:
            qs = merge.apply(qs[None, :])[0]
        norm = self.state.norm[cells]
        with np.errstate(divide="ignore", invalid="ignore"):
            cosine = np.divide(qs, norm)
        if not self.state.everywhere_positive:
            cosine = np.where(norm > 0, cosine, np.float32(0.0))
        np.clip(cosine, -1.0, 1.0, out=cosine)
        self.stats.cells_sampled += cells.size
        return cosine

    def _gathered_products(self, columns: NDArray[np.int64],
                           chunk_of: NDArray[np.int64]) -> torch.Tensor:
        """Products of some slots: their rows gathered chunk by chunk, one matrix-vector
        product (a float16 product of a row is the same whatever rows it is computed with)."""
        order = np.argsort(chunk_of, kind="stable")
        sorted_chunks = chunk_of[order]
        bounds = np.flatnonzero(np.diff(sorted_chunks, prepend=-1, append=-1)).tolist()
        slots = columns[order] - self.starts[sorted_chunks]
        out = torch.empty(columns.size, dtype=self.row.dtype)
        # Block by block through reused buffers: a sample of 100,000 rows gathered and cast
        # at once is 300 MB of float32, which cost twice the full pass it stands beside.
        rows = np.empty((GATHER_ROWS, self.chunks[0].dim), self.chunks[0].direction.dtype)
        coded = rows.dtype == np.int8
        wide = torch.empty(rows.shape, dtype=torch.float32) if coded else None
        half = torch.empty(rows.shape, dtype=self.row.dtype) if coded else None
        runs = itertools.pairwise(bounds)
        lo, hi = next(runs, (0, 0))
        for block_start in range(0, columns.size, GATHER_ROWS):
            block_end = min(block_start + GATHER_ROWS, columns.size)
            at = block_start
            while at < block_end:
                if at >= hi:
                    lo, hi = next(runs)
                end = min(hi, block_end)
                np.take(self.chunks[int(sorted_chunks[lo])].direction, slots[at:end], axis=0,
                        out=rows[at - block_start:end - block_start])
                at = end
            n = block_end - block_start
            matrix = torch.from_numpy(rows[:n])
            if coded:  # as `codes_float16`, into the reused buffers
                matrix = half[:n].copy_(wide[:n].copy_(matrix))
            torch.mv(matrix, self.row, out=out[block_start:block_end])
        values = torch.empty_like(out)
        values[torch.from_numpy(order)] = out
        return values

    def score(self, group_ids: list[int]) -> None:
        """The exact cosines of these groups' cells (kept in `cosine`)."""
        g = self.groups
        todo = [i for i in group_ids if i not in self.cosine]
        if not todo:
            return
        need = np.concatenate([g.pair_chunk[g.pair_bounds[i]:g.pair_bounds[i + 1]] for i in todo])
        self._multiply(np.unique(need))
        layout = g.layout
        entry_bounds = layout.cell_bounds if self.state.columns is None else layout.entry_bounds
        for i in todo:
            c0, c1 = int(layout.cell_bounds[i]), int(layout.cell_bounds[i + 1])
            e0, e1 = int(entry_bounds[i]), int(entry_bounds[i + 1])
            qs = torch.from_numpy(self.products).index_select(
                0, torch.from_numpy(g.columns[e0:e1])).float().numpy()
            qs *= g.scale[e0:e1]
            if layout.entry_cell is not None:
                # A group of single-entry cells has no merge: kept as None, not made again.
                if i not in g.merges:
                    g.merges[i] = _position_merge(layout.entry_cell[e0:e1] - c0,
                                                  layout.position[e0:e1], c1 - c0)
                merge = g.merges[i]
                if merge is not None:
                    qs = merge.apply(qs[None, :])[0]
            norm = self.state.norm[c0:c1]
            with np.errstate(divide="ignore", invalid="ignore"):
                cosine = np.divide(qs, norm)
            if not self.state.everywhere_positive:
                cosine = np.where(norm > 0, cosine, np.float32(0.0))
            np.clip(cosine, -1.0, 1.0, out=cosine)
            self.cosine[i] = cosine
            self.stats.groups_scored += 1
            self.stats.cells_scored += c1 - c0


def pruned_targets(placed: list[PlacedLayer], text_embedding: NDArray[np.floating],
                   now_s: float, config: MappingConfig, cache: ScoringCache,
                   index: BoundIndex, k: int, separation_m: float, memory: str,
                   stats: PruneStats | None = None,
                   calibration: TargetCalibration | None = None) -> list[Target]:
    """`scoring.top_targets(score_layers(...), k, separation_m, memory, calibration)`, the
    same targets, scoring only the groups of cells whose bounds say they may matter (module
    docstring)."""
    stats = stats if stats is not None else PruneStats()
    calibration = (calibration or load_calibration()).without_agreement()
    query = unit_query(text_embedding)
    for p in placed:
        if p.layer.dim != query.size:
            raise ValueError(f"query width {query.size} != map's {p.layer.dim}")
    layers = _occupied(placed)
    if not layers or k <= 0:
        return []
    chunks = [chunk for _, layer_chunks in layers for chunk in layer_chunks]
    dtype = chunks[0].direction.dtype
    if any(chunk.direction.dtype != dtype for chunk in chunks):
        raise ValueError("the layers of one map must share one storage dtype")
    state = cache.state(layers, now_s, config)
    total = int(state.cells["cells"].shape[0])
    if total == 0 or state.layout is None:
        return []
    rows = index.rows(chunks)
    groups = index.groups(state, lambda: _make_groups(state, chunks))
    # The products as the pass computes them: the query rounded to the storage dtype.
    rounded = torch.from_numpy(query).to(
        torch.from_numpy(np.zeros(0, PRODUCT_DTYPES[dtype])).dtype)
    low_all, high_all = index.product_bounds(rounded.float().numpy())
    low, high = low_all[rows], high_all[rows]
    n_groups = groups.pair_bounds.size - 1
    pair_group = np.repeat(np.arange(n_groups), np.diff(groups.pair_bounds))
    has_pairs = np.diff(groups.pair_bounds) > 0
    upper = np.full(n_groups, -np.inf)
    lower = np.full(n_groups, np.inf)
    np.maximum.at(upper, pair_group, high[groups.pair_chunk])
    np.minimum.at(lower, pair_group, low[groups.pair_chunk])
    upper = np.where(upper >= 0, upper * groups.rho, upper)
    lower = np.where(lower < 0, lower * groups.rho, lower)
    upper = np.where(groups.zero_norm, np.maximum(upper, 0.0), upper)
    lower = np.where(groups.zero_norm, np.minimum(lower, 0.0), lower)
    upper = np.minimum(upper, 1.0)
    lower = np.maximum(lower, -1.0)
    sizes = np.diff(groups.layout.cell_bounds)
    live = np.flatnonzero(has_pairs & (sizes > 0))
    stats.groups, stats.cells = int(live.size), total
    work = _Pass(state, groups, chunks, query, stats)

    background = 0.0
    quantile = config.query.target_contrast_quantile
    if quantile is not None:
        stride = contrast_stride(total, config)
        if stride > 1:
            sample = work.cells_cosine(np.arange(0, total, stride))
            kth = min(sample.size - 1, int(quantile * sample.size))
            background = kth_smallest(sample, kth)
        else:
            kth = min(total - 1, int(quantile * total))
            background = _exact_kth(work, live, lower, upper, sizes, kth)
    stats.background = background if quantile is not None else None

    bound = np.maximum(upper[live] - np.float32(background), 0.0) * groups.best_weight[live]
    bound = bound * (1.0 + RELATIVE_MARGIN) + 1e-12
    order = live[np.argsort(-bound, kind="stable")]
    bound = np.sort(bound)[::-1]
    want = min(total, candidate_count(k))
    cells_all = state.cells["cells"]
    resolution = config.fusion.resolution_m
    pool_index = np.zeros(0, np.int64)  # the best `want` positive ranks known, sorted
    pool_rank = np.zeros(0, np.float32)
    rank_weight = state.rank_weight
    bg = np.float32(background)
    at = 0
    while at < order.size:
        beta = float(bound[at])
        if beta <= 1e-12:
            break  # no cell of the rest ranks above 0
        # Every cell ranked above beta is known, so the exhaustive pass's candidates begin
        # with these, in this order: done if they fill its candidates or give k targets.
        above = int(np.count_nonzero(pool_rank > beta))
        if above >= want or (above and len(_pick(
                cell_centre(cells_all[pool_index[:above]], resolution), k, separation_m)) == k):
            break
        batch = order[at:at + BATCH_GROUPS].tolist()
        work.score(batch)
        found_index, found_rank = [pool_index], [pool_rank]
        for i in batch:
            c0 = int(groups.layout.cell_bounds[i])
            cosine = work.cosine[i]
            rank = cosine - bg
            np.maximum(rank, 0.0, out=rank)
            rank *= rank_weight[c0:c0 + cosine.size]
            positive = np.flatnonzero(rank > 0)
            found_index.append(positive + c0)
            found_rank.append(rank[positive])
        pool_index, pool_rank = _best(cells_all, np.concatenate(found_index),
                                      np.concatenate(found_rank), want)
        at += len(batch)
    chosen = _pick(cell_centre(cells_all[pool_index], resolution), k, separation_m)
    return [_target(state, work, int(pool_index[i]), resolution, memory, calibration)
            for i in chosen]


def _best(cells: NDArray[np.int64], index: NDArray[np.int64], rank: NDArray[np.float32],
          want: int) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
    """The `want` best of some cells, best first and ties by cell, as `top_targets` orders."""
    if index.size > want:
        keep = np.argpartition(-rank, want - 1)[:want]
        index, rank = index[keep], rank[keep]
    by = np.lexsort((cells[index, 1], cells[index, 0], -rank))
    return index[by], rank[by]


def _pick(centres: NDArray[np.float64], k: int, separation_m: float) -> list[int]:
    """`top_targets`'s greedy pick among positive-ranked cells in order: each one farther than
    `separation_m` from every one picked before, until k."""
    chosen: list[int] = []
    for i in range(centres.shape[0]):
        if chosen and np.any(np.linalg.norm(centres[chosen] - centres[i], axis=1)
                             < separation_m):
            continue
        chosen.append(i)
        if len(chosen) == k:
            break
    return chosen


def _target(state: _CellState, work: _Pass, cell: int, resolution_m: float,
            memory: str, calibration: TargetCalibration) -> Target:
    cell_bounds = work.groups.layout.cell_bounds
    group = int(np.searchsorted(cell_bounds, cell, side="right") - 1)
    cosine = work.cosine[group][cell - int(cell_bounds[group])]
    heat = np.float32(cosine) * state.coherence[cell]
    centre = cell_centre(state.cells["cells"][cell:cell + 1], resolution_m)[0]
    confidence = float(state.confidence[cell])
    return Target(x_m=float(centre[0]), y_m=float(centre[1]), score=float(heat),
                  confidence=confidence, memory=memory,
                  probability=calibration.probability(float(heat), confidence))


def _exact_kth(work: _Pass, live: NDArray[np.int64], lower: NDArray[np.float64],
               upper: NDArray[np.float64], sizes: NDArray[np.int64], kth: int) -> float:
    """The kth smallest cosine over all cells, scoring only the groups whose interval meets
    the range where it can lie (`np.partition(cosines, kth)[kth]` of a full pass)."""
    counts = sizes[live]
    total = int(counts.sum())
    by_upper = np.argsort(upper[live], kind="stable")
    # The kth value is at most the least t with kth + 1 cells whose upper bound <= t...
    t_high = float(upper[live][by_upper][np.searchsorted(np.cumsum(counts[by_upper]), kth + 1)])
    by_lower = np.argsort(-lower[live], kind="stable")
    # ... and at least the largest t with total - kth cells whose lower bound >= t.
    t_low = float(lower[live][by_lower][np.searchsorted(np.cumsum(counts[by_lower]),
                                                         total - kth)])
    below = live[upper[live] < t_low]
    middle = live[(upper[live] >= t_low) & (lower[live] <= t_high)]
    skipped = int(sizes[below].sum())
    work.score(middle.tolist())
    values = np.concatenate([work.cosine[i] for i in middle.tolist()])
    at = kth - skipped
    # Valid bounds put the kth among the middle: fewer than kth + 1 cells lie below t_low,
    # fewer than total - kth above t_high.
    assert 0 <= at < values.size, "a chunk bound excluded a cell it holds"
    return float(np.partition(values, at)[at])

