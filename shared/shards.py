"""Which mapper shard owns which part of the map: square regions of chunks, rendezvous hashing.

A site too big for one host is split spatially: the map frame is cut into square *regions* of
`region_chunks` x `region_chunks` chunks (32 x 32 cells each), and every region belongs to
exactly one shard. Ownership is a pure function of the shard set, so every service computes
the same answer from what it sees (the live shards' liveliness tokens, or configuration) and
no coordinator is needed:

- a *static table* (configuration) names the owner of some regions outright;
- every other region goes to the shard of highest weight w(shard, region), a stable hash of
  both (rendezvous or highest-random-weight hashing, Thaler and Ravishankar 1998). When a shard
  joins, it takes only the regions where it now weighs most; when one leaves, only its regions
  move, each to its second-highest shard: the least movement any rule can have.

The hash is BLAKE2b of the shard id and the region's two integers, never Python's `hash()`
(salted per process), so two processes on two hosts agree. A table entry whose shard is not
in the set falls back to rendezvous over the set, so a table never leaves a region unowned.
"""

from __future__ import annotations

import hashlib
import math
import struct
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Region = tuple[int, int]
"""A region's integer coordinates: region (rx, ry) holds the cells with
floor(x / region_cells) = rx and floor(y / region_cells) = ry."""

DEFAULT_REGION_CHUNKS = 4
"""Regions of 4 x 4 chunks: 128 x 128 cells, 12.8 m a side at 0.1 m. Small enough that a
site of a few hundred metres has hundreds of regions to spread (rendezvous balances only
many of them), large enough that a frame (a few metres of floor) meets one to four."""


class ShardError(ValueError):
    """A shard id or a shard table that cannot be used."""


def validate_shard_id(shard_id: str) -> str:
    """A shard id is one Zenoh key chunk of letters, digits, '_' and '-' (it names keys)."""
    if (not isinstance(shard_id, str) or not 1 <= len(shard_id) <= 64
            or not all(c.isascii() and (c.isalnum() or c in "_-") for c in shard_id)):
        raise ShardError(f"shard id must be 1-64 characters of [A-Za-z0-9_-]: {shard_id!r:.80}")
    return shard_id


def weight(shard_id: str, region: Region) -> int:
    """The rendezvous weight of a region for a shard: the first 8 bytes of BLAKE2b over the
    shard id, a zero byte and the region's two coordinates as little-endian int64, read as an
    unsigned little-endian integer."""
    data = shard_id.encode() + b"\0" + struct.pack("<qq", int(region[0]), int(region[1]))
    return int.from_bytes(hashlib.blake2b(data, digest_size=8).digest(), "little")


def rendezvous_owner(shards: Iterable[str], region: Region) -> str:
    """The shard of highest weight for the region (ties, a 2^-64 chance, to the smaller id)."""
    best: tuple[int, str] | None = None
    for shard in shards:
        key = (weight(shard, region), shard)
        if best is None or key[0] > best[0] or (key[0] == best[0] and shard < best[1]):
            best = key
    if best is None:
        raise ShardError("no shard to own a region")
    return best[1]


def parse_table(table: Mapping[str, str]) -> dict[Region, str]:
    """A static table from configuration: keys "rx,ry" (a region's coordinates), values
    shard ids."""
    out: dict[Region, str] = {}
    for key, shard in table.items():
        try:
            rx, ry = (int(part) for part in str(key).split(","))
        except ValueError:
            raise ShardError(f"shard table key must be 'rx,ry' (two integers): {key!r}") from None
        out[(rx, ry)] = validate_shard_id(shard)
    return out


def shard_config_from_toml(path: str, shard_ids: Sequence[str] | None = None) -> ShardConfig:
    """The `[shards]` table of a mapper settings file (the one the shards read, so that the
    query service computes their owners: region size, table, hold), with `shard_ids` over
    the file's where given."""
    import tomllib

    with open(path, "rb") as handle:
        entry = dict(tomllib.load(handle).get("shards", {}))
    if shard_ids:
        entry["shard_ids"] = tuple(shard_ids)
    try:
        return ShardConfig(**{k: tuple(v) if k == "shard_ids" else v for k, v in entry.items()})
    except TypeError as exc:
        raise ShardError(f"{path} [shards]: {exc}") from None


