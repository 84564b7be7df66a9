"""Sparse, unbounded cell storage: spatial chunks of plain numpy arrays.

A `CellLayer` is a top-down grid in one frame (a rover's odom frame), of unbounded extent. It is
split into square chunks of `chunk_cells` x `chunk_cells` cells; each `Chunk` keeps compact arrays
for just its occupied cells, so memory grows with what was seen, not with the bounding box, and a
chunk is a self-contained unit of plain arrays that can be committed to a database, shipped, or
served from another host.

Per cell (one slot of a chunk):
- `direction` (D, float16 by default) and `s_norm` (float32): the semantic accumulator
  S = s_norm * direction, kept as unit direction plus norm so that float16 storage never
  overflows however much evidence a cell collects. With `int8` storage (`quantize`) the
  direction is D int8 codes and a float32 `code_scale`: direction = code_scale * codes, the
  codes the direction rounded at 127 / its largest component, the scale giving back its norm
  (half the bytes of float16, for maps too big for them). Fusion rewrites a cell's codes at
  every update, so it rounds them with a dither (`fusion_dither`): rounded to nearest, an
  update smaller than half a step is lost every time and a slowly turning direction never
  turns (0.053 largest heatmap error against float16 on the shipped scenarios, 0.006 dithered);
- `weight` (W): the decayed confidence accumulator;
- `coherence_weight`: the sum of the confidences that built S, decayed exactly as S is, so that
  coherence = |S| / coherence_weight is the norm of the (confidence-weighted) mean of the unit
  embeddings fused, in [0, 1] by the triangle inequality whatever decay and caps do;
- `count`: observations fused; `viewpoints`: bitmask of azimuth bins; `passes`: separate
  passes (visits after `pass_gap_s` unseen) whose evidence agreed with the cell's, counted
  beside the bins for promotion (see `fusion.py`); in an LTM layer, where nothing is
  promoted by passes, `passes` counts the landmark's misses instead (frames in a row that saw
  through its place, `FleetMap._expected_misses`); `top_m`: the highest point of the evidence
  above the layer's floor (z = 0), the most any frame's points in the cell reached (float16, in
  the record's padding: no byte more a cell), which says how tall a landmark is, so that a flat
  one (the floor, a rug) is never judged by what passes above it; `first_seen_s`,
  `last_seen_s`: sensor time; `mean_seen_s`: the mean sensor time of the evidence, weighted as
  W is (where along its rover's trajectory the cell's evidence comes from: submaps split by it).
Values are stored "as of last_seen_s": decay to another time is applied when read.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray

SCALAR_FIELDS: dict[str, type] = {
    "s_norm": np.float32,
    "weight": np.float32,
    "coherence_weight": np.float32,
    "count": np.uint32,
    "viewpoints": np.uint8,
    "passes": np.uint8,
    "top_m": np.float16,
    "first_seen_s": np.float64,
    "last_seen_s": np.float64,
    "mean_seen_s": np.float64,
    "local": np.int32,
}


SCALAR_RECORD = np.dtype(list(SCALAR_FIELDS.items()), align=True)
"""A chunk keeps its scalar fields as one record array: one gather or scatter moves them all."""

MAX_TABLE_CELLS = 1 << 22
"""Largest bounding box (in cells) for which `block_of_points` uses a presence table."""

_RECORD_BYTES = np.dtype((np.void, SCALAR_RECORD.itemsize))
"""Records as opaque bytes: numpy moves those 10x faster than a structured dtype."""

STATE_FIELDS = tuple(name for name in SCALAR_FIELDS if name != "local")
"""The scalar fields fusion reads and writes (`local` only says where a slot lives)."""


STAMPS = itertools.count(1)
"""Process-wide, so that a stamp names one chunk's state as it was at one moment."""
SERIALS = itertools.count(1)
"""Process-wide creation order of chunks and layers: a canonical order for composing them."""


