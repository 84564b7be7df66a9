"""The mapper service: one shared map fed by every rover, answered next to the data.

Zenoh callbacks only decode and validate (cheap, on Zenoh's threads) and hand work over; one
fusion thread owns every change to the map, so fusion is sequential and deterministic per arrival
order, and it is also the one writer of the map file. Score and statistics queries run on a small
thread pool under the same lock, so embeddings never cross the network per query.
"""

from __future__ import annotations

import functools
import logging
import math
import queue
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import zenoh
import zenoh.ext as zext

from crossmaps.services.mapper.config import MapperConfig
from crossmaps.services.mapper.fleet import FleetMap, QueryResult, project
from crossmaps.services.mapper.join import JoinBuffer
from crossmaps.services.mapper.overview import LandmarkCells, Trajectories, landmarks
from crossmaps.services.mapper.pruning import PruneStats
from crossmaps.services.mapper.scoring import Target, pass_pool, pooled_heatmap
from crossmaps.services.mapper.scoring import heatmap as rasterise
from crossmaps.services.mapper.scoring import restrict as scoring_restrict
from crossmaps.services.mapper.sharding import MapperShard, MissedFrames
from crossmaps.services.mapper.store import (
    BackgroundCommitter,
    MapStore,
    StoreError,
    read_map_meta,
    read_rover_stamps,
    snapshot_dirty,
)
from crossmaps.services.mapper.views import (
    TargetsMemo,
    View,
    ViewError,
    ViewRegistry,
    explore_cells,
    explore_quality,
    explore_targets,
    score_views,
    view_targets,
)
from crossmaps.services.mapper.work import WorkQueue
from crossmaps.shared import wire
from crossmaps.shared.calibration import load_calibration
from crossmaps.shared.geometry import cell_centre, cell_of
from crossmaps.shared.health import HealthResponder, with_prefix
from crossmaps.shared.metrics import Series, metrics_server, service_registry
from crossmaps.shared.shards import Membership, shard_of_alive_key
from crossmaps.shared.threads import one_thread_numerics
from crossmaps.shared.transport import refuse_queued

if TYPE_CHECKING:
    from prometheus_client.registry import CollectorRegistry

logger = logging.getLogger(__name__)

UPDATE_CACHE_SAMPLES = 1024
"""Map-update events the publisher keeps for subscribers that missed some (a reconnection)."""
HEARTBEAT_S = 0.5
"""Period of the advanced publishers' heartbeats, by which a subscriber detects a lost tail."""
SCORE_BATCH = 16
"""Most score requests answered by one pass over the map."""
SCORE_GATHER_S = 0.025
"""How long a batch may wait for the clients of the last one to come back (`_run_scorer`)."""
PRUNED_BATCH_MAX = 2
"""Questions for targets alone that a batch answers by the pruned pass, one after another; a
batch with more takes one full pass for all (its products are one matrix product for the
batch: at 1 M cells, one pruned pass cost 0.4 of a full pass for one question)."""
BOUND_WARM_CHUNKS = 4
"""Chunk bounds made per idle tick of the scorer (0.1 s): about 40 ms of the map lock."""
SCORE_SWITCH_INTERVAL_S = 0.001
"""A pass is hundreds of short numpy and torch calls, each taking the GIL back; while the
fusion thread runs Python code each take may wait out the interpreter's switch interval
(5 ms by default). At 1 ms the 99th percentile of answers under a streaming fleet fell by
about a fifth (`crossmaps bench query-http`)."""
LIVE_CLOCK_S = 3600.0
"""A frame stamped within this of our wall clock comes from a live sensor clock: its update
reports a latency. Replays (sensor time from a recording or a simulator) report none."""


@dataclass(frozen=True)
class _Correction:
    message: wire.MapCorrection | wire.TrajectoryCorrection


EARLY_CORRECTIONS = 1024
"""Corrections kept, in order, for rovers of a map that does not exist yet (no frame, no file)."""
CORRECTION_HISTORY = 64
"""Corrections fetched from a rover's publisher cache when it is (re)discovered: all it keeps
(the bridge's CORRECTION_CACHE_SAMPLES), so that several sent while the link was down all
arrive (the advanced subscriber delivers each sample of a publisher once)."""
TRAJECTORY_HISTORY = 16
"""The same for trajectory corrections (the bridge's TRAJECTORY_CACHE_SAMPLES)."""
VIEWS_SAVE_S = 10.0
"""Leases renewed since the last save are saved after at most this long (a view's creation
or deletion is saved at once)."""
VIEWS_IDLE_S = 0.5
"""How often the views thread looks for leases that ran out while nothing is marked."""
VIEWS_FUSION_FIRST_S = 0.15
"""While frames wait for the fusion thread, a views pass waits for them to be fused, until
the oldest change it would answer is this old (then it goes ahead): fusion keeps its pace
and a push is still due within this and a pass (`_views_deferred_s`)."""
VIEWS_LOCK_SHARE = 0.2
"""Most of the CPU that answering views may take while others wait for the map lock (see
`_run_views`)."""