@dataclass(frozen=True)
class ShardConfig:
    """How the map is split: the shard ids, the region size, and regions owned by table.

    One shard (the default) is the map unsplit: a mapper with it fuses every point and a query
    service asks the one mapper, exactly as without shards."""

    shard_ids: tuple[str, ...] = ("main",)
    """Every shard of the deployment (the query service's fan-out waits for these)."""
    region_chunks: int = DEFAULT_REGION_CHUNKS
    """A region's side in chunks."""
    table: dict[str, str] = field(default_factory=dict)
    """Static owners: "rx,ry" -> shard id; other regions by rendezvous over the shards."""
    live_owners: bool = True
    """Owners over the live shards (their liveliness tokens, `Membership`): a gone shard's
    regions are taken by the survivors the rule gives. False: over `shard_ids` always (a gone
    shard's regions are only reported missing)."""
    rejoin_hold_s: float = 2.0
    """A token that comes back after it went counts once it has held this long without a
    break (the flap debounce, `Membership`)."""

    def __post_init__(self) -> None:
        if not self.shard_ids or len(set(self.shard_ids)) != len(self.shard_ids):
            raise ShardError("shard_ids must be distinct and at least one")
        for shard in self.shard_ids:
            validate_shard_id(shard)
        if not 1 <= self.region_chunks <= 4096:
            raise ShardError("region_chunks must be in [1, 4096]")
        if not 0.0 <= self.rejoin_hold_s <= 3600.0:
            raise ShardError("rejoin_hold_s must be in [0, 3600]")
        for shard in parse_table(self.table).values():
            if shard not in self.shard_ids:
                raise ShardError(f"shard table names {shard!r}, not one of {self.shard_ids}")

    @property
    def sharded(self) -> bool:
        return len(self.shard_ids) > 1