def pack_cells(cells: NDArray[np.int64]) -> NDArray[np.int64]:
    """One int64 key per (ix, iy) cell (each index must fit in 32 bits)."""
    return (cells[:, 0] << 32) | (cells[:, 1] & 0xFFFFFFFF)


PRODUCT_DTYPES = {np.dtype(np.float16): np.dtype(np.float16),
                  np.dtype(np.float32): np.dtype(np.float32),
                  np.dtype(np.int8): np.dtype(np.float16)}
"""The dtype a query pass computes a storage dtype's dot products in: int8 codes are exact
in float16, so their products are float16 matrix-vector products like float16 storage's."""


def quantize(vectors: NDArray[np.floating], dither: NDArray[np.float32] | None = None,
             ) -> tuple[NDArray[np.int8], NDArray[np.float32]]:
    """int8 codes and per-row scales of (n, D) vectors: codes = round(127 v / max|v|), scale =
    |v| / |codes|, so that scale * codes has v's norm and direction to within half a code
    step per component (zero rows stay zero). With a `dither` (n, D) in [0, 1), codes =
    floor(127 v / max|v| + dither) instead: within a step, and unbiased over dithers spread
    evenly, so that repeated small updates add up (see `fusion_dither`)."""
    v = np.asarray(vectors, np.float32)
    top = np.abs(v).max(axis=1, initial=0.0)
    step = np.divide(np.float32(127.0), top, out=np.zeros_like(top), where=top > 0)
    scaled = v * step[:, None]
    if dither is None:
        codes = np.rint(scaled).astype(np.int8)
    else:
        scaled += dither
        codes = np.clip(np.floor(scaled, out=scaled), -127, 127).astype(np.int8)
    code_norm = np.sqrt(np.einsum("ij,ij->i", codes, codes, dtype=np.float32))
    norm = np.sqrt(np.einsum("ij,ij->i", v, v))
    scale = np.divide(norm, code_norm, out=np.zeros_like(norm), where=code_norm > 0)
    return codes, scale.astype(np.float32)


DITHER_ROWS = 4096
"""Rows of the fixed dither table (`fusion_dither`): 12.6 MB of float32 at D = 768."""


@functools.cache
def _dither_table(dim: int) -> NDArray[np.float32]:
    return np.random.default_rng(0x1D17).random((DITHER_ROWS, dim), dtype=np.float32)


def fusion_dither(cells: NDArray[np.int64], count: NDArray[np.integer],
                  dim: int) -> NDArray[np.float32]:
    """The dither with which fusion rounds the codes of `cells` (C x 2) holding `count`
    observations: a row of a fixed uniform table picked by a hash of the cell and its count,
    so that each update of a cell draws another row and the same frames give the same codes,
    bit for bit (sensor data and arrival order only; no random state)."""
    with np.errstate(over="ignore"):
        x = (pack_cells(cells).astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
             + np.asarray(count, np.uint64) * np.uint64(0xBF58476D1CE4E5B9))
        x ^= x >> np.uint64(31)
        x *= np.uint64(0x94D049BB133111EB)
        x ^= x >> np.uint64(29)
    return _dither_table(dim)[x % np.uint64(DITHER_ROWS)]


def codes_float16(codes: torch.Tensor) -> torch.Tensor:
    """int8 codes as float16 (exact), through float32: torch's direct int8 -> float16 cast is
    3x slower on this CPU (2.0 ms against 0.67 ms for a 1024 x 768 chunk)."""
    return torch.empty(codes.shape, dtype=torch.float32).copy_(codes).half()


def dequantize(codes: NDArray[np.int8], scale: NDArray[np.float32]) -> NDArray[np.float32]:
    """The float32 vectors of int8 codes and their scales."""
    out = codes.astype(np.float32)
    out *= scale[:, None]
    return out


