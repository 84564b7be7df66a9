"""A mapper as one shard of a map split across hosts (`crossmaps mapper --shard-id ID`).

Every shard receives every rover's frames and tiles (Zenoh fans them out) and fuses only the
points that land in its regions (`shared/shards.py`): a frame's points are back-projected as
always, placed in the map frame by the map <- odom of the piece they fuse into (the placement
the queries use, `scoring.place_cells`), and those in other shards' regions are left out before
fusion. Fusion, promotion, passes and viewpoint bins are per cell, and every layer that holds a
map cell is in the shard that owns it, so each shard's cells are exactly the one map's cells in
its regions. The frame still counts for the rover's track (submaps, stamps) in every shard, so
submap boundaries, settling and corrections are the same everywhere. A rover not yet placed has
no map cells: every shard keeps all of its evidence, and answers only for its own regions once
a correction places it.

Questions come in phases of one request id (`wire.ShardScoreRequest`). `background`: the
shard scores the memory (the full pass, as one map's), keeps the scores of the cells it owns
for the second phase and sends their cosines, from which the query service takes the
background quantile over every shard's cells. `answer`: the shard ranks its cells with that
background (the pass's own float32 arithmetic, with the pass's rank weights), so each cell's
rank is the one map's, and sends its best-ranked cells, enough that the greedy, separated
selection over all shards' candidates is the one map's (`shared/shards.py` `merge_targets`),
and its heatmap, which the query service stitches. `directions`: the cell directions of the
merged targets in its regions, for the calibration's agreement feature.

A shard killed and restarted from its map file loses nothing the publishers still hold: its
frame and tile subscribers ask the bridge's and the encoders' caches for their history
(`node.declare_history_subscriber`), it skips what its file holds and fuses the rest in
order; what the caches no longer held is counted (`MissedFrames`).

Membership (`shards.Membership`): owners are computed over the live shards, as this process
sees their liveliness tokens. A shard that goes has its regions taken, from that moment, by
the survivors the rule gives: each fuses the points that now land in its regions and answers
for them from what it fused since (the query service flags those regions, `taken_regions`).
When the owner is back (its token held for `rejoin_hold_s`), it holds its regions again from
its own file and the publishers' histories; the taker stops fusing them and drops what it
fused there (`shard.taken_cells_dropped`): migrating it back would count twice every frame
the owner's history replay fused too. A shard always fuses its own regions.

Corrections across borders (`migration.py`): after a correction, the cells of this shard's
placed layers that now lie in another shard's region are taken out and handed over to that
shard over Zenoh (`hand_over`, `receive`), acknowledged once committed on its side; until
then the answers name those regions (`handover_regions`).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict
from concurrent.futures import Executor
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from crossmaps.services.mapper.fleet import FleetMap
from crossmaps.services.mapper.fusion import ProjectedFrame
from crossmaps.services.mapper.migration import Migrations, take_unowned
from crossmaps.services.mapper.scoring import (
    CellScores,
    candidate_count,
    contrast_stride,
    fuse_memories_many,
    heatmap,
    place_cells,
    restrict,
)
from crossmaps.shared import wire
from crossmaps.shared.config import MappingConfig
from crossmaps.shared.shards import Membership, Ownership, ShardConfig, validate_shard_id

logger = logging.getLogger(__name__)

PENDING_REQUESTS = 64
"""Questions whose scores a shard keeps between their two phases (the oldest go first)."""
PENDING_TTL_S = 30.0
"""How long a question's scores wait for its answer phase (wall time)."""