class Membership:
    """The live shard set, from liveliness tokens as one process sees them, with the flap rule.

    - A token never seen before by this process counts at once (a deployment starting, or
      this process starting among shards already up).
    - A token that goes stops counting at once: its regions go to the survivors the rule
      gives from that moment (every frame meanwhile would otherwise be fused by no one).
    - A token that comes back after it went counts only once it has been there for
      `hold_s` without a break. A token that blinks therefore moves its regions away at its
      first blink and back once, `hold_s` after it steadies: never back and forth per frame.
    - This process's own shard always counts (it fuses its regions whatever it sees).
    - Tokens of shards not configured are ignored and counted (`unknown`).

    Thread-safe: Zenoh's threads report tokens, the fusion and query threads read `live`."""

    def __init__(self, configured: Iterable[str], hold_s: float, own: str | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.configured = frozenset(validate_shard_id(s) for s in configured)
        if hold_s < 0:
            raise ShardError("hold_s must be >= 0")
        self.hold_s = float(hold_s)
        self.own = own
        self.clock = clock
        """Seconds, for the hold (monotonic wall time; a test's own clock)."""
        self._since: dict[str, float] = {}
        """Present tokens: when each counts from (-inf: at once)."""
        self._seen: set[str] = set()
        self.unknown = 0
        self.departures = 0
        self.returns = 0
        self._lock = threading.Lock()

    def present(self, shard: str, now: float | None = None) -> None:
        """A shard's token is there (a put, or a history's replay of one)."""
        now = self.clock() if now is None else now
        with self._lock:
            if shard not in self.configured:
                self.unknown += 1
                return
            if shard in self._since:
                return
            returning = shard in self._seen
            self._since[shard] = now + self.hold_s if returning else -math.inf
            self.returns += returning
            self._seen.add(shard)

    def gone(self, shard: str) -> None:
        """A shard's token went (undeclared, or its session lost): it counts no more, at
        once."""
        with self._lock:
            if shard in self._since and shard != self.own:
                del self._since[shard]
                self.departures += 1

    def live(self, now: float | None = None) -> frozenset[str]:
        """The shards that count now (never empty where this process is a shard)."""
        now = self.clock() if now is None else now
        with self._lock:
            out = {s for s, since in self._since.items() if since <= now}
        if self.own is not None:
            out.add(self.own)
        return frozenset(out)

    def counters(self) -> dict[str, int]:
        with self._lock:
            return {"shard.departures": self.departures, "shard.returns": self.returns,
                    "shard.unknown_tokens": self.unknown}


def shard_of_alive_key(key: str) -> str | None:
    """The shard id of a `crossmaps/mapper/<shard>/alive` key (any prefix), None where the
    key is not one."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[-1] != "alive" or parts[-3] != "mapper":
        return None
    try:
        return validate_shard_id(parts[-2])
    except ShardError:
        return None


class Ownership:
    """Region owners for one shard set (rendezvous over it, the static table first), with the
    owner of each region seen kept: a frame meets a few regions, a query's cells a few
    hundred, so the hashes are computed once per region."""

    def __init__(self, shards: Iterable[str], region_cells: int,
                 table: Mapping[Region, str] | None = None) -> None:
        self.shards = tuple(sorted({validate_shard_id(s) for s in shards}))
        if not self.shards:
            raise ShardError("no shard to own the map")
        if region_cells < 1:
            raise ShardError("region_cells must be >= 1")
        self.region_cells = int(region_cells)
        self.table = {r: s for r, s in (table or {}).items() if s in self.shards}
        """The table's entries whose shard is in the set (the others fall to rendezvous)."""
        self._owners: dict[Region, str] = {}

    @classmethod
    def from_config(cls, config: ShardConfig, chunk_cells: int,
                    live: Iterable[str] | None = None) -> Ownership:
        """Over the configured shards, or over `live` ones where given."""
        return cls(config.shard_ids if live is None else live,
                   config.region_chunks * chunk_cells, parse_table(config.table))

    def owner(self, region: Region) -> str:
        region = (int(region[0]), int(region[1]))
        found = self._owners.get(region)
        if found is None:
            found = self.table.get(region) or rendezvous_owner(self.shards, region)
            self._owners[region] = found
        return found

    def regions_of(self, cells: NDArray[np.integer]) -> NDArray[np.int64]:
        """(N, 2) region of each (N, 2) map cell (floor division: negative cells included; an
        arithmetic shift where the side is a power of two, which is the same and 5x faster)."""
        cells = np.asarray(cells, np.int64).reshape(-1, 2)
        side = self.region_cells
        if side & (side - 1) == 0:
            return np.right_shift(cells, side.bit_length() - 1)
        return np.floor_divide(cells, side)

    def mask(self, cells: NDArray[np.integer], shard: str) -> NDArray[np.bool_]:
        """Whether each map cell lies in a region `shard` owns: the owners of the regions in
        the cells' bounding box in a small table, looked up by each cell's region (linear in
        the cells: a pass's million cells cost milliseconds, where sorting them for their
        distinct regions took seconds)."""
        regions = self.regions_of(cells)
        if regions.shape[0] == 0:
            return np.zeros(0, bool)
        rx, ry = np.ascontiguousarray(regions.T)  # column reductions of (N, 2) are 10x slower
        lo = (int(rx.min()), int(ry.min()))
        width, height = int(rx.max()) - lo[0] + 1, int(ry.max()) - lo[1] + 1
        if width * height > 4 * regions.shape[0] + 1024:  # scattered cells: only theirs
            unique, inverse = np.unique(regions, axis=0, return_inverse=True)
            owned = np.array([self.owner((int(r[0]), int(r[1]))) == shard for r in unique],
                             bool)
            return owned[inverse.reshape(-1)]
        table = np.array([[self.owner((lo[0] + x, lo[1] + y)) == shard
                           for y in range(height)] for x in range(width)], bool)
        rx -= lo[0]
        rx *= height
        rx += ry
        rx -= lo[1]
        return table.reshape(-1).take(rx)

    def owned_regions(self, regions: Iterable[Region], shard: str) -> list[Region]:
        """Those of `regions` that `shard` owns."""
        return [r for r in regions if self.owner(r) == shard]

    def region_box_m(self, region: Region, resolution_m: float) -> tuple[float, float, float,
                                                                          float]:
        """[x0, y0, x1, y1] in map metres that a region covers."""
        side = self.region_cells * resolution_m
        return (region[0] * side, region[1] * side, (region[0] + 1) * side,
                (region[1] + 1) * side)


# -- merging the shards' answers (the query service's side) -------------------------------

def candidate_count(k: int) -> int:
    """How many of the best-ranked cells the greedy selection looks among for k targets: the
    mapper's `scoring.candidate_count`, which a shard sends at most of."""
    return max(64, 64 * k)


def merged_background(samples: Sequence[NDArray[np.floating]], cells: Sequence[int],
                      quantile: float | None, contrast_cells: int | None
                      ) -> tuple[float, bool]:
    """The background of one memory over every shard: the `quantile` of the union of their
    cosine samples, as one map takes it of its cells (the k-th smallest, k = int(q n)), and
    whether it is the one map's exactly: every shard sent all its cells and the map has no
    more than `contrast_cells` (past that one map samples every n-th cell in its own order,
    which shards cannot reproduce; their union's quantile is then the estimate)."""
    if quantile is None:
        return 0.0, True
    union = np.concatenate([np.asarray(s, np.float32) for s in samples]) if samples else \
        np.zeros(0, np.float32)
    if union.size == 0:
        return 0.0, True
    total = int(sum(cells))
    exact = union.size == total and (contrast_cells is None or total <= contrast_cells)
    k = min(union.size - 1, int(quantile * union.size))
    return float(np.partition(union, k)[k]), exact


@dataclass(frozen=True)
class MergedTarget:
    x_m: float
    y_m: float
    score: float
    confidence: float


def merge_targets(cells: NDArray[np.int64], rank: NDArray[np.float32],
                  heat: NDArray[np.float32], confidence: NDArray[np.float32], k: int,
                  separation_m: float, resolution_m: float) -> list[MergedTarget]:
    """The k best distinct places among every shard's candidates: best rank first (ties by
    cell), skipping cells within `separation_m` of a better target, across region borders;
    the same greedy walk over the same best `candidate_count(k)` cells as the mapper's
    `scoring.top_targets` on one map (each shard sends its best that many, so the union holds
    the map's best that many)."""
    if cells.shape[0] == 0 or k <= 0:
        return []
    order = np.lexsort((cells[:, 1], cells[:, 0], -rank))[:candidate_count(k)]
    centres = (cells[order].astype(np.float64) + 0.5) * resolution_m
    chosen: list[int] = []
    for i in range(order.size):
        if rank[order[i]] <= 0:
            break
        if chosen and np.any(np.linalg.norm(centres[chosen] - centres[i], axis=1)
                             < separation_m):
            continue
        chosen.append(i)
        if len(chosen) == k:
            break
    return [MergedTarget(float(centres[i, 0]), float(centres[i, 1]), float(heat[order[i]]),
                         float(confidence[order[i]])) for i in chosen]


def stitch(rasters: Sequence[tuple[tuple[float, float], float, NDArray[np.float32]]]
           ) -> tuple[tuple[float, float], NDArray[np.float32]] | None:
    """One heatmap from the shards' (origin_m, resolution_m, values): each raster covers its
    cells' bounding box with NaN where it has none, the shards' cells are disjoint, so each
    cell of the union's box takes the one value that is not NaN. Origins are cell corners,
    so they are placed by whole cells."""
    if not rasters:
        return None
    res = rasters[0][1]
    corners = [(round(o[0] / res), round(o[1] / res)) for o, _, _ in rasters]
    x0 = min(c[0] for c in corners)
    y0 = min(c[1] for c in corners)
    x1 = max(c[0] + v.shape[1] for c, (_, _, v) in zip(corners, rasters, strict=True))
    y1 = max(c[1] + v.shape[0] for c, (_, _, v) in zip(corners, rasters, strict=True))
    out = np.full((y1 - y0, x1 - x0), np.nan, np.float32)
    for (cx, cy), (_, _, values) in zip(corners, rasters, strict=True):
        window = out[cy - y0:cy - y0 + values.shape[0], cx - x0:cx - x0 + values.shape[1]]
        seen = ~np.isnan(values)
        window[seen] = values[seen]
    return (float(np.int64(x0) * res), float(np.int64(y0) * res)), out


def regions_in_box(box_m: tuple[float, float, float, float], region_side_m: float,
                   most: int = 4096) -> list[Region]:
    """The regions that meet a box in metres (at most `most`, row by row)."""
    x0, y0, x1, y1 = box_m
    rx = range(math.floor(x0 / region_side_m), math.floor(x1 / region_side_m) + 1)
    ry = range(math.floor(y0 / region_side_m), math.floor(y1 / region_side_m) + 1)
    out: list[Region] = []
    for y in ry:
        for x in rx:
            out.append((x, y))
            if len(out) >= most:
                return out
    return out