class _ScalarField:
    """A chunk's scalar field by name: a (strided, writable) view of its record array."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, chunk: Chunk, owner: type | None = None) -> NDArray[np.generic]:
        return chunk.scalars[self.name]


class Chunk:
    """The occupied cells of one chunk, as compact growable arrays."""

    s_norm = _ScalarField()
    weight = _ScalarField()
    coherence_weight = _ScalarField()
    count = _ScalarField()
    viewpoints = _ScalarField()
    passes = _ScalarField()
    top_m = _ScalarField()
    first_seen_s = _ScalarField()
    last_seen_s = _ScalarField()
    mean_seen_s = _ScalarField()
    local = _ScalarField()

    def __init__(self, key: tuple[int, int], chunk_cells: int, dim: int, dtype: np.dtype) -> None:
        self.key = key
        self.chunk_cells = chunk_cells
        self.dim = dim
        self.serial = next(SERIALS)
        """When the chunk was made, among all chunks (see `SERIALS`)."""
        self.size = 0
        self._cells: NDArray[np.int64] | None = None
        self._slot_of_local = np.full(chunk_cells * chunk_cells, -1, np.int32)
        capacity = 16
        self.direction = np.zeros((capacity, dim), dtype)
        self.code_scale: NDArray[np.float32] | None = (
            np.zeros(capacity, np.float32) if np.dtype(dtype) == np.int8 else None)
        """int8 storage: per slot, the scale of its codes (see `quantize`); else None."""
        self.scalars = np.zeros(capacity, SCALAR_RECORD)
        self.stamp = next(STAMPS)
        """New whenever a block stores into this chunk (`CellBlock.write`, vectors and records
        together): caches of what a chunk gives (`scoring.ScoringCache`) know it unchanged while
        its stamp and its size stay. Code that writes the arrays in place must `touch` it."""
        self.slot_stamps = np.full(capacity, self.stamp, np.int64)
        """Per slot, the stamp the chunk took when that slot was last stored: a cache of what
        one slot gives knows it unchanged while its stamp stays (stamps are never reused, so
        a stamp and a slot name one vector of one chunk)."""

    def touch(self, slots: NDArray[np.integer] | slice = slice(None)) -> None:
        """Take a new stamp, for the chunk and for the `slots` written (all by default)."""
        self.stamp = next(STAMPS)
        self.slot_stamps[slots] = self.stamp

    @property
    def capacity(self) -> int:
        return int(self.direction.shape[0])

    def _grow(self, needed: int) -> None:
        capacity = self.capacity
        while capacity < needed:
            capacity *= 2
        if capacity == self.capacity:
            return
        direction = np.zeros((capacity, self.dim), self.direction.dtype)
        direction[: self.size] = self.direction[: self.size]
        self.direction = direction
        if self.code_scale is not None:
            code_scale = np.zeros(capacity, np.float32)
            code_scale[: self.size] = self.code_scale[: self.size]
            self.code_scale = code_scale
        scalars = np.zeros(capacity, SCALAR_RECORD)
        scalars[: self.size] = self.scalars[: self.size]
        self.scalars = scalars
        slot_stamps = np.full(capacity, self.stamp, np.int64)
        slot_stamps[: self.size] = self.slot_stamps[: self.size]
        self.slot_stamps = slot_stamps

    def lookup(self, local: NDArray[np.integer]) -> NDArray[np.int32]:
        """Slots of local cell ids, -1 where the cell is empty."""
        return self._slot_of_local[local]

    def allocate(self, local: NDArray[np.integer], stamp_s: float) -> NDArray[np.int32]:
        """Slots for distinct local cell ids, creating empty cells where needed."""
        slots = self._slot_of_local[local].copy()
        new = slots < 0
        if new.any():
            fresh = np.asarray(local)[new]
            first = self.size
            self._grow(first + fresh.size)
            new_slots = np.arange(first, first + fresh.size, dtype=np.int32)
            self._slot_of_local[fresh] = new_slots
            self.local[new_slots] = fresh
            self.first_seen_s[new_slots] = stamp_s
            self.last_seen_s[new_slots] = stamp_s
            self.mean_seen_s[new_slots] = stamp_s
            self.size += fresh.size
            slots[new] = new_slots
        return slots

    def vectors(self, slots: NDArray[np.integer] | slice = slice(None)) -> NDArray[np.float32]:
        """The stored directions of some slots as float32 (decoded where int8)."""
        if self.code_scale is None:
            return self.direction[slots].astype(np.float32)
        return dequantize(self.direction[slots], self.code_scale[slots])

    def set_vectors(self, slots: NDArray[np.integer], vectors: NDArray[np.floating]) -> None:
        """Store directions into some slots in the chunk's dtype (quantized where int8) and
        take a new stamp (see `touch`)."""
        if self.code_scale is None:
            self.direction[slots] = vectors
        else:
            self.direction[slots], self.code_scale[slots] = quantize(vectors)
        self.touch(slots)

    def empty(self, slots: NDArray[np.integer]) -> None:
        """Empty some slots' evidence (a retired landmark, cleared STM): no direction, norm,
        weight, count, viewpoints or height; the slots stay, and take a new stamp (see `touch`)."""
        self.direction[slots] = 0
        for name in ("s_norm", "weight", "coherence_weight", "top_m"):
            getattr(self, name)[slots] = 0.0
        self.count[slots] = 0
        self.viewpoints[slots] = 0
        self.touch(slots)

    def cells(self, keep: bool = True) -> NDArray[np.int64]:
        """Global (ix, iy) of the occupied cells (size x 2); cached until the chunk changes.
        `keep=False` does not cache them (16 bytes a cell kept on the chunk for a caller that
        keeps its own copy, as the scoring pass's chunk parts do)."""
        if self._cells is not None and self._cells.shape[0] == self.size:
            return self._cells
        n = self.chunk_cells
        local = self.local[: self.size].astype(np.int64)
        cells = np.stack([self.key[0] * n + local % n, self.key[1] * n + local // n], axis=1)
        if keep:
            self._cells = cells
        return cells

    def arrays(self) -> dict[str, NDArray[np.generic]]:
        """The chunk's state as plain arrays (views, trimmed to the occupied slots)."""
        out = {"direction": self.direction[: self.size]}
        if self.code_scale is not None:
            out["code_scale"] = self.code_scale[: self.size]
        for name in SCALAR_FIELDS:
            out[name] = getattr(self, name)[: self.size]
        return out

    @classmethod
    def from_arrays(cls, key: tuple[int, int], chunk_cells: int,
                    arrays: dict[str, NDArray[np.generic]]) -> Chunk:
        direction = arrays["direction"]
        chunk = cls(key, chunk_cells, int(direction.shape[1]), direction.dtype)
        n = int(direction.shape[0])
        chunk._grow(n)
        chunk.direction[:n] = direction
        if chunk.code_scale is not None:
            chunk.code_scale[:n] = np.asarray(arrays["code_scale"], np.float32)
        for name, kind in SCALAR_FIELDS.items():
            getattr(chunk, name)[:n] = np.asarray(arrays[name], kind)
        chunk.size = n
        local = chunk.local[:n]
        if np.any(local < 0) or np.any(local >= chunk_cells * chunk_cells):
            raise ValueError("chunk arrays hold a cell outside the chunk")
        if np.unique(local).size != n:
            raise ValueError("chunk arrays hold a cell twice")
        chunk._slot_of_local[local] = np.arange(n, dtype=np.int32)
        return chunk

    def nbytes(self) -> int:
        """Bytes held for occupied cells (what a cell costs, not the spare capacity)."""
        per_cell = self.dim * self.direction.dtype.itemsize
        per_cell += 0 if self.code_scale is None else self.code_scale.itemsize
        per_cell += SCALAR_RECORD.itemsize  # the record as held, padding included
        return self.size * per_cell + self._slot_of_local.nbytes


@dataclass(frozen=True)
class CellRefs:
    """Where a set of cells lives: chunk keys and slots, grouped by chunk."""

    chunk_keys: list[tuple[int, int]]
    """One key per group."""
    groups: list[NDArray[np.int64]]
    """For each group, the positions (into the caller's cell list) that fall in that chunk."""
    slots: list[NDArray[np.int32]]
    """For each group, the slots of those cells in the chunk (-1 where absent on lookup)."""


Run = tuple[Chunk, int, int, NDArray[np.int32]]
"""A chunk, the [start, end) range of a block's cells that live in it, and their slots there."""


class CellBlock:
    """A working copy of some cells' state as flat arrays, and where to store it back.

    The cells are distinct and reordered so that each chunk's cells form one contiguous run: a
    block is loaded with one gather per chunk for the vectors and one for the scalar records,
    and stored back with one scatter each; the float16 <-> float32 casts happen once per block.
    """

    def __init__(self, layer: CellLayer, cells: NDArray[np.int64], order: NDArray[np.int64],
                 runs: list[Run]) -> None:
        self.layer = layer
        self.cells = cells
        """(C, 2) the cells, in run order."""
        self.order = order
        """Position of each run-ordered cell in the caller's list: `cells = given[order]`."""
        self._runs = runs
        n = int(order.shape[0])
        stored = np.empty((n, layer.dim), layer.dtype)
        self._records = np.empty(n, SCALAR_RECORD)
        records = self._records.view(_RECORD_BYTES)
        code_scale = np.empty(n, np.float32) if layer.dtype == np.int8 else None
        for chunk, start, end, run_slots in runs:
            np.take(chunk.direction, run_slots, axis=0, out=stored[start:end])
            np.take(chunk.scalars.view(_RECORD_BYTES), run_slots, out=records[start:end])
            if code_scale is not None:
                np.take(chunk.code_scale, run_slots, out=code_scale[start:end])
        self.direction = (_cast(stored, np.float32) if code_scale is None
                          else dequantize(stored, code_scale))
        """(C, D) float32 unit directions (a working copy)."""

    def __len__(self) -> int:
        return int(self.order.shape[0])

    def state(self) -> dict[str, NDArray[np.generic]]:
        """Every field as loaded (direction as float32), in run order."""
        return {"direction": self.direction,
                **{name: self._records[name].copy() for name in STATE_FIELDS}}

    def write(self, update: dict[str, NDArray[np.generic]]) -> None:
        """Store new values of some fields (flat, in run order); mark the chunks dirty."""
        for name, values in update.items():
            if name == "direction":
                self.direction = values
            else:
                self._records[name] = values
        code_scale = None
        if self.layer.dtype == np.int8:
            codes, code_scale = quantize(self.direction, fusion_dither(
                self.cells, self._records["count"], self.layer.dim))
            stored = _row_bytes(codes)
        else:
            stored = _row_bytes(np.ascontiguousarray(_cast(self.direction, self.layer.dtype)))
        records = self._records.view(_RECORD_BYTES)
        for chunk, start, end, run_slots in self._runs:
            _row_bytes(chunk.direction)[run_slots] = stored[start:end]
            if code_scale is not None:
                chunk.code_scale[run_slots] = code_scale[start:end]
            chunk.touch(run_slots)
            chunk.scalars.view(_RECORD_BYTES)[run_slots] = records[start:end]
        self.layer.mark_dirty([run[0].key for run in self._runs])


def _row_bytes(rows: NDArray[np.generic]) -> NDArray[np.void]:
    """A C-contiguous (n, D) array as n opaque rows: numpy scatters those faster than 2-D rows."""
    return rows.view(np.dtype((np.void, rows.shape[1] * rows.itemsize)))[:, 0]


_TORCH_FLOATS = {np.dtype(np.float16): torch.float16, np.dtype(np.float32): torch.float32}


def _cast(values: NDArray[np.floating], dtype: np.dtype | type) -> NDArray[np.floating]:
    """`values` as `dtype`, through torch: numpy's float16 casts are 10x slower on this CPU."""
    if values.dtype == dtype:
        return values
    tensor = torch.from_numpy(np.ascontiguousarray(values))
    return tensor.to(_TORCH_FLOATS[np.dtype(dtype)]).numpy()


class CellLayer:
    """An unbounded sparse grid in one frame, stored as chunks."""

    def __init__(self, dim: int, resolution_m: float, chunk_cells: int,
                 dtype: str | np.dtype = "float16") -> None:
        self.dim = dim
        self.resolution_m = resolution_m
        self.chunk_cells = chunk_cells
        self.dtype = np.dtype(dtype)
        self.serial = next(SERIALS)
        """When the layer was made, among all layers and chunks (see `SERIALS`)."""
        self.order_key: tuple = (self.serial,)
        """Where the layer stands when layers are composed (its entries add to a shared cell in
        this order): by default when it was made; an owner that restores layers from a file
        gives them keys that survive it (`FleetMap`: rover, piece, memory)."""
        self.chunks: dict[tuple[int, int], Chunk] = {}
        self.dirty: set[tuple[int, int]] = set()
        """Chunks changed since the last `take_dirty()` (what persistence must commit)."""
        self.version = 0
        """Bumped whenever chunks are marked dirty (a block written, chunks added): a cheap
        sign that a summary of the layer may be stale."""

    def __len__(self) -> int:
        return sum(c.size for c in self.chunks.values())

    def __iter__(self) -> Iterator[Chunk]:
        return iter(self.chunks.values())

    def split(self, cells: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Chunk coordinates and local ids of global cells (N x 2)."""
        n = self.chunk_cells
        chunk_xy = np.floor_divide(cells, n)
        rem = cells - chunk_xy * n
        return chunk_xy, rem[:, 0] + rem[:, 1] * n

    def locate(self, cells: NDArray[np.int64], create: bool, stamp_s: float = 0.0) -> CellRefs:
        """Group distinct global cells by chunk and find (or create) their slots."""
        chunk_xy, local = self.split(cells)
        packed = pack_cells(chunk_xy)
        order = np.argsort(packed, kind="stable")
        sorted_keys = packed[order]
        bounds = [0, *(np.flatnonzero(sorted_keys[1:] != sorted_keys[:-1]) + 1).tolist(),
                  sorted_keys.size]
        keys, groups, slots = [], [], []
        for start, end in itertools.pairwise(bounds):
            members = order[start:end]
            key = tuple(chunk_xy[members[0]].tolist())
            chunk = self.chunks.get(key)
            if chunk is None:
                if not create:
                    keys.append(key)
                    groups.append(members)
                    slots.append(np.full(members.size, -1, np.int32))
                    continue
                chunk = self.chunks[key] = Chunk(key, self.chunk_cells, self.dim, self.dtype)
            found = (chunk.allocate(local[members], stamp_s) if create
                     else chunk.lookup(local[members]))
            keys.append(key)
            groups.append(members)
            slots.append(found)
        return CellRefs(keys, groups, slots)

    def block(self, cells: NDArray[np.int64], stamp_s: float) -> CellBlock:
        """Find or create distinct cells and order them by chunk (see `CellBlock`)."""
        refs = self.locate(cells, create=True, stamp_s=stamp_s)
        order = np.concatenate(refs.groups) if refs.groups else np.zeros(0, np.int64)
        runs, start = [], 0
        for key, group, slots in zip(refs.chunk_keys, refs.groups, refs.slots, strict=True):
            runs.append((self.chunks[key], start, start + group.size, slots))
            start += group.size
        return CellBlock(self, cells[order], order, runs)

    def block_of_points(self, point_cells: NDArray[np.int64],
                        stamp_s: float) -> tuple[CellBlock, NDArray[np.int64]]:
        """The distinct cells of (N, 2) points, found or created, as a block; and each point's
        index into the block.

        A frame covers a bounded patch (its depth range bounds it), so a presence table over
        its bounding box, laid out chunk by chunk, finds the distinct cells already grouped
        into chunk runs, with no sorting. A box too large to tabulate is sorted instead.
        """
        n = self.chunk_cells
        per_chunk = n * n
        columns = np.ascontiguousarray(point_cells.T)  # numpy reduces rows far faster than columns
        low_x, low_y = (columns.min(axis=1) // n).tolist()
        high_x, high_y = (columns.max(axis=1) // n).tolist()
        span_x, span_y = high_x - low_x + 1, high_y - low_y + 1
        if span_x * span_y * per_chunk > MAX_TABLE_CELLS:
            return self._block_of_points_sorted(point_cells, stamp_s)
        # Table key ((cx - low_x) * span_y + cy - low_y) * n^2 + x % n + (y % n) * n of cell
        # (x, y) in chunk (cx, cy) = (x // n, y // n); the terms in cy cancel, leaving
        # cx * (span_y * n^2 - n) + x + y * n - (low_x * span_y + low_y) * n^2.
        x, y = columns
        key = x // n
        key *= span_y * per_chunk - n
        key += x
        key += y * n
        key -= (low_x * span_y + low_y) * per_chunk
        present = np.zeros(span_x * span_y * per_chunk, bool)
        present[key] = True
        found = np.flatnonzero(present)
        index_of_key = np.empty(present.size, np.int64)
        index_of_key[found] = np.arange(found.size)
        found_chunk, found_local = np.divmod(found, per_chunk)
        runs, start = [], 0
        for table_chunk, size in enumerate(np.bincount(found_chunk).tolist()):
            if size == 0:
                continue
            cx, cy = divmod(table_chunk, span_y)
            chunk_key = (low_x + cx, low_y + cy)
            chunk = self.chunks.get(chunk_key)
            if chunk is None:
                chunk = self.chunks[chunk_key] = Chunk(chunk_key, n, self.dim, self.dtype)
            runs.append((chunk, start, start + size,
                         chunk.allocate(found_local[start:start + size], stamp_s)))
            start += size
        chunk_x, chunk_y = np.divmod(found_chunk, span_y)
        cells = np.stack([(chunk_x + low_x) * n + found_local % n,
                          (chunk_y + low_y) * n + found_local // n], axis=1)
        return CellBlock(self, cells, np.arange(found.size), runs), index_of_key[key]

    def _block_of_points_sorted(self, point_cells: NDArray[np.int64],
                                stamp_s: float) -> tuple[CellBlock, NDArray[np.int64]]:
        """`block_of_points` for points spread too far for a presence table."""
        _, first, inverse = np.unique(pack_cells(point_cells), return_index=True,
                                      return_inverse=True)
        block = self.block(point_cells[first], stamp_s)
        position = np.empty(len(block), np.int64)
        position[block.order] = np.arange(len(block))
        return block, position[inverse]

    def mark_dirty(self, keys: list[tuple[int, int]]) -> None:
        self.dirty.update(keys)
        self.version += 1

    def take_dirty(self) -> set[tuple[int, int]]:
        dirty, self.dirty = self.dirty, set()
        return dirty

    def gather(self) -> dict[str, NDArray[np.generic]]:
        """All cells' state concatenated (cells as global ix, iy): for queries and tests."""
        chunks = [c for c in self.chunks.values() if c.size]
        if not chunks:
            out = {"cells": np.zeros((0, 2), np.int64),
                   "direction": np.zeros((0, self.dim),
                                         np.float32 if self.dtype == np.int8 else self.dtype)}
            for name, kind in SCALAR_FIELDS.items():
                out[name] = np.zeros(0, kind)
            return out
        out = {"cells": np.concatenate([c.cells() for c in chunks])}
        for name in ("direction", *SCALAR_FIELDS):
            out[name] = np.concatenate([c.arrays()[name] for c in chunks])
        if self.dtype == np.int8:  # directions as numbers, not codes
            out["direction"] = np.concatenate([c.vectors(slice(0, c.size)) for c in chunks])
        return out

    def nbytes(self) -> int:
        return sum(c.nbytes() for c in self.chunks.values())