class WaitedLock:
    """The map lock (re-entrant), counting the acquisitions that had to wait for another
    thread: the views thread rests after a pass only when fusion or a query wanted the map
    meanwhile (`_run_views`)."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self.waits = 0
        """Acquisitions that found the lock held by another thread."""

    def acquire(self) -> None:
        if not self._lock.acquire(blocking=False):
            self.waits += 1  # under the GIL; a lost increment only skips one rest
            self._lock.acquire()

    def release(self) -> None:
        self._lock.release()

    def __enter__(self) -> WaitedLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self._lock.release()


MIGRATION_RETRY_S = 1.0
"""How often a shard sends again the cells its receivers have not acknowledged."""
MIGRATION_TIMEOUT_S = 10.0
"""How long a shard waits for a receiver to commit and acknowledge one migration."""


def target_directions(fleet: FleetMap, targets: Sequence[Target],
                      request: wire.ScoreRequest) -> wire.TargetDirections | None:
    """The targets' cell directions (`FleetMap.directions`), for the query service's agreement
    (`shared/negatives.py`); None without targets. The caller holds the map lock."""
    if not targets:
        return None
    cells = cell_of(np.array([[t.x_m, t.y_m] for t in targets]), fleet.config.fusion.resolution_m)
    return wire.TargetDirections.build(
        fleet.directions(cells, request.memory, request.embedding_array()))


def declare_update_publisher(session: zenoh.Session, keys: wire.Keys) -> zext.AdvancedPublisher:
    """Map-update events with a cache and heartbeat miss detection: a subscriber that lost some
    across a reconnection recovers them from the cache, or its miss listener counts them."""
    return zext.declare_advanced_publisher(
        session, keys.map_update(), encoding=zenoh.Encoding(wire.encoding_of(wire.MapUpdate)),
        cache=zext.CacheConfig(UPDATE_CACHE_SAMPLES),
        sample_miss_detection=zext.MissDetectionConfig(heartbeat=HEARTBEAT_S),
        publisher_detection=True)


def declare_history_subscriber(
        session: zenoh.Session, key_expr: str, on_sample: Callable[[zenoh.Sample], None],
        on_miss: Callable[[zext.Miss], None], history: int) -> tuple[zext.AdvancedSubscriber,
                                                                     zext.SampleMissListener]:
    """Samples of `key_expr` with the last `history` of each publisher's cache when the
    publisher is discovered (before we came, or again after a reconnection), then live ones:
    each sample delivered once and, per publisher, in its order (live samples wait for the
    history before them; a gap is recovered from the cache), and what cannot be recovered
    reported to `on_miss`."""
    subscriber = zext.declare_advanced_subscriber(
        session, key_expr, on_sample,
        history=zext.HistoryConfig(detect_late_publishers=True, max_samples=history),
        recovery=zext.RecoveryConfig(heartbeat=True), subscriber_detection=True)
    return subscriber, subscriber.sample_miss_listener(on_miss)


def declare_correction_subscriber(
        session: zenoh.Session, keys: wire.Keys, on_sample: Callable[[zenoh.Sample], None],
        on_miss: Callable[[zext.Miss], None], key_expr: str | None = None,
        history: int = CORRECTION_HISTORY) -> tuple[zext.AdvancedSubscriber,
                                                    zext.SampleMissListener]:
    """Every rover's map <- odom corrections (or, with `key_expr`, its trajectory
    corrections), with the history of its publisher's cache (`declare_history_subscriber`).
    Pairs with the bridge's correction publishers. A correction applied twice, or late,
    changes nothing: the newest information wins."""
    return declare_history_subscriber(session, key_expr or keys.correction(wire.ANY),
                                      on_sample, on_miss, history)


class MapperNode:
    """Subscribes to frames, tiles and corrections; fuses; publishes updates; answers queries."""

    def __init__(self, session: zenoh.Session, config: MapperConfig) -> None:
        self.session = session
        self.config = config
        self.keys = wire.Keys(config.key_prefix)
        self.drops = wire.DropCounter()
        self.missed = wire.DropCounter()
        """Events lost beyond recovery, by kind, as the advanced subscribers' miss listeners
        report them."""
        self.join: JoinBuffer[wire.Frame, wire.TileEmbeddings] = JoinBuffer(
            config.join_max_entries, config.join_timeout_s)
        self.fleet: FleetMap | None = None
        self._idle_ticks_to_skip = 0
        """Idle ticks of the scorer that look for no chunk bounds to make (`_warm_bounds`)."""
        self.model_id: str | None = None
        self.writer: BackgroundCommitter | None = None
        self.lock = WaitedLock()
        # A shard's queue has room for the histories it replays (`shard_replay_frames`).
        self._work: WorkQueue[object] = WorkQueue(
            config.queue_max_frames + (config.shard_replay_frames if config.shard_id else 0),
            lambda item: not isinstance(item, _Correction))
        self._stop = threading.Event()
        self._pool = ThreadPoolExecutor(config.query_threads, thread_name_prefix="mapper-query")
        self._declared: list = []
        self._thread = threading.Thread(target=self._run, name="mapper-fusion", daemon=True)
        self._score_queue: queue.Queue[zenoh.Query] = queue.Queue()
        self._last_memory = "ltm"
        """The memory the last score batch asked about: the next one is prepared for it."""
        self._scorer = threading.Thread(target=self._run_scorer, name="mapper-score",
                                        daemon=True)
        self._last_commit = time.monotonic()
        self.frames_fused = 0
        self.corrections_applied = 0
        self.restored_stamps: dict[str, float] = {}
        """Per rover, the sensor stamp of the last frame restored from the map file."""
        self._early: list[wire.MapCorrection | wire.TrajectoryCorrection] = []
        """Corrections that arrived before the map existed, in order."""
        self.trajectories = Trajectories()
        """Each rover's camera track in its odom frame (what `crossmaps/map/poses` serves)."""
        self.views = ViewRegistry(config.views)
        """The standing questions (`views.py`); under `_views_lock`, never held while taking
        the map lock (the map lock may be held while taking it)."""
        self._views_lock = threading.Lock()
        self._views_wake = threading.Event()
        self._views_unsaved = False
        self._views_saved_mono = time.monotonic()
        self._view_publishers: dict[str, zext.AdvancedPublisher] = {}
        self.views_answered = 0
        self.views_published = 0
        self.views_passes = 0
        self.views_pass_held_ms = 0.0
        """Wall time the views passes held the map lock (their scoring)."""
        self.views_pass_cpu_ms = 0.0
        """CPU time (the views thread's) of the same: what the rest is owed for."""
        self._views_rest_until = -math.inf
        """Monotonic time before which no views pass starts (but a new view's first answer):
        the rest owed after a pass that others waited for (`_run_views`)."""
        self._viewer = threading.Thread(target=self._run_views, name="mapper-views",
                                        daemon=True)
        self._migrate_wake = threading.Event()
        self._migrator = threading.Thread(target=self._run_migrations, name="mapper-migrate",
                                          daemon=True)
        """A shard's sender of cells handed over across borders (`migration.py`)."""
        self.membership = (Membership(config.shards.shard_ids, config.shards.rejoin_hold_s,
                                      own=config.shard_id)
                           if config.shard_id is not None and config.shards.sharded
                           and config.shards.live_owners else None)
        """The live shards, from their liveliness tokens (`shards.Membership`); None: owners
        over the configured shards."""
        self.shard = (None if config.shard_id is None
                      else MapperShard(config.shard_id, config.shards, config.mapping,
                                       self.membership))
        """This mapper's part of a map split across shards (`sharding.py`); None: all of it."""
        self.frames_held = 0
        """Frames (of a replayed history) a restarted shard skipped: its map file held them."""
        self._restore_in_start = self.shard is not None and bool(config.store_path)
        """A shard restores its map file in `start`, once it subscribes to frames and tiles:
        what comes while a big file is read waits in the queue, so the publishers' histories
        need to cover only the shard's time down and its process's start, not its restore."""
        if config.store_path and not self._restore_in_start:
            self._open_existing_store()
        self.missed_frames: MissedFrames | None = None
        """A restarted shard's account of what its file holds and what it never fused
        (`sharding.MissedFrames`), known before the first sample of a history can come."""
        stamps = (read_rover_stamps(Path(config.store_path))
                  if self._restore_in_start and config.shards.sharded else {})
        if stamps:
            self.missed_frames = MissedFrames(stamps)
        self._load_views()

    # -- lifecycle ------------------------------------------------------------------------

    def _open_existing_store(self) -> None:
        """Restore the map from its file when one exists (its model fixes the map's)."""
        meta = read_map_meta(Path(self.config.store_path))
        if meta is not None:
            self._create_map(meta["model_id"], int(meta["dim"]))

    def _create_map(self, model_id: str, dim: int) -> None:
        # A rover is placed by configuration or by its corrections, never assumed at the
        # map's origin: until then its evidence is kept and answers no query.
        fleet = FleetMap(self.config.mapping, dim, default_map_T_odom=None)
        for rover_id, pose in self.config.map_T_odom.items():
            fleet.correct(rover_id, np.asarray(pose, float).reshape(4, 4))
        if self.config.store_path:
            store = MapStore(self.config.store_path, self.config.mapping, dim, model_id)
            chunks = store.load_into(fleet)
            for rover_id, points in store.load_tracks(self.trajectories.max_points).items():
                self.trajectories.restore(rover_id, points)
            if self.shard is not None:
                outbox, applied = store.load_migrations()
                self.shard.migrations.restore(outbox, applied, self.shard.ownership(),
                                              self.config.mapping.fusion.resolution_m)
                self._migrate_wake.set()  # a restarted sender sends its outbox again
            self.writer = BackgroundCommitter(store)
            self.restored_stamps = {r.rover_id: r.last_stamp_s for r in fleet.rovers.values()
                                    if math.isfinite(r.last_stamp_s)}
            logger.info("restored %d chunks (%s) from %s", chunks, fleet.cell_counts(),
                        self.config.store_path)
        self.fleet, self.model_id = fleet, model_id
        early, self._early = self._early, []
        for correction in early:
            self._apply_correction(correction)

    def start(self) -> MapperNode:
        keys, s = self.keys, self.session
        # Subscribed first: a shard restores its file next (`_restore_in_start`), while what
        # comes waits in the queue; it answers and says it is alive only once restored.
        corrections, corrections_missed = declare_correction_subscriber(
            s, keys, self._on_correction, lambda miss: self.missed.add("correction", miss.nb))
        trajectories, trajectories_missed = declare_correction_subscriber(
            s, keys, self._on_trajectory, lambda miss: self.missed.add("trajectory", miss.nb),
            key_expr=keys.trajectory(wire.ANY), history=TRAJECTORY_HISTORY)
        if self.shard is None:
            self._declared += [s.declare_subscriber(keys.frame(wire.ANY), self._on_frame),
                               s.declare_subscriber(keys.tiles(wire.ANY), self._on_tiles)]
        else:
            # A shard asks the publishers' caches for what it missed (its last commit
            # interval and its time down, if it restarted): in order, each frame once.
            for key, handle, kind in ((keys.frame(wire.ANY), self._on_frame, "frame"),
                                      (keys.tiles(wire.ANY), self._on_tiles, "tiles")):
                subscriber, listener = declare_history_subscriber(
                    s, key, handle, functools.partial(self._on_miss, kind),
                    self.config.shard_history_frames)
                self._declared += [listener, subscriber]
        self._declared += [corrections_missed, corrections, trajectories_missed, trajectories]
        if self._restore_in_start:
            try:
                with self.lock:
                    self._open_existing_store()
            except BaseException:
                for entity in self._declared:
                    entity.undeclare()
                self._declared.clear()
                raise
        self._declared += [
            s.declare_queryable(keys.map_stats(), self._on_stats_query),
            s.declare_queryable(keys.map_poses(), self._on_poses_query),
            s.declare_queryable(keys.map_landmarks(), self._on_landmarks_query),
            s.declare_queryable(keys.map_confidence(), self._on_confidence_query),
            s.declare_queryable(keys.map_views(), self._on_views_query),
        ]
        if self.shard is None or not self.config.shards.sharded:
            # One shard's answer is not the map's: a split map answers through its shards'.
            self._declared.append(s.declare_queryable(keys.map_score(), self._on_score_query))
        if self.shard is not None:
            self._declared += [
                s.declare_queryable(keys.shard_score(self.shard.shard_id), self._on_shard_query),
                s.declare_queryable(keys.shard_migrate(self.shard.shard_id),
                                    self._on_migration),
                s.liveliness().declare_token(keys.shard_alive(self.shard.shard_id))]
            if self.membership is not None:
                # The others' tokens (those up now first, as history): who owns what.
                self._declared.append(s.liveliness().declare_subscriber(
                    keys.shard_alive(wire.ANY), self._on_shard_token, history=True))
            if self.missed_frames is not None:
                # Restarted: the others' updates (their caches, then live) say what we missed.
                self._declared.append(zext.declare_advanced_subscriber(
                    s, keys.map_update(), self._on_update_elsewhere,
                    history=zext.HistoryConfig(detect_late_publishers=True,
                                               max_samples=UPDATE_CACHE_SAMPLES)))
        self._updates = declare_update_publisher(s, keys)
        self._token = s.liveliness().declare_token(keys.mapper_alive())
        self._health = HealthResponder(
            s, keys, "mapper", "mapper" if self.shard is None else self.shard.shard_id,
            self.counters)
        with self._views_lock:
            for view_id in self.views.views:
                self._declare_view_publisher(view_id)
        self._thread.start()
        self._scorer.start()
        self._viewer.start()
        if self.shard is not None and self.config.shards.sharded:
            self._migrator.start()
        logger.info("mapper ready (store: %s)", self.config.store_path or "memory only")
        return self

    def counters(self) -> dict[str, int]:
        """Work done and drops by reason (join orphans, late and duplicate parts included)."""
        with self.lock:
            cells = self.fleet.cell_counts() if self.fleet is not None else {"stm": 0, "ltm": 0}
        writer = {} if self.writer is None else {
            "commits": self.writer.commits, "commit_errors": self.writer.errors,
            "commit_ms_total": int(self.writer.commit_ms_total)}
        restored = {f"restored_stamp_ms.{rover}": int(stamp * 1e3)
                    for rover, stamp in self.restored_stamps.items()}
        with self.lock:
            submaps: dict[str, int] = {}
            rover_frames: dict[str, int] = {}
            for rover in (self.fleet.rovers.values() if self.fleet is not None else ()):
                rover_frames[rover.rover_id] = rover.frames_fused
                for name, count in rover.track.counts.items():
                    submaps[name] = submaps.get(name, 0) + count
        with self._views_lock:
            views = len(self.views.views)
        return {"frames_fused": self.frames_fused, "corrections": self.corrections_applied,
                "views": views, "views_answered": self.views_answered,
                "views_published": self.views_published, "views_passes": self.views_passes,
                "views_pass_held_ms": int(self.views_pass_held_ms),
                "views_pass_cpu_ms": int(self.views_pass_cpu_ms),
                **writer, **restored, **with_prefix("submaps", submaps),
                **with_prefix("rover_frames", rover_frames),
                "queue": self._work.qsize(), "join_pending": self.join.pending(),
                "cells_stm": cells["stm"], "cells_ltm": cells["ltm"],
                **with_prefix("join", self.join.snapshot()),
                **with_prefix("drop", self.drops.snapshot()),
                **with_prefix("missed", self.missed.snapshot()),
                **(self.shard.counters() if self.shard is not None else {}),
                **({} if self.missed_frames is None
                   else {"shard.frames_missed": self.missed_frames.count(),
                         "shard.frames_held": self.frames_held})}

    def metrics_registry(self) -> CollectorRegistry:
        """The mapper's Prometheus metrics: its health counters (`METRICS`), the process's."""
        return service_registry("mapper", "mapper" if self.shard is None else self.shard.shard_id,
                                self.counters, METRICS)

    def close(self) -> None:
        self._stop.set()
        self._views_wake.set()
        self._migrate_wake.set()
        for thread in (self._thread, self._scorer, self._viewer, self._migrator):
            if thread.is_alive():
                thread.join(timeout=10)
        for entity in self._declared:
            entity.undeclare()
        self._declared.clear()
        with self._views_lock:
            for publisher in self._view_publishers.values():
                publisher.undeclare()
            self._view_publishers.clear()
            self._save_views()
        refuse_queued(self._score_queue, "the mapper is closing")
        if hasattr(self, "_health"):
            self._health.close()
            self._token.undeclare()
        self._pool.shutdown(wait=True)
        with self.lock:
            if self.writer is not None:
                self.writer.flush()
                self._commit()
                self.writer.close()
                self.writer = None

    def __enter__(self) -> MapperNode:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- Zenoh callbacks (Zenoh's threads: decode, validate, hand over) ------------------

    def _decode(self, sample: zenoh.Sample, kind: type[wire.M]) -> wire.M | None:
        try:
            message = wire.decode(sample.payload.to_bytes(), kind)
            if self.keys.rover_id_from_key(str(sample.key_expr)) != message.rover_id:
                raise wire.WireError("rover_id", "payload rover_id differs from its key")
            return message
        except wire.WireError as exc:
            self.drops.record(exc)
            logger.debug("dropped %s on %s: %s", kind.TYPE, sample.key_expr, exc)
            return None

    def _on_shard_token(self, sample: zenoh.Sample) -> None:
        """A shard's liveliness token came or went (`shards.Membership` keeps the rule)."""
        shard = shard_of_alive_key(str(sample.key_expr))
        if self.membership is None or shard is None:
            return
        if sample.kind == zenoh.SampleKind.DELETE:
            self.membership.gone(shard)
            logger.warning("shard %s gone: its regions are taken by the live shards", shard)
        else:
            self.membership.present(shard)

    def _on_miss(self, kind: str, miss: zext.Miss) -> None:
        self.missed.add(kind, miss.nb)

    def _held(self, part: wire.Frame | wire.TileEmbeddings) -> bool:
        """Whether a restarted shard's map file already holds this frame (a history replays
        what the file holds too: it is skipped, never fused twice)."""
        return self.missed_frames is not None and self.missed_frames.holds(part.rover_id,
                                                                           part.stamp_s)

    def _on_frame(self, sample: zenoh.Sample) -> None:
        frame = self._decode(sample, wire.Frame)
        if frame is not None and self._held(frame):
            self.frames_held += 1
        elif frame is not None:
            key = (frame.rover_id, frame.stream_id, frame.seq)
            self._join(self.join.add_frame(key, frame, time.monotonic()))

    def _on_tiles(self, sample: zenoh.Sample) -> None:
        tiles = self._decode(sample, wire.TileEmbeddings)
        if tiles is not None and not self._held(tiles):
            key = (tiles.rover_id, tiles.stream_id, tiles.seq)
            self._join(self.join.add_tiles(key, tiles, time.monotonic()))

    def _on_correction(self, sample: zenoh.Sample) -> None:
        correction = self._decode(sample, wire.MapCorrection)
        if correction is not None:
            self._enqueue(_Correction(correction))

    def _on_trajectory(self, sample: zenoh.Sample) -> None:
        correction = self._decode(sample, wire.TrajectoryCorrection)
        if correction is not None:
            self._enqueue(_Correction(correction))

    def _join(self, pair: tuple[wire.Frame, wire.TileEmbeddings] | None) -> None:
        if pair is not None:
            self._enqueue(pair)

    def _enqueue(self, item: object) -> None:
        if self._work.put(item) is not None:
            self.drops.add("queue_full")

    # -- fusion thread --------------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.is_set():
            item = self._work.get(timeout_s=0.05)
            try:
                if isinstance(item, _Correction):
                    self._apply_correction(item.message)
                elif item is not None:
                    self._fuse(*item)
            except Exception:  # a bad frame must never stop the mapper
                logger.exception("fusion failed")
                self.drops.add("fusion_error")
            if item is not None and self._work.qsize() == 0:
                self._views_wake.set()  # a views pass waiting for fusion may go
            self.join.expire(time.monotonic())
            if self.shard is not None and self.shard.owners_changed():
                with self.lock:  # a taken region given back is dropped even with no frame
                    self.shard.follow(self.fleet)
            if time.monotonic() - self._last_commit >= self.config.commit_interval_s:
                with self.lock:
                    self._commit()

    def _fuse(self, frame: wire.Frame, tiles: wire.TileEmbeddings) -> None:
        try:
            projected = project(self.config.mapping, frame.stamp_s, frame.decode_depth_m(),
                                frame.intrinsics, frame.odom_T_camera_matrix(),
                                tiles.embeddings_array(), tiles.layout)
        except wire.WireError as exc:
            self.drops.record(exc)
            return
        except ValueError as exc:
            logger.warning("frame %s/%d refused: %s", frame.rover_id, frame.seq, exc)
            self.drops.add("frame_invalid")
            return
        with self.lock:
            if self.fleet is None:
                try:
                    self._create_map(tiles.model_id, tiles.dim)
                except StoreError as exc:
                    logger.error("%s", exc)
                    self.drops.add("store_mismatch")
                    return
            if tiles.model_id != self.model_id or tiles.dim != self.fleet.dim:
                self.drops.add("model_mismatch")
                return
            if self.shard is not None:
                self.shard.follow(self.fleet)
            try:
                self.fleet.integrate_projected(
                    frame.rover_id, projected, frame.odom_T_camera_matrix(),
                    None if self.shard is None else self.shard.select)
            except ValueError as exc:
                logger.warning("frame %s/%d refused: %s", frame.rover_id, frame.seq, exc)
                self.drops.add("frame_invalid")
                return
            self.frames_fused += 1
            if self.missed_frames is not None:
                self.missed_frames.fused(frame.rover_id, frame.stamp_s)
            self.trajectories.record(frame.rover_id, frame.stamp_s, frame.odom_T_camera_matrix())
            counts = self.fleet.cell_counts()
            changed = self._changed_box(frame.rover_id, projected.cells)
        now = time.time()
        if changed is not None:
            self._mark_views(changed, now)
        update = wire.MapUpdate(
            rover_id=frame.rover_id, seq=frame.seq, stamp_s=frame.stamp_s, cells_updated=0,
            cells_stm=counts["stm"], cells_ltm=counts["ltm"], fused_wall_s=now,
            latency_ms=(now - frame.stamp_s) * 1e3 if abs(now - frame.stamp_s) < LIVE_CLOCK_S
            else None)
        self._updates.put(wire.encode(update))

    def _apply_correction(self, correction: wire.MapCorrection | wire.TrajectoryCorrection
                          ) -> None:
        """A correction at its time (see `submaps.Track`): a map <- odom from
        `applies_from_s` on, or a trajectory that re-anchors the submaps it spans."""
        with self.lock:
            if self.fleet is None:
                if len(self._early) >= EARLY_CORRECTIONS:
                    self._early.pop(0)
                    self.drops.add("early_correction_overflow")
                self._early.append(correction)
                return
            try:
                if isinstance(correction, wire.TrajectoryCorrection):
                    moved = self.fleet.correct_trajectory(
                        correction.rover_id, correction.stamps_array(),
                        list(correction.poses_array()), correction.stamp_s)
                    logger.info("trajectory of %s: %d submaps re-anchored",
                                correction.rover_id, moved)
                else:
                    self.fleet.correct(correction.rover_id, correction.map_T_odom_matrix(),
                                       correction.applies_from_s, correction.stamp_s)
                    logger.info("map<-odom of %s corrected from %s", correction.rover_id,
                                correction.applies_from_s)
            except ValueError as exc:
                logger.warning("correction of %s refused: %s", correction.rover_id, exc)
                self.drops.add("correction_invalid")
                return
            self.corrections_applied += 1
            handed = self.shard.hand_over(self.fleet) if self.shard is not None else []
        if handed:
            # Sent once the outbox (and the cells gone from the chunks) is durable here: a
            # sender that died after sending would otherwise restore the cells it sent.
            if not self._commit_now():
                logger.error("shard %s: the hand-over's commit failed; sent once committed",
                             self.shard.shard_id)
            self._migrate_wake.set()
        self._mark_views(None, time.time())  # a correction may move anything

    def _commit(self) -> None:
        """Snapshot what changed and hand it to the writer (if it is idle; else next time)."""
        if self.writer is None or self.fleet is None or not self.writer.idle():
            return
        migrations = None if self.shard is None else self.shard.migrations.take_unsaved()
        self.writer.submit(
            *snapshot_dirty(self.fleet), self.trajectories.take_unsaved(), migrations,
            None if not migrations else functools.partial(self.shard.migrations.committed,
                                                          migrations))
        self._last_commit = time.monotonic()

    def _commit_now(self) -> bool:
        """Commit what changed and wait until it is durable (the hand-over's steps); True
        without a map file (nothing to wait for: the outbox may be sent at once)."""
        writer = self.writer
        if writer is None:
            if self.shard is not None:
                self.shard.migrations.committed(self.shard.migrations.take_unsaved(), True)
            return True
        with self.lock:  # no other commit can come between: this one holds what is unsaved
            if not writer.flush():
                return False
            errors = writer.errors
            self._commit()
        return writer.flush() and writer.errors == errors

    # -- cells across borders (`migration.py`) --------------------------------------------

    def _on_migration(self, query: zenoh.Query) -> None:
        self._pool.submit(self._receive, query)

    def _receive(self, query: zenoh.Query) -> None:
        """Cells handed over to this shard: applied under the map lock, committed, then
        acknowledged (a duplicate is acknowledged at once: it was committed before)."""
        assert self.shard is not None
        try:
            message = wire.decode(query.payload.to_bytes() if query.payload else b"",
                                  wire.CellMigration)
        except wire.WireError as exc:
            self.drops.record(exc)
            query.reply_err(f"{exc.reason}: {exc}"[:300])
            return
        with self.lock:
            ack = self.shard.receive(self.fleet, message)
        if ack.status == "applied" and not self._commit_now():
            query.reply_err("commit failed")
            return
        query.reply(query.key_expr, wire.encode(ack),
                    encoding=zenoh.Encoding(wire.encoding_of(wire.MigrationAck)))

    def _run_migrations(self) -> None:
        """Send the outbox to each receiver (a Zenoh get to its queryable) until it is
        acknowledged: at once after a hand-over, again every `MIGRATION_RETRY_S`."""
        assert self.shard is not None
        while not self._stop.is_set():
            self._migrate_wake.wait(MIGRATION_RETRY_S)
            self._migrate_wake.clear()
            for migration_id, receiver, payload in self.shard.migrations.sendable():
                if self._stop.is_set():
                    return
                try:
                    replies = self.session.get(
                        self.keys.shard_migrate(receiver), payload=payload,
                        encoding=zenoh.Encoding(wire.encoding_of(wire.CellMigration)),
                        timeout=MIGRATION_TIMEOUT_S)
                    for reply in replies:
                        if reply.ok is None:
                            logger.warning("migration %s refused by %s: %s", migration_id,
                                           receiver, reply.err.payload.to_string()[:200])
                            continue
                        ack = wire.decode(reply.ok.payload.to_bytes(), wire.MigrationAck)
                        if ack.migration_id == migration_id:
                            self.shard.migrations.acknowledged(ack)
                except (zenoh.ZError, wire.WireError) as exc:
                    logger.warning("migration %s to %s: %s", migration_id, receiver, exc)

    # -- views ----------------------------------------------------------------------------

    def _changed_box(self, rover_id: str, cells: np.ndarray) -> tuple[float, ...] | None:
        """The map-frame box (metres) over the cells a frame of a placed rover touched; None
        when nothing of it answers a query (an unplaced rover). The caller holds the lock."""
        rover = self.fleet.rovers.get(rover_id) if self.fleet is not None else None
        if rover is None or rover.map_T_odom is None or len(cells) == 0:
            return None
        res = self.config.mapping.fusion.resolution_m
        lo, hi = cells.min(axis=0) * res, (cells.max(axis=0) + 1) * res
        corners = np.array([[lo[0], lo[1]], [lo[0], hi[1]], [hi[0], lo[1]], [hi[0], hi[1]]])
        pose = rover.map_T_odom
        placed = corners @ pose[:2, :2].T + pose[:2, 3]
        a, b = placed.min(axis=0), placed.max(axis=0)
        return (float(a[0]), float(a[1]), float(b[0]), float(b[1]))

    def _mark_views(self, changed_m: tuple[float, ...] | None, now_wall_s: float) -> None:
        with self._views_lock:
            marked = self.views.mark_changed(changed_m, now_wall_s)
        if marked:
            self._views_wake.set()

    def _load_views(self) -> None:
        path = self.config.views_file()
        if path is None or not path.exists():
            return
        try:
            count = self.views.load(path, time.time())
        except ViewError as exc:
            # The map is what matters: its views are refused, the file left for a person.
            logger.error("%s; starting without views", exc)
            self.drops.add("views_file")
            return
        logger.info("restored %d views from %s", count, path)

    def _save_views(self) -> None:
        """Save the views (the caller holds `_views_lock`)."""
        path = self.config.views_file()
        self._views_unsaved = False
        self._views_saved_mono = time.monotonic()
        if path is None:
            return
        try:
            self.views.save(path)
        except OSError as exc:
            logger.error("cannot save the views to %s: %s", path, exc)
            self.drops.add("views_save")

    def _declare_view_publisher(self, view_id: str) -> None:
        """A view's answers, cached (the last one) for late subscribers (the caller holds
        `_views_lock`)."""
        if view_id in self._view_publishers:
            return
        self._view_publishers[view_id] = zext.declare_advanced_publisher(
            self.session, self.keys.view_answer(view_id),
            encoding=zenoh.Encoding(wire.encoding_of(wire.ViewAnswer)),
            cache=zext.CacheConfig(1), sample_miss_detection=zext.MissDetectionConfig(),
            publisher_detection=True)  # sequence numbers: no timestamping needed

    def _forget_views(self, view_ids: list[str]) -> None:
        """Undeclare the publishers of views that are gone (the caller holds `_views_lock`)."""
        for view_id in view_ids:
            publisher = self._view_publishers.pop(view_id, None)
            if publisher is not None:
                publisher.undeclare()

    def _on_views_query(self, query: zenoh.Query) -> None:
        self._pool.submit(self._answer, query, wire.ViewRequest, self.handle_views)

    def handle_views(self, request: wire.ViewRequest) -> wire.ViewReply:
        """Create, get, list or delete views (`wire.ViewRequest`); a refused one raises a
        WireError with its reason."""
        now = time.time()
        dim = self.fleet.dim if self.fleet is not None else None
        with self._views_lock:
            if request.op == "create":
                assert request.spec is not None
                if request.spec.texts and request.dim == 0:
                    raise wire.WireError("fields", "a view of texts needs their embeddings")
                try:
                    view = self.views.create(request.spec, request.embeddings_array(), dim, now,
                                             request.view_id)
                except ViewError as exc:
                    raise wire.WireError(exc.reason, str(exc)) from None
                self._declare_view_publisher(view.view_id)
                self._save_views()
                infos = [view.info(now)]
            elif request.op == "get":
                view = self.views.get(request.view_id, now)
                infos = [] if view is None else [view.info(now)]
                self._views_unsaved |= view is not None
            elif request.op == "list":
                renewed = [self.views.get(v, now) for v in list(self.views.views)]
                infos = [view.info(now) for view in renewed if view is not None]
                self._views_unsaved |= bool(infos)
            else:
                view = self.views.delete(request.view_id)
                infos = [] if view is None else [view.info(now)]
                if view is not None:
                    self._forget_views([view.view_id])
                    self._save_views()
        if request.op == "create":
            self._views_wake.set()
        return wire.ViewReply(views=tuple(infos))

    def _run_views(self) -> None:
        """Answer the marked views when due, all of them in one pass per memory, and publish
        the answers that changed; expire leases; save renewed leases now and then.

        A new view (never answered) gets its first answer at once, from the current map, in
        a pass of its own ahead of the others. The passes take at most VIEWS_LOCK_SHARE of
        the CPU while fusion or queries want the map lock: after a pass that took t of CPU
        under the lock while another thread waited for it, the next waits at least
        t (1 / share - 1), so that they get the rest however many views there are (the
        views' intervals then stretch); a pass nobody waited for owes nothing. CPU time, not
        the lock's wall time: on a loaded machine a pass's wall time is mostly waiting for a
        core, which the waiting thread would have waited for as well (a bench views trace on
        this 2-core VM: 0.2-0.8 s held for 0.03-0.05 s of CPU), and a rest of 4x that wall
        time held pushes back by seconds. Fusion first: while frames wait to be fused, a
        pass waits for them, up to VIEWS_FUSION_FIRST_S after the change it owes."""
        while not self._stop.is_set():
            with self._views_lock:
                now = time.monotonic()
                fresh = bool(self.views.fresh())
                wait_s = self.views.next_due_s(now)
                if wait_s is not None:
                    wait_s = max(wait_s, self._views_rest_until - now,
                                 self._views_deferred_s())
            if not fresh and (wait_s is None or wait_s > 0):
                self._views_wake.wait(VIEWS_IDLE_S if wait_s is None
                                      else min(wait_s, VIEWS_IDLE_S))
                self._views_wake.clear()
            if self._stop.is_set():
                return
            try:
                self._answer_due_views()
            except Exception:  # a view must never stop the mapper
                logger.exception("answering views failed")
                self.drops.add("views_error")
                self._stop.wait(VIEWS_IDLE_S)  # not a busy loop over a view that fails

    def _answer_due_views(self) -> None:
        """Expire leases, save renewed ones now and then, and answer the new views, or else
        (unless resting) the due ones."""
        now_wall = time.time()
        with self._views_lock:
            gone = self.views.expire(now_wall)
            if gone:
                logger.info("%d views expired", len(gone))
                self._forget_views(gone)
            if gone or (self._views_unsaved
                        and time.monotonic() - self._views_saved_mono >= VIEWS_SAVE_S):
                self._save_views()
            now = time.monotonic()
            fresh = self.views.fresh()
            due = fresh or (self.views.due(now) if now >= self._views_rest_until
                            and self._views_deferred_s() == 0.0 else [])
        if due:
            self._answer_views(due, rest=not fresh)

    def _views_deferred_s(self) -> float:
        """How long a views pass should still wait for the frames queued for fusion
        (`ViewRegistry.fusion_first_s`); the fusion thread wakes the views thread when its
        queue runs dry (the caller holds `_views_lock`)."""
        return self.views.fusion_first_s(self._work.qsize(), time.time(), VIEWS_FUSION_FIRST_S)

    def _answer_views(self, due: list[View], rest: bool) -> None:
        """Answer `due` in one pass per memory and publish the answers that changed; with
        `rest`, owe the rest of the map lock's share when others waited for it meanwhile."""
        with self._views_lock:
            self.views.begin(due)  # a change from now on is owed another answer
        with self.lock:  # the passes only: targets need only their scores
            began, began_cpu = time.monotonic(), time.thread_time()  # not the wait for it
            waits = self.lock.waits
            fleet = self.fleet
            if fleet is not None:
                scores = score_views(fleet, due)
                quality = explore_quality(fleet, due)
                stamp = fleet.last_update_s if math.isfinite(fleet.last_update_s) else None
            held_s, waited = time.monotonic() - began, self.lock.waits != waits
            held_cpu_s = time.thread_time() - began_cpu
        self.views_pass_held_ms += held_s * 1e3
        self.views_pass_cpu_ms += held_cpu_s * 1e3
        if rest and waited:
            self._views_rest_until = (time.monotonic()
                                      + held_cpu_s * (1.0 / VIEWS_LOCK_SHARE - 1.0))
        if fleet is not None:
            memo: TargetsMemo = {}
            answers = {v.view_id: view_targets(fleet, v, scores[v.view_id], memo) for v in due}
            explore = {v.view_id: explore_targets(quality[v.spec.memory], v.spec.top_k,
                                                  self.config.views, v.spec.region_m)
                       for v in due if v.spec.intent == "explore"}
        else:
            answers = {v.view_id: [wire.TextAnswer(text=t, targets=()) for t in v.spec.texts]
                       for v in due}
            explore, stamp = {}, None
        self.views_passes += 1
        now_mono, now_wall = time.monotonic(), time.time()
        separation = self.config.mapping.query.target_separation_m
        with self._views_lock:
            for view in due:
                if self.views.views.get(view.view_id) is not view:
                    continue  # deleted or replaced meanwhile
                self.views_answered += 1
                answer = self.views.record(view, stamp, answers[view.view_id],
                                           explore.get(view.view_id, []), now_mono, now_wall,
                                           separation)
                publisher = self._view_publishers.get(view.view_id)
                if answer is not None and publisher is not None:
                    publisher.put(wire.encode(answer))
                    self.views_published += 1

    # -- queries --------------------------------------------------------------------------

    def _on_stats_query(self, query: zenoh.Query) -> None:
        self._pool.submit(self._answer_stats, query)

    def _on_score_query(self, query: zenoh.Query) -> None:
        self._score_queue.put(query)

    def _run_scorer(self) -> None:
        """Answer score queries in batches: whatever arrived while the last batch was scored
        (up to SCORE_BATCH) is scored in one pass over the map.

        The clients in flight are about those of the last batch plus those that queued
        meanwhile; the next batch waits (up to SCORE_GATHER_S) until that many have come
        back. Without that wait, concurrent clients split into groups that take turns (each
        waiting for the others' pass as well as its own) or the first to return is scored
        alone at the cost of a whole pass. A lone client never waits. While a batch gathers,
        the pass's query-independent part is done (`_prepare_pass`); the map lock is held from
        then to the end of the pass, so no frame fused in between makes the pass do it again
        (fusion waits at most SCORE_GATHER_S and a pass). The replies go out one by one as they
        are ready, after the lock is released.

        A pass uses `query_threads` threads of its own (not the stats pool: a stats query
        waits for the map lock that a pass holds)."""
        company = 1
        with pass_pool(self.config.query_threads, "mapper-score") as pool:
            while not self._stop.is_set():
                try:
                    first = self._score_queue.get(timeout=0.1)
                except queue.Empty:
                    company = 1
                    self._warm_bounds()
                    continue
                batch = [first]
                deadline = time.monotonic() + SCORE_GATHER_S
                with self.lock:  # no frame lands between the preparation and the pass
                    self._prepare_pass()
                    while len(batch) < SCORE_BATCH:
                        wait_s = deadline - time.monotonic() if len(batch) < company else 0.0
                        try:
                            batch.append(self._score_queue.get(timeout=wait_s) if wait_s > 0
                                         else self._score_queue.get_nowait())
                        except queue.Empty:
                            break
                    replies = self._score_batch(batch, pool)
                for send in replies:  # targets and rasters need no lock: fusion goes on
                    send()
                company = min(SCORE_BATCH, len(batch) + self._score_queue.qsize())

    def _warm_bounds(self) -> None:
        """While no question waits, make a few of the chunk bounds the pruned pass needs
        (`FleetMap.warm_bounds`): a big map's, after a restart, are ready within minutes of
        idle time instead of all made by its first question."""
        if self.fleet is None or self.fleet.config.query.pruned_targets_min_cells is None:
            return
        if self._idle_ticks_to_skip > 0:  # nothing was left to make a moment ago
            self._idle_ticks_to_skip -= 1
            return
        with self.lock:
            made = 0 if self.fleet is None else self.fleet.warm_bounds(BOUND_WARM_CHUNKS)
        self._idle_ticks_to_skip = 0 if made else 10

    def _prepare_pass(self) -> None:
        """While a batch gathers, the query-independent part of its pass over the memory the
        last batch asked (`FleetMap.prepare_scores`): the pass reuses it unless a frame was
        fused meanwhile."""
        try:
            with self.lock:
                if self.fleet is not None:
                    self.fleet.prepare_scores(self._last_memory)
        except Exception:  # the pass will do it again, and say why
            logger.exception("preparing a pass failed")

    def _score_batch(self, queries: list[zenoh.Query], executor: Executor | None = None
                     ) -> list[Callable[[], None]]:
        """Decode a batch and do its passes (one per memory and width); return what sends
        their replies. The caller holds the map lock for the passes and sends the replies
        after releasing it: their targets and rasters need only the passes' scores."""
        requests: list[tuple[zenoh.Query, wire.ScoreRequest]] = []
        for query in queries:
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                requests.append((query, wire.decode(payload, wire.ScoreRequest)))
            except wire.WireError as exc:
                self.drops.record(exc)
                with query:
                    query.reply_err(f"{exc.reason}: {exc}")
        groups: dict[tuple[str, int], list[tuple[zenoh.Query, wire.ScoreRequest]]] = {}
        for query, request in requests:
            groups.setdefault((request.memory, request.dim), []).append((query, request))
        if requests:
            self._last_memory = requests[-1][1].memory
        sends: list[Callable[[], None]] = []
        for group in groups.values():
            try:
                replies = self.score_many([request for _, request in group], executor)
            except wire.WireError as exc:
                self.drops.record(exc)
                replies = iter(())
                failure: Exception = exc
            except Exception as exc:  # never leave a query unanswered
                logger.exception("scoring failed")
                replies = iter(())
                failure = RuntimeError(f"internal: {type(exc).__name__}")
            else:
                failure = RuntimeError("internal: no reply")
            sends.append(functools.partial(self._send_scores, group, replies, failure))
        return sends

    def _send_scores(self, group: list[tuple[zenoh.Query, wire.ScoreRequest]],
                     replies: Iterator[wire.ScoreReply], failure: Exception) -> None:
        """Each reply as soon as it is ready; `failure` (or what went wrong) to the rest."""
        unanswered = iter(group)
        try:
            for reply in replies:
                self._send_score(next(unanswered)[0], reply)
        except wire.WireError as exc:
            self.drops.record(exc)
            failure = exc
        except Exception as exc:  # never leave a query unanswered
            logger.exception("scoring failed")
            failure = RuntimeError(f"internal: {type(exc).__name__}")
        for query, _ in unanswered:
            self._send_score(query, failure)

    def _send_score(self, query: zenoh.Query, reply: wire.ScoreReply | Exception) -> None:
        with query:
            if isinstance(reply, wire.WireError):
                query.reply_err(f"{reply.reason}: {reply}")
            elif isinstance(reply, Exception):
                query.reply_err(str(reply))
            else:
                query.reply(query.key_expr, wire.encode(reply), encoding=zenoh.Encoding(
                    wire.encoding_of(wire.ScoreReply)))

    def stats(self) -> wire.MapStats:
        with self.lock:
            fleet = self.fleet
            if fleet is None:
                return wire.MapStats(extent_m=None, cells={"stm": 0, "ltm": 0}, rovers=(),
                                     last_update_s=None, model_id=None, dim=None)
            rovers = tuple(wire.RoverStats(
                rover_id=r.rover_id, frames_fused=r.frames_fused,
                last_stamp_s=r.last_stamp_s if math.isfinite(r.last_stamp_s) else None,
                placed=r.placed, submaps=len(r.track.submaps))
                for r in fleet.rovers.values())
            return wire.MapStats(
                extent_m=_extent(fleet), cells=fleet.cell_counts(), rovers=rovers,
                last_update_s=fleet.last_update_s if math.isfinite(fleet.last_update_s)
                else None, model_id=self.model_id, dim=fleet.dim)

    def score(self, request: wire.ScoreRequest) -> wire.ScoreReply:
        return next(self.score_many([request]))

    def score_many(self, requests: list[wire.ScoreRequest],
                   executor: Executor | None = None) -> Iterator[wire.ScoreReply]:
        """Answer requests of one memory and width with one pass over the map (on the
        executor's threads as well, when there is one). The pass is done by the time this
        returns; the replies (targets, rasters) come in request order, each when ready.
        Requests for a heatmap on a grid of their own are pictures, each drawn alone."""
        if any(r.heatmap_grid is not None for r in requests):
            questions = [r for r in requests if r.heatmap_grid is None]
            answers = self.score_many(questions, executor) if questions else iter(())
            return iter([self._picture(r) if r.heatmap_grid is not None else next(answers)
                         for r in requests])
        with self.lock:
            fleet = self.fleet
            if fleet is None:
                return iter([wire.ScoreReply(memory=r.memory, targets=(), heatmap=None,
                                             cells_scored=0, map_stamp_s=None, found=False)
                         for r in requests])
            if requests[0].dim != fleet.dim:
                raise wire.WireError("shape", f"query width {requests[0].dim} != map's "
                                              f"{fleet.dim}")
            alone = [fleet.prunes(r.memory) and r.region_m is None and not r.include_heatmap
                     for r in requests]
            if sum(alone) > PRUNED_BATCH_MAX:  # one batched full pass serves them sooner
                alone = [False] * len(requests)
            pruned = [self._pruned(fleet, r) for r, a in zip(requests, alone, strict=True) if a]
            if not any(alone):
                embeddings = np.stack([r.embedding_array() for r in requests])
                # Targets in a region look among that region's cells: none found for the map.
                candidates = max((fleet.target_candidates(r.top_k) for r in requests
                                  if r.region_m is None), default=0)
                scores = fleet.scores_many(embeddings, requests[0].memory, executor=executor,
                                           candidates=candidates)
                stamp = fleet.last_update_s if math.isfinite(fleet.last_update_s) else None
                # The targets (a walk over each query's candidates) and their cells'
                # directions, read from the map as the pass saw it.
                results = [fleet.targets(s, r.memory, r.top_k, r.region_m)
                           for s, r in zip(scores, requests, strict=True)]
                directions = [target_directions(fleet, q.targets, r)
                              for q, r in zip(results, requests, strict=True)]
        if any(alone):  # targets alone of a big map: the pruned pass; the others the full one
            answered = iter(pruned)
            rest = self.score_many([r for r, a in zip(requests, alone, strict=True) if not a],
                                   executor) if not all(alone) else iter(())
            return iter([next(answered) if a else next(rest) for a in alone])

        # Rasters need only these per-query arrays: fusion may go on meanwhile.
        def answer(i: int) -> wire.ScoreReply:
            return self._reply(results[i], requests[i], stamp, directions[i])

        order = range(len(requests))
        return (executor.map(answer, order) if executor is not None and len(order) > 1
                else map(answer, order))

    def _pruned(self, fleet: FleetMap, request: wire.ScoreRequest) -> wire.ScoreReply:
        """Targets alone of a big map, by the pruned pass (`FleetMap.pruned_targets`): the
        full pass's targets, without scoring every cell. The caller holds the lock."""
        stats = PruneStats()
        found = fleet.pruned_targets(request.embedding_array(), request.memory, request.top_k,
                                     stats=stats)
        targets = tuple(wire.Target(x_m=t.x_m, y_m=t.y_m, score=t.score,
                                    confidence=t.confidence, memory=t.memory,
                                    probability=t.probability) for t in found)
        stamp = fleet.last_update_s if math.isfinite(fleet.last_update_s) else None
        return wire.ScoreReply(
            memory=request.memory, targets=targets, heatmap=None, map_stamp_s=stamp,
            cells_scored=stats.cells_scored,
            found=bool(targets) and load_calibration().without_agreement().found(
                targets[0].probability),
            directions=target_directions(fleet, found, request))

    def _picture(self, request: wire.ScoreRequest) -> wire.ScoreReply:
        """The heatmap on the request's grid, from the cells in the grid's box (a pass over
        the chunks that meet it for one memory: an XYZ tile costs what its cells cost), and no
        targets: a picture, not a question."""
        grid = request.heatmap_grid
        assert grid is not None
        box = grid.box_m()
        with self.lock:
            fleet = self.fleet
            if fleet is None:
                return wire.ScoreReply(memory=request.memory, targets=(), heatmap=None,
                                       cells_scored=0, map_stamp_s=None, found=False)
            if request.dim != fleet.dim:
                raise wire.WireError("shape", f"query width {request.dim} != map's {fleet.dim}")
            scores = fleet.scores_many(request.embedding_array()[None, :], request.memory,
                                       region_m=box)[0]
            stamp = fleet.last_update_s if math.isfinite(fleet.last_update_s) else None
        inside = scoring_restrict(scores, box)
        raster = pooled_heatmap(inside, grid.origin_m, grid.cell_m, grid.width, grid.height)
        return wire.ScoreReply(
            memory=request.memory, targets=(), cells_scored=len(inside), map_stamp_s=stamp,
            heatmap=wire.Heatmap.build(raster.origin_m, raster.resolution_m, raster.values),
            found=False)

    def _reply(self, result: QueryResult, request: wire.ScoreRequest,
               stamp: float | None,
               directions: wire.TargetDirections | None = None) -> wire.ScoreReply:
        heat = None
        if request.include_heatmap and len(result.scores):
            raster = rasterise(result.scores)
            heat = wire.Heatmap.build(raster.origin_m, raster.resolution_m, raster.values)
        targets = tuple(wire.Target(x_m=t.x_m, y_m=t.y_m, score=t.score,
                                    confidence=t.confidence, memory=t.memory,
                                    probability=t.probability)
                        for t in result.targets)
        found = bool(targets) and load_calibration().without_agreement().found(
            targets[0].probability)
        return wire.ScoreReply(memory=request.memory, targets=targets, heatmap=heat,
                               cells_scored=len(result.scores), map_stamp_s=stamp, found=found,
                               directions=directions)

    def _on_update_elsewhere(self, sample: zenoh.Sample) -> None:
        try:
            update = wire.decode(sample.payload.to_bytes(), wire.MapUpdate)
        except wire.WireError as exc:
            self.drops.record(exc)
            return
        if self.missed_frames is not None:
            self.missed_frames.seen(update)

    def _on_shard_query(self, query: zenoh.Query) -> None:
        self._pool.submit(self._answer, query, wire.ShardScoreRequest, self.handle_shard)

    def handle_shard(self, request: wire.ShardScoreRequest
                     ) -> wire.ShardBackground | wire.ShardCandidates | wire.ShardDirections:
        """This shard's half of a fanned-out question (`sharding.MapperShard`), its pass on
        this one thread: shards that share a host share its cores between them."""
        assert self.shard is not None
        with self.lock:
            if request.phase == "background":
                return self.shard.background(self.fleet, request)
            if request.phase == "directions":
                return self.shard.directions(self.fleet, request)
            return self.shard.answer(self.fleet, request)

    def _answer_stats(self, query: zenoh.Query) -> None:
        self._answer(query, wire.MapStatsRequest, lambda _: self.stats())

    def _on_poses_query(self, query: zenoh.Query) -> None:
        self._pool.submit(self._answer, query, wire.RoverPosesRequest, self.poses)

    def _on_landmarks_query(self, query: zenoh.Query) -> None:
        self._pool.submit(self._answer, query, wire.LandmarksRequest,
                          lambda _: self.landmarks())

    def _on_confidence_query(self, query: zenoh.Query) -> None:
        self._pool.submit(self._answer, query, wire.ConfidenceRequest, self.confidence)

    def confidence(self, request: wire.ConfidenceRequest) -> wire.ConfidenceGrid:
        """One memory's composed confidence per map cell, as a grid (`views.explore_cells`:
        the LTM's is the landmarks' confidence; ``fused`` composes both memories)."""
        with self.lock:
            if self.fleet is None:
                return wire.ConfidenceGrid(memory=request.memory, cells=0, confidence=None)
            quality = explore_cells(self.fleet, request.memory)
        if len(quality) == 0:
            return wire.ConfidenceGrid(memory=request.memory, cells=0, confidence=None)
        origin, grid = LandmarkCells(quality.cells, quality.confidence,
                                     quality.resolution_m).raster()
        return wire.ConfidenceGrid(memory=request.memory, cells=len(quality),
                                   confidence=wire.Heatmap.build(origin, quality.resolution_m,
                                                                 grid))

    def poses(self, request: wire.RoverPosesRequest) -> wire.RoverPoses:
        """Every rover's newest camera pose and recent track, each pose through the map <- odom
        of its own time (`submaps.Track.map_T_odom_at`), as the evidence it saw is placed."""
        with self.lock:
            placed = {rover_id: r.track
                      for rover_id, r in (self.fleet.rovers.items() if self.fleet else ())
                      if r.placed}
            # An unplaced rover has no place in the map yet: it is listed once placed.
            tracks = [self.trajectories.placed(rover_id, placed[rover_id].map_T_odom_at,
                                               request.max_points)
                      for rover_id in self.trajectories.rovers() if rover_id in placed]
        return wire.RoverPoses(rovers=tuple(
            wire.RoverTrack.build(rover_id=t.rover_id, stamp_s=t.stamp_s, x_m=t.x_m, y_m=t.y_m,
                                  yaw_rad=t.yaw_rad, points_m=t.points_m) for t in tracks))

    def landmarks(self) -> wire.Landmarks:
        """The LTM's cells in the map frame, as a confidence grid."""
        with self.lock:
            if self.fleet is None:
                return wire.Landmarks(cells=0, confidence=None)
            cells = landmarks(self.fleet)
        if len(cells) == 0:
            return wire.Landmarks(cells=0, confidence=None)
        origin, grid = cells.raster()
        return wire.Landmarks(cells=len(cells), confidence=wire.Heatmap.build(
            origin, cells.resolution_m, grid))

    def _answer(self, query: zenoh.Query, kind: type[wire.M],
                handle: Callable[[wire.Message], wire.Message]) -> None:
        with query:
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                request = wire.decode(payload, kind)
                reply = handle(request)
                query.reply(query.key_expr, wire.encode(reply),
                            encoding=zenoh.Encoding(wire.encoding_of(type(reply))))
            except wire.WireError as exc:
                self.drops.record(exc)
                query.reply_err(f"{exc.reason}: {exc}")
            except Exception as exc:  # never leave a query unanswered
                logger.exception("query failed")
                query.reply_err(f"internal: {type(exc).__name__}")


def _extent(fleet: FleetMap) -> tuple[float, float, float, float] | None:
    """Bounding box in map metres of every placed STM and LTM cell."""
    lo = np.full(2, np.inf)
    hi = np.full(2, -np.inf)
    res = fleet.config.fusion.resolution_m
    for memory in ("stm", "ltm"):
        for placed in fleet.placed_layers(memory):
            pose = placed.map_T_layer
            for chunk in placed.layer:
                if chunk.size == 0:
                    continue
                centres = cell_centre(chunk.cells(), res)
                xy = centres @ pose[:2, :2].T + pose[:2, 3]
                lo = np.minimum(lo, xy.min(axis=0) - res / 2)
                hi = np.maximum(hi, xy.max(axis=0) + res / 2)
    if not np.all(np.isfinite(lo)):
        return None
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


def tune_interpreter() -> None:
    """Settings for a process whose one job is the mapper: a shorter switch interval (see
    SCORE_SWITCH_INTERVAL_S), and the numeric libraries on one thread everywhere, as in the
    pass pool (`pass_pool`), so that a pass scores the same on any of the mapper's threads.
    Both are process-wide, so the entry point calls this, not the node."""
    sys.setswitchinterval(min(sys.getswitchinterval(), SCORE_SWITCH_INTERVAL_S))
    one_thread_numerics()


METRICS = (
    Series("frames_fused", "crossmaps_mapper_frames_fused_total", "Frames fused into the map."),
    Series("corrections", "crossmaps_mapper_corrections_total",
           "Map <- odom corrections applied."),
    Series("commits", "crossmaps_mapper_commits_total", "Commits of the map file."),
    Series("commit_errors", "crossmaps_mapper_commit_errors_total",
           "Commits of the map file that failed."),
    Series("commit_ms_total", "crossmaps_mapper_commit_seconds_total",
           "Time the map file's writer spent committing.", scale=1e-3),
    Series("restored_stamp_ms.", "crossmaps_mapper_restored_stamp_seconds",
           "Per rover, the sensor stamp of the last frame restored from the map file.",
           kind="gauge", prefix=True, label="rover_id", scale=1e-3),
    Series("queue", "crossmaps_mapper_queue_frames",
           "Joined frames and corrections waiting for the fusion thread.",
           kind="gauge"),
    Series("join_pending", "crossmaps_mapper_join_pending",
           "Frames and tile embeddings waiting for their other half.", kind="gauge"),
    Series("cells_", "crossmaps_mapper_cells", "Cells in the map, by memory.", kind="gauge",
           prefix=True, label="memory"),
    Series("join.", "crossmaps_mapper_join_total",
           "Frames and tile embeddings at the join, by outcome (joined, late, duplicate, "
           "evicted, orphan).", prefix=True, label="outcome"),
    Series("drop.", "crossmaps_mapper_dropped_total", "Payloads and frames dropped, by reason.",
           prefix=True, label="reason"),
    Series("missed.", "crossmaps_mapper_missed_total",
           "Events lost beyond recovery, by kind.", prefix=True, label="kind"),
    Series("views", "crossmaps_mapper_views", "Views (standing questions) kept.",
           kind="gauge"),
    Series("views_answered", "crossmaps_mapper_views_answered_total",
           "Views answered again after the map changed in their region."),
    Series("views_published", "crossmaps_mapper_views_published_total",
           "View answers published because they changed."),
    Series("views_passes", "crossmaps_mapper_views_passes_total",
           "Passes that answered every due view at once."),
    Series("views_pass_held_ms", "crossmaps_mapper_views_pass_held_seconds_total",
           "Wall time the views passes held the map lock.", scale=1e-3),
    Series("views_pass_cpu_ms", "crossmaps_mapper_views_pass_cpu_seconds_total",
           "CPU time the views passes took while they held the map lock.", scale=1e-3),
    Series("rover_frames.", "crossmaps_mapper_rover_frames",
           "Frames of each rover in the map, those restored from its file included.",
           kind="gauge", prefix=True, label="rover_id"),
    Series("shard.", "crossmaps_mapper_shard_total",
           "A mapper shard's work, by kind (points_kept and points_left by its regions, "
           "questions, answers_without_background; background_ms and answer_ms: "
           "milliseconds in each phase of its questions; frames_missed: frames a restarted "
           "shard never fused, the publishers' histories no longer holding them; "
           "frames_held: frames of a history its map file already held, skipped; "
           "departures and returns: shards' tokens seen go and come back, unknown_tokens: "
           "tokens of shards not configured; taken_cells_dropped: cells fused for a gone "
           "shard, dropped once it was back; migrated_cells_out and migrated_cells_in: "
           "cells a correction moved across a border, handed over and acknowledged, and "
           "received; migrations_duplicate: hand-overs received again, not applied twice; "
           "migrations_refused: received and refused here, migrations_refused_there: sent "
           "and refused, both asked again).",
           prefix=True, label="kind"),
    Series("migrations_pending", "crossmaps_mapper_migrations_pending",
           "A shard's hand-overs of cells across borders not yet acknowledged (its outbox).",
           kind="gauge"),
    Series("submaps.", "crossmaps_mapper_submap_events_total",
           "What corrections did to the rovers' submaps, by event (map_T_odom, trajectory, "
           "submaps_reanchored, interpolated, splits, kept_whole, settled, "
           "frame_older_than_pieces).",
           prefix=True, label="event"),
)
"""The mapper's health counters as Prometheus metrics (`shared/metrics.py`)."""


def serve(session: zenoh.Session, config: MapperConfig, stop: threading.Event,
          metrics_address: str | None = None) -> None:
    """Run the mapper until `stop` is set, as the process's one job; its metrics are served on
    `metrics_address` (HOST:PORT) when one is given."""
    tune_interpreter()
    with MapperNode(session, config) as node, \
            metrics_server(metrics_address, node.metrics_registry):
        stop.wait()