class MissedFrames:
    """Frames a restarted shard never fused, judged from the others' map updates.

    Every mapper of a split map fuses every frame and publishes a `MapUpdate` for it (with a
    cache of its last ones, `node.UPDATE_CACHE_SAMPLES`). A shard restarted from its map file
    knows, per rover, the stamp of the last frame the file holds (`holds`: what it skips when
    the publishers' histories replay it). The frames of its last commit interval and of its
    time down come back from the frame and tile publishers' caches (`MapperConfig.
    shard_history_frames`) and are fused in sensor-time order; what a cache no longer held is
    lost for good. A frame the others fused after the file's stamp is judged once this shard
    has fused a newer frame of its rover (fusion is in sensor-time order, so it can no longer
    come): missed unless this shard fused it too (`shard.frames_missed`), each frame once
    however many mappers report it. The frames fused here and those judged missed are
    remembered per rover for the last `window` of each, so that an update arriving late is
    still matched."""

    def __init__(self, restored_stamps: dict[str, float], window: int = 4096) -> None:
        if window < 1:
            raise ValueError("window >= 1")
        self.restored = dict(restored_stamps)
        self.window = window
        self._fused: dict[str, OrderedDict[float, None]] = {}
        self._judged: dict[str, OrderedDict[float, None]] = {}
        """Per rover, the stamps counted missed."""
        self._newest: dict[str, float] = {}
        self._waiting: dict[str, set[float]] = {}
        """Per rover, stamps fused elsewhere and not here, not yet judged."""
        self._missed = 0
        self._lock = threading.Lock()

    def holds(self, rover_id: str, stamp_s: float) -> bool:
        """Whether the map file already held this frame (at or before its rover's stamp)."""
        return stamp_s <= self.restored.get(rover_id, -math.inf)

    def fused(self, rover_id: str, stamp_s: float) -> None:
        """This shard fused a frame: it judges the others' older frames still waiting."""
        with self._lock:
            self._remember(self._fused, rover_id, stamp_s)
            self._newest[rover_id] = max(stamp_s, self._newest.get(rover_id, -math.inf))
            waiting = self._waiting.get(rover_id)
            if waiting:
                waiting.discard(stamp_s)
                for stamp in sorted(s for s in waiting if s < stamp_s):
                    self._count_missed(rover_id, stamp)
                    waiting.discard(stamp)

    def seen(self, update: wire.MapUpdate) -> None:
        """A map update of any mapper (this one's own included: it fused that frame)."""
        rover, stamp = update.rover_id, update.stamp_s
        if self.holds(rover, stamp):
            return
        with self._lock:
            if stamp in self._fused.get(rover, ()) or stamp in self._judged.get(rover, ()):
                return
            if stamp < self._newest.get(rover, -math.inf):
                self._count_missed(rover, stamp)  # a newer frame was fused here: never now
            else:
                self._waiting.setdefault(rover, set()).add(stamp)

    def _count_missed(self, rover_id: str, stamp_s: float) -> None:
        self._missed += 1
        self._remember(self._judged, rover_id, stamp_s)

    def _remember(self, stamps: dict[str, OrderedDict[float, None]], rover_id: str,
                  stamp_s: float) -> None:
        kept = stamps.setdefault(rover_id, OrderedDict())
        kept[stamp_s] = None
        while len(kept) > self.window:
            kept.popitem(last=False)

    def count(self) -> int:
        """Frames missed for good so far."""
        with self._lock:
            return self._missed


@dataclass
class _Pending:
    parts: list[CellScores]
    """Per memory of the pass (stm then ltm for fused), the scores of the owned cells."""
    stamp_s: float | None
    created_mono: float


class MapperShard:
    """One shard's rule for fusion (`select`) and its half of a fanned-out question."""

    def __init__(self, shard_id: str, config: ShardConfig, mapping: MappingConfig,
                 membership: Membership | None = None) -> None:
        self.shard_id = validate_shard_id(shard_id)
        if shard_id not in config.shard_ids:
            raise ValueError(f"shard {shard_id!r} is not one of {config.shard_ids}")
        self.config = config
        self.mapping = mapping
        self.membership = membership
        """The live shards as this process sees them; None: owners over the configured set."""
        self._ownerships: dict[frozenset[str], Ownership] = {}
        self._fusing = self.ownership()
        """The owners the last frame was fused under (`follow` drops what a change took)."""
        self._pending: OrderedDict[str, _Pending] = OrderedDict()
        self._lock = threading.Lock()
        self._owned_cache: tuple[NDArray[np.int64], Ownership, NDArray[np.bool_]] | None = None
        self.taken_cells_dropped = 0
        """Cells this shard fused for a gone shard and dropped once that shard was back."""
        self._home = Ownership.from_config(config, mapping.fusion.chunk_cells)
        """The owners over every configured shard: where handed-over cells go."""
        self.migrations = Migrations(self.shard_id)
        """Cells handed over across borders after corrections, both ways (`migration.py`)."""
        self.points_kept = 0
        self.points_left = 0
        self.questions = 0
        self.answers_without_background = 0
        self.background_ms = 0.0
        self.answer_ms = 0.0
        """Time spent in each phase (wall, under the map lock), for where a question's goes."""

    def ownership(self, now: float | None = None) -> Ownership:
        """The owners now: over the live shards (this one always among them), or over the
        configured ones without a membership. One `Ownership` per shard set is kept (its
        region owners are cached), so a set that comes back costs no hashing again."""
        shards = (frozenset(self.config.shard_ids) if self.membership is None
                  else self.membership.live(now))
        found = self._ownerships.get(shards)
        if found is None:
            if len(self._ownerships) >= 64:
                self._ownerships.clear()
            found = self._ownerships[shards] = Ownership.from_config(
                self.config, self.mapping.fusion.chunk_cells, live=shards)
        return found

    # -- fusion -------------------------------------------------------------------------

    def owners_changed(self) -> bool:
        """Whether the owners now are not those the last frame was fused under."""
        return self.ownership() is not self._fusing

    def follow(self, fleet: FleetMap | None) -> int:
        """Before a frame is fused (the fusion thread, under the map lock): take the owners
        of now, and where a shard came back, drop the cells this one fused for it. Returns
        the cells dropped."""
        now = self.ownership()
        before, self._fusing = self._fusing, now
        came = set(now.shards) - set(before.shards)
        if fleet is None or not came:
            return 0  # only shards gone (or none changed): this one only gained regions
        dropped = drop_unowned(fleet, now, self.shard_id)
        self.taken_cells_dropped += dropped
        if dropped:
            logger.info("shard %s: dropped %d cells of regions back with their owners (%s)",
                        self.shard_id, dropped, ",".join(sorted(came)))
        return dropped

    def select(self, map_T_odom: NDArray[np.float64] | None,
               frame: ProjectedFrame) -> ProjectedFrame:
        """The frame's points that land in this shard's regions once placed by `map_T_odom`
        (None: the rover is not placed yet, and every point is kept)."""
        if map_T_odom is None or len(frame) == 0:
            self.points_kept += len(frame)
            return frame
        cells = place_cells(frame.cells, self.mapping.fusion.resolution_m, map_T_odom)
        keep = self._fusing.mask(cells, self.shard_id)
        kept = int(keep.sum())
        self.points_kept += kept
        self.points_left += len(frame) - kept
        if kept == len(frame):
            return frame
        return frame.subset(keep)

    def hand_over(self, fleet: FleetMap | None) -> list[wire.CellMigration]:
        """After a correction (the caller holds the map lock): the cells of this shard's
        placed layers that now lie in other shards' regions, taken out and kept in the
        outbox until their owners acknowledge them; returns the migrations to send. The
        cells of a gone shard's home regions go to that shard (they wait until it is back,
        flagged), not to the shard that took its regions: a taker drops what it holds there
        once the owner is back. A taker keeps the moved cells that land in regions it took,
        and drops them with the rest on the owner's return (`follow`)."""
        if fleet is None:
            return []
        return self.migrations.hand_over(fleet, self._fusing,
                                         self.mapping.fusion.resolution_m, self._home)

    def receive(self, fleet: FleetMap | None, message: wire.CellMigration
                ) -> wire.MigrationAck:
        """Cells handed over to this shard (the caller holds the map lock; acknowledge once
        the next commit is durable)."""
        return self.migrations.receive(fleet, message)

    # -- questions ----------------------------------------------------------------------

    def owned(self, cells: NDArray[np.int64]) -> NDArray[np.bool_]:
        """Which of a pass's map cells this shard answers for (the last pass's mask is kept:
        an unchanged map gives its passes one cells array)."""
        ownership = self.ownership()
        cached = self._owned_cache
        if cached is not None and cached[0] is cells and cached[1] is ownership:
            return cached[2]
        mask = ownership.mask(cells, self.shard_id)
        self._owned_cache = (cells, ownership, mask)
        return mask

    def _score(self, fleet: FleetMap, request: wire.ShardScoreRequest,
               executor: Executor | None) -> list[CellScores]:
        """The pass over each memory of the request (the caller holds the map lock), kept to
        the owned cells."""
        parts = ("stm", "ltm") if request.memory == "fused" else (request.memory,)
        if request.dim != fleet.dim:
            raise wire.WireError("shape", f"query width {request.dim} != map's {fleet.dim}")
        out = []
        for part in parts:
            scores = fleet.scores_many(request.embedding_array()[None, :], part,
                                       executor=executor)[0]
            out.append(_kept(scores, self.owned(scores.cells)))
        return out

    def background(self, fleet: FleetMap | None, request: wire.ShardScoreRequest,
                   executor: Executor | None = None) -> wire.ShardBackground:
        """The first phase: score, keep the owned cells' scores, send their cosines (all of
        them, or every n-th where they are more than the contrast sample takes)."""
        began = time.perf_counter()
        try:
            return self._background(fleet, request, executor)
        finally:
            self.background_ms += (time.perf_counter() - began) * 1e3

    def _background(self, fleet: FleetMap | None, request: wire.ShardScoreRequest,
                    executor: Executor | None) -> wire.ShardBackground:
        self.questions += 1
        query = self.mapping.query
        stamp = None
        if fleet is None:
            parts: list[CellScores] = []
        else:
            parts = self._score(fleet, request, executor)
            stamp = fleet.last_update_s if math.isfinite(fleet.last_update_s) else None
        self._remember(request.request_id, _Pending(parts, stamp, time.monotonic()))
        samples = []
        for scores in parts:
            cosine = scores.cosine
            stride = contrast_stride(cosine.size, self.mapping) if cosine.size else 1
            stride = max(stride, -(-cosine.size // wire.MAX_SHARD_SAMPLE))
            samples.append(np.ascontiguousarray(cosine[::stride], "<f4"))
        if not parts:
            samples = [np.zeros(0, "<f4")] * (2 if request.memory == "fused" else 1)
        return wire.ShardBackground(
            shard_id=self.shard_id, request_id=request.request_id,
            cells=tuple(len(s) for s in parts) if parts else tuple(0 for _ in samples),
            sample_counts=tuple(int(s.size) for s in samples),
            cosines=b"".join(s.tobytes() for s in samples),
            quantile=query.target_contrast_quantile, contrast_cells=query.target_contrast_cells,
            extent_m=_extent_m(parts), map_stamp_s=stamp)

    def answer(self, fleet: FleetMap | None, request: wire.ShardScoreRequest,
               executor: Executor | None = None) -> wire.ShardCandidates:
        """The second phase: rank the owned cells with the given backgrounds, send the best
        and, when asked, the heatmap. A question whose first phase this shard never saw
        (it started since, or dropped it) is scored now."""
        began = time.perf_counter()
        try:
            regions = self.migrations.handover_regions()[:wire.MAX_HANDOVER_REGIONS]
            return replace(self._answer(fleet, request, executor),
                           region_cells=self._fusing.region_cells,
                           handover_regions=np.asarray(regions, "<i8").reshape(-1, 2)
                           .tobytes())
        finally:
            self.answer_ms += (time.perf_counter() - began) * 1e3

    def _answer(self, fleet: FleetMap | None, request: wire.ShardScoreRequest,
                executor: Executor | None) -> wire.ShardCandidates:
        pending = self._take(request.request_id)
        if pending is None:
            self.answers_without_background += 1
            parts = self._score(fleet, request, executor) if fleet is not None else []
            stamp = (fleet.last_update_s if fleet is not None
                     and math.isfinite(fleet.last_update_s) else None)
        else:
            parts, stamp = pending.parts, pending.stamp_s
        res = self.mapping.fusion.resolution_m
        separation = self.mapping.query.target_separation_m
        if not parts:
            return _candidates(self.shard_id, request.request_id, None, 0, None, res,
                               separation, stamp)
        ranked = [rerank(s, b) for s, b in zip(parts, request.backgrounds, strict=True)]
        scores = ranked[0] if len(ranked) == 1 else fuse_memories_many(
            [ranked[0]], [ranked[1]])[0]
        if request.region_m is not None:
            scores = restrict(scores, request.region_m)
        best = best_candidates(scores, candidate_count(request.top_k))
        raster = None
        if request.include_heatmap and len(scores):
            drawn = heatmap(scores)
            raster = wire.Heatmap.build(drawn.origin_m, drawn.resolution_m, drawn.values)
        return _candidates(self.shard_id, request.request_id, (scores, best), len(scores),
                           raster, res, separation, stamp)

    def directions(self, fleet: FleetMap | None, request: wire.ShardScoreRequest
                   ) -> wire.ShardDirections:
        """The third phase: the cell directions of the merged targets' cells in this shard's
        regions (`FleetMap.directions`, as one mapper gives its targets'), for the query
        service's agreement feature. The caller holds the map lock."""
        cells = request.target_cells_array()
        if fleet is not None and request.dim != fleet.dim:
            raise wire.WireError("shape", f"query width {request.dim} != map's {fleet.dim}")
        mine = cells[self.ownership().mask(cells, self.shard_id)] if len(cells) else cells
        if fleet is None or not len(mine):
            return wire.ShardDirections(shard_id=self.shard_id, request_id=request.request_id,
                                        cells=b"", directions=None)
        vectors = fleet.directions(mine, request.memory, request.embedding_array())
        return wire.ShardDirections(
            shard_id=self.shard_id, request_id=request.request_id,
            cells=np.ascontiguousarray(mine, "<i8").tobytes(),
            directions=wire.TargetDirections.build(vectors))

    def _remember(self, request_id: str, pending: _Pending) -> None:
        with self._lock:
            self._pending[request_id] = pending
            self._pending.move_to_end(request_id)
            now = time.monotonic()
            while self._pending and (
                    len(self._pending) > PENDING_REQUESTS
                    or now - next(iter(self._pending.values())).created_mono > PENDING_TTL_S):
                self._pending.popitem(last=False)

    def _take(self, request_id: str) -> _Pending | None:
        with self._lock:
            return self._pending.pop(request_id, None)

    def counters(self) -> dict[str, int]:
        return {"shard.points_kept": self.points_kept, "shard.points_left": self.points_left,
                "shard.questions": self.questions,
                "shard.answers_without_background": self.answers_without_background,
                "shard.background_ms": int(self.background_ms),
                "shard.answer_ms": int(self.answer_ms),
                "shard.taken_cells_dropped": self.taken_cells_dropped,
                **self.migrations.counters(),
                **({} if self.membership is None else self.membership.counters())}


def drop_unowned(fleet: FleetMap, ownership: Ownership, shard_id: str) -> int:
    """Remove from every placed layer the cells that, placed in the map, lie outside the
    regions `shard_id` owns (a taken region whose owner is back: migrating them back would
    count twice what the owner's history replay fuses), as `migration.take_unowned` takes
    them; returns how many."""
    return sum(int(out.cells.shape[0]) for out in take_unowned(fleet, ownership, shard_id))


def _kept(scores: CellScores, mask: NDArray[np.bool_]) -> CellScores:
    """The scores of the masked cells (rank weights included)."""
    if bool(mask.all()):
        return replace(scores, candidates=None)
    fields = ("cosine", "coherence", "confidence", "heat", "rank")
    weight = None if scores.rank_weight is None else scores.rank_weight[mask]
    return CellScores(cells=scores.cells[mask], resolution_m=scores.resolution_m,
                      rank_weight=weight, **{f: getattr(scores, f)[mask] for f in fields})


def _extent_m(parts: list[CellScores]) -> tuple[float, float, float, float] | None:
    """[x0, y0, x1, y1] in metres over the cells of every part; None without cells."""
    cells = [s.cells for s in parts if len(s)]
    if not cells:
        return None
    every = np.concatenate(cells)
    res = parts[0].resolution_m
    lo, hi = every.min(axis=0) * res, (every.max(axis=0) + 1) * res
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


def rerank(scores: CellScores, background: float) -> CellScores:
    """Scores ranked with another background: max(0, cosine - b) x rank weight, in float32 as
    the pass computes it (`scoring.score_layers_many`), so the ranks are bit for bit the one
    map's when b is."""
    if len(scores) == 0:
        return scores
    if scores.rank_weight is None:
        raise ValueError("scores without rank weights cannot be ranked again")
    rank = scores.cosine - np.float32(background)
    np.maximum(rank, 0.0, out=rank)
    rank *= scores.rank_weight
    return replace(scores, rank=rank, candidates=None)


def best_candidates(scores: CellScores, count: int) -> NDArray[np.int64]:
    """Indices of the `count` best-ranked cells with a positive rank, best first (ties by
    cell), as `scoring.top_targets` orders its candidates; cells of rank <= 0 are never
    targets and are not sent."""
    positive = np.flatnonzero(scores.rank > 0)
    if positive.size > count:
        part = np.argpartition(-scores.rank[positive], count - 1)
        threshold = scores.rank[positive[part[count - 1]]]
        positive = positive[scores.rank[positive] >= threshold]  # ties at the cut go along
    cells = scores.cells[positive]
    order = np.lexsort((cells[:, 1], cells[:, 0], -scores.rank[positive]))
    return positive[order][:count]


def _candidates(shard_id: str, request_id: str,
                chosen: tuple[CellScores, NDArray[np.int64]] | None, cells_scored: int,
                raster: wire.Heatmap | None, resolution_m: float, separation_m: float,
                stamp: float | None) -> wire.ShardCandidates:
    if chosen is None:
        cells = np.zeros((0, 2), np.int64)
        rank = heat = confidence = np.zeros(0, np.float32)
    else:
        scores, best = chosen
        cells, rank = scores.cells[best], scores.rank[best]
        heat, confidence = scores.heat[best], scores.confidence[best]
    return wire.ShardCandidates(
        shard_id=shard_id, request_id=request_id, count=int(cells.shape[0]),
        cells=np.ascontiguousarray(cells, "<i8").tobytes(),
        rank=np.ascontiguousarray(rank, "<f4").tobytes(),
        heat=np.ascontiguousarray(heat, "<f4").tobytes(),
        confidence=np.ascontiguousarray(confidence, "<f4").tobytes(),
        heatmap=raster, cells_scored=cells_scored, resolution_m=resolution_m,
        target_separation_m=separation_m, map_stamp_s=stamp)
