"""The map on disk: chunks of plain arrays committed incrementally to SQLite (never pickle).

Why SQLite: it is embedded, transactional and crash-safe in WAL mode, and its file is one
self-describing, versioned artefact. Every chunk is one row of raw little-endian arrays keyed by
(rover, piece, memory, chunk x, chunk y), so a commit writes only the chunks that changed, and a
chunk can be copied to, or served from, another host as it is. Each rover's submaps, pieces
and transforms (`submaps.Track`) are rows beside them, rewritten in the same transaction as the
chunks whenever they change, so a restart restores every placement with the evidence it
places; a piece split or settled loses its rows in that same transaction. With
`synchronous=FULL` an acknowledged commit survives a power loss (WAL + NORMAL can lose
everything since the last checkpoint); one connection does every write, which also avoids
SQLite's WAL-reset bug (3.7.0-3.51.2) that needs two writers.

Opening checks, read-only and before anything is written, that the file is SQLite, that it is a
CrossMaps map (application id) of a schema version we read, and that `PRAGMA quick_check`
passes; a foreign, damaged or truncated file raises `StoreError` and is left untouched.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import sqlite3
import threading
import time
from collections.abc import Callable, Sequence
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from crossmaps.services.mapper.cells import SCALAR_FIELDS, CellLayer, Chunk
from crossmaps.services.mapper.fleet import FleetMap, Layers, RoverState
from crossmaps.services.mapper.migration import MigrationRecords
from crossmaps.services.mapper.submaps import Piece, Submap, Track
from crossmaps.shared.config import MappingConfig

logger = logging.getLogger(__name__)

APPLICATION_ID = 0x43524D50  # "CRMP"
SCHEMA_VERSION = 4
"""4: a cell's `top_m` (how tall its evidence stands). 3: a cell's `passes` (promotion by
separate passes). 2: submaps (pieces of layers with their transforms) and rover tracks.
Older files are refused: re-map from the rovers, or keep a build that reads them."""
SQLITE_MAGIC = b"SQLite format 3\x00"
_ARRAY_COLUMNS = ("direction", *SCALAR_FIELDS)
SETTLED_PIECE = -1
"""The piece id of a rover's settled layers (in the map frame)."""

_SCHEMA = f"""
PRAGMA application_id = {APPLICATION_ID};
PRAGMA user_version = {SCHEMA_VERSION};
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE rovers (
    rover_id TEXT PRIMARY KEY,
    map_T_odom BLOB,
    current_s REAL NOT NULL,
    frames_fused INTEGER NOT NULL,
    last_stamp_s REAL NOT NULL,
    settled_T BLOB NOT NULL,
    travel_m REAL NOT NULL,
    last_xy BLOB,
    last_frame_s REAL NOT NULL
);
CREATE TABLE pieces (
    rover_id TEXT NOT NULL,
    piece_id INTEGER NOT NULL,
    position INTEGER NOT NULL,
    origin BLOB,
    changed_s REAL NOT NULL,
    PRIMARY KEY (rover_id, piece_id)
);
CREATE TABLE submaps (
    rover_id TEXT NOT NULL,
    piece_id INTEGER NOT NULL,
    position INTEGER NOT NULL,
    start_s REAL NOT NULL,
    map_T_odom BLOB,
    placed_s REAL NOT NULL,
    anchor BLOB,
    first_frame_s REAL,
    PRIMARY KEY (rover_id, piece_id, position)
);
CREATE TABLE chunks (
    rover_id TEXT NOT NULL,
    piece_id INTEGER NOT NULL,
    memory TEXT NOT NULL CHECK (memory IN ('stm', 'ltm')),
    cx INTEGER NOT NULL,
    cy INTEGER NOT NULL,
    cells INTEGER NOT NULL,
    {", ".join(f"{c} BLOB NOT NULL" for c in _ARRAY_COLUMNS)},
    PRIMARY KEY (rover_id, piece_id, memory, cx, cy)
);
CREATE TABLE tracks (
    rover_id TEXT NOT NULL,
    stamp_s REAL NOT NULL,
    x_m REAL NOT NULL,
    y_m REAL NOT NULL,
    yaw_rad REAL NOT NULL,
    PRIMARY KEY (rover_id, stamp_s)
);
"""
"""`tracks`: each rover's thinned camera track in its odom frame (`overview.Trajectories`)."""

_MIGRATION_TABLES = """
CREATE TABLE IF NOT EXISTS migrations_out (
    migration_id TEXT PRIMARY KEY,
    receiver TEXT NOT NULL,
    payload BLOB NOT NULL
);
CREATE TABLE IF NOT EXISTS migrations_in (
    migration_id TEXT PRIMARY KEY,
    sender TEXT NOT NULL,
    cells INTEGER NOT NULL
);
"""
"""A shard's hand-over of cells across a border (`migration.py`): `migrations_out`, the
cells it took out of its layers and has not seen acknowledged (an encoded `CellMigration`,
written in the transaction that deletes them from its chunks); `migrations_in`, the ids it
applied, written with the cells they brought. Made on opening a file for writing (a file of
before has none: no schema change), absent ones read as empty."""


TrackPoint = tuple[str, float, float, float, float]
"""(rover_id, stamp_s, x_m, y_m, yaw_rad) of a track point, in the rover's odom frame."""


class StoreError(RuntimeError):
    """A map file that cannot be used: foreign, damaged, truncated or of another schema."""


@dataclass(frozen=True)
class ChunkRecord:
    """One chunk's arrays, copied out of the live map for the writer."""

    rover_id: str
    piece_id: int
    memory: str
    key: tuple[int, int]
    arrays: dict[str, bytes]
    """Empty: the chunk was removed from the map, and its row goes."""
    cells: int


@dataclass(frozen=True)
class RoverRecord:
    """A rover's counters and, when its submaps changed since the last snapshot, all of its
    track's rows (`pieces`, `submaps`; None: unchanged) and the pieces gone (`removed`)."""

    rover_id: str
    map_T_odom: NDArray[np.float64] | None
    current_s: float
    frames_fused: int
    last_stamp_s: float
    settled_T: NDArray[np.float64]
    travel_m: float
    last_xy: tuple[float, float] | None
    last_frame_s: float
    pieces: list[tuple] | None = None
    submaps: list[tuple] | None = None
    removed: tuple[int, ...] = ()


def check_map_file(path: Path) -> None:
    """Raise StoreError unless `path` is a healthy CrossMaps map (read-only: nothing written)."""
    try:
        with path.open("rb") as f:
            header = f.read(100)
    except OSError as exc:
        raise StoreError(f"{path}: cannot read: {exc}") from exc
    if len(header) < 100 or not header.startswith(SQLITE_MAGIC):
        raise StoreError(f"{path}: not a CrossMaps map (not an SQLite database)")
    try:
        with closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as db:
            app_id = db.execute("PRAGMA application_id").fetchone()[0]
            version = db.execute("PRAGMA user_version").fetchone()[0]
            if app_id != APPLICATION_ID:
                raise StoreError(f"{path}: an SQLite database, but not a CrossMaps map")
            if version != SCHEMA_VERSION:
                raise StoreError(f"{path}: map schema version {version}; this build reads "
                                 f"{SCHEMA_VERSION}")
            verdict = db.execute("PRAGMA quick_check").fetchone()[0]
            if verdict != "ok":
                raise StoreError(f"{path}: damaged map file: {verdict}")
    except sqlite3.DatabaseError as exc:
        raise StoreError(f"{path}: damaged or truncated map file: {exc}") from exc


def read_map_meta(path: Path) -> dict[str, str] | None:
    """The meta table of an existing map file (checked first), None where there is no file."""
    if not path.exists() or path.stat().st_size == 0:
        return None
    check_map_file(path)
    with closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as db:
        return dict(db.execute("SELECT key, value FROM meta"))


def read_rover_stamps(path: Path) -> dict[str, float]:
    """Per rover, the sensor stamp of the last frame an existing map file holds (none where
    there is no file): read before the map itself, which takes long for a big one."""
    if read_map_meta(path) is None:
        return {}
    with closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as db:
        return {rover: float(stamp) for rover, stamp in
                db.execute("SELECT rover_id, last_stamp_s FROM rovers")
                if stamp is not None and math.isfinite(stamp)}


class MapStore:
    """The one writer of a map file."""

    def __init__(self, path: str | Path, config: MappingConfig, dim: int, model_id: str,
                 read_only: bool = False) -> None:
        self.path = Path(path)
        existed = self.path.exists() and self.path.stat().st_size > 0
        if existed:
            check_map_file(self.path)
        if read_only:
            if not existed:
                raise StoreError(f"{self.path}: no map file")
            # A reader beside a running mapper: WAL lets it read a consistent snapshot.
            self._db = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True,
                                       isolation_level=None, check_same_thread=False)
            self._check_model(model_id, dim)
            return
        self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA busy_timeout=5000")
        if not existed:
            self._db.executescript(_SCHEMA)
            self._put_meta({"model_id": model_id, "dim": str(dim),
                            "config": json.dumps(config.to_dict(), sort_keys=True)})
        self._db.executescript(_MIGRATION_TABLES)
        self._check_model(model_id, dim)

    def _check_model(self, model_id: str, dim: int) -> None:
        meta = self.meta()
        if meta.get("model_id") != model_id or int(meta.get("dim", -1)) != dim:
            self._db.close()
            raise StoreError(f"{self.path}: map was built with {meta.get('model_id')} "
                             f"(dim {meta.get('dim')}), not {model_id} (dim {dim})")

    def _put_meta(self, values: dict[str, str]) -> None:
        with self._transaction():
            self._db.executemany("INSERT OR REPLACE INTO meta VALUES (?, ?)", values.items())

    def meta(self) -> dict[str, str]:
        return dict(self._db.execute("SELECT key, value FROM meta"))

    def _transaction(self):
        return _Transaction(self._db)

    def commit(self, chunks: list[ChunkRecord], rovers: list[RoverRecord],
               tracks: Sequence[TrackPoint] = (),
               migrations: MigrationRecords | None = None) -> None:
        """Write changed chunks, rover records, new track points and a shard's hand-over
        records in one transaction (durable on return)."""
        rows = [(c.rover_id, c.piece_id, c.memory, c.key[0], c.key[1], c.cells,
                 *(c.arrays[name] for name in _ARRAY_COLUMNS)) for c in chunks if c.arrays]
        removed = [(c.rover_id, c.piece_id, c.memory, c.key[0], c.key[1]) for c in chunks
                   if not c.arrays]
        marks = ", ".join("?" for _ in range(6 + len(_ARRAY_COLUMNS)))
        with self._transaction():
            for r in rovers:
                self._db.executemany("DELETE FROM chunks WHERE rover_id = ? AND piece_id = ?",
                                     [(r.rover_id, piece) for piece in r.removed])
                if r.pieces is not None:
                    self._db.execute("DELETE FROM pieces WHERE rover_id = ?", (r.rover_id,))
                    self._db.execute("DELETE FROM submaps WHERE rover_id = ?", (r.rover_id,))
                    self._db.executemany("INSERT INTO pieces VALUES (?, ?, ?, ?, ?)",
                                         r.pieces)
                    self._db.executemany("INSERT INTO submaps VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                                         r.submaps or [])
            self._db.executemany(f"INSERT OR REPLACE INTO chunks VALUES ({marks})", rows)
            if removed:
                self._db.executemany("DELETE FROM chunks WHERE rover_id = ? AND piece_id = ? AND "
                                     "memory = ? AND cx = ? AND cy = ?", removed)
            self._db.executemany(
                "INSERT OR REPLACE INTO rovers VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [(r.rover_id, _pose_blob(r.map_T_odom), r.current_s, r.frames_fused,
                  r.last_stamp_s, _pose_blob(r.settled_T), r.travel_m,
                  None if r.last_xy is None else np.asarray(r.last_xy, "<f8").tobytes(),
                  r.last_frame_s) for r in rovers])
            if tracks:
                self._db.executemany("INSERT OR REPLACE INTO tracks VALUES (?, ?, ?, ?, ?)",
                                     tracks)
            if migrations:
                self._db.executemany("INSERT OR REPLACE INTO migrations_out VALUES (?, ?, ?)",
                                     migrations.outbox)
                self._db.executemany("DELETE FROM migrations_out WHERE migration_id = ?",
                                     [(m,) for m in migrations.done])
                self._db.executemany("INSERT OR IGNORE INTO migrations_in VALUES (?, ?, ?)",
                                     migrations.applied)

    def load_migrations(self) -> tuple[list[tuple[str, bytes]], list[str]]:
        """A shard's outbox (id, encoded `CellMigration`) and the ids it applied."""
        tables = {row[0] for row in self._db.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table'")}
        if "migrations_out" not in tables:
            return [], []
        outbox = [(str(m), bytes(p)) for m, p in self._db.execute(
            "SELECT migration_id, payload FROM migrations_out ORDER BY rowid")]
        applied = [str(m) for (m,) in self._db.execute(
            "SELECT migration_id FROM migrations_in")]
        return outbox, applied

    def load_tracks(self, last: int) -> dict[str, list[tuple[float, float, float, float]]]:
        """Per rover, its newest `last` track points (stamp_s, x_m, y_m, yaw_rad), oldest
        first."""
        out: dict[str, list[tuple[float, float, float, float]]] = {}
        rows = self._db.execute(
            "SELECT rover_id, stamp_s, x_m, y_m, yaw_rad FROM (SELECT *, ROW_NUMBER() OVER "
            "(PARTITION BY rover_id ORDER BY stamp_s DESC) AS newest FROM tracks) "
            "WHERE newest <= ? ORDER BY rover_id, stamp_s", (last,))
        for rover_id, *point in rows:
            out.setdefault(rover_id, []).append(tuple(float(v) for v in point))
        return out

    def load_into(self, fleet: FleetMap) -> int:
        """Fill an empty FleetMap from the file; returns the number of chunks read."""
        fusion = fleet.config.fusion
        dtype = np.dtype(fusion.embedding_dtype).newbyteorder("<")
        pieces: dict[str, list[tuple]] = {}
        for row in self._db.execute("SELECT * FROM pieces ORDER BY rover_id, position"):
            pieces.setdefault(row[0], []).append(row)
        submaps: dict[tuple[str, int], list[Submap]] = {}
        for rover_id, piece_id, _, start, pose, placed, anchor, first in self._db.execute(
                "SELECT * FROM submaps ORDER BY rover_id, piece_id, position"):
            submaps.setdefault((rover_id, piece_id), []).append(Submap(
                start, _blob_pose(pose, "submap map_T_odom"), placed,
                _blob_pose(anchor, "submap anchor"), first))
        layers: dict[tuple[str, int], Layers] = {}
        for (rover_id, current, current_s, frames, last, settled_t, travel, last_xy,
             last_frame) in self._db.execute("SELECT * FROM rovers"):
            track_pieces = []
            for _, piece_id, _, origin, changed in pieces.get(rover_id, []):
                found = submaps.get((rover_id, piece_id))
                if not found:
                    raise StoreError(f"{self.path}: piece {rover_id}/{piece_id} has no submaps")
                layers[(rover_id, piece_id)] = fleet.layer_ops.new()
                track_pieces.append(Piece(piece_id, layers[(rover_id, piece_id)], found,
                                          _blob_pose(origin, "piece origin"), changed))
            settled = layers[(rover_id, SETTLED_PIECE)] = fleet.layer_ops.new()
            xy = None if last_xy is None else tuple(_array(last_xy, "<f8", 2, "last_xy"))
            track = Track(fleet.layer_ops, fleet.config.submaps,
                          _blob_pose(current, "map_T_odom"), current_s, track_pieces,
                          settled, _blob_pose(settled_t, "settled_T"), travel, xy, last_frame)
            rover = fleet.rovers[rover_id] = RoverState(rover_id, track, int(frames),
                                                        float(last))
            fleet.last_update_s = max(fleet.last_update_s, rover.last_stamp_s)
        count = 0
        for row in self._db.execute("SELECT * FROM chunks"):
            rover_id, piece_id, memory, cx, cy, cells, *blobs = row
            if dtype == np.int8:  # the codes, then their float32 scales (`cells.quantize`)
                codes = blobs[0][:cells * fleet.dim]
                arrays = {"direction": _array(codes, dtype, cells * fleet.dim, "direction")
                          .reshape(cells, fleet.dim),
                          "code_scale": _array(blobs[0][len(codes):], "<f4", cells,
                                               "direction scale")}
            else:
                arrays = {"direction": _array(blobs[0], dtype, cells * fleet.dim, "direction")
                          .reshape(cells, fleet.dim)}
            for name, blob in zip(SCALAR_FIELDS, blobs[1:], strict=True):
                arrays[name] = _array(blob, np.dtype(SCALAR_FIELDS[name]).newbyteorder("<"),
                                      cells, name)
            piece_layers = layers.get((rover_id, piece_id))
            if piece_layers is None:
                raise StoreError(f"{self.path}: chunk {rover_id}/{piece_id}/{memory}/{cx},{cy} "
                                 "belongs to no piece")
            layer: CellLayer = piece_layers[memory]
            try:
                layer.chunks[(cx, cy)] = Chunk.from_arrays((cx, cy), fusion.chunk_cells, arrays)
            except ValueError as exc:
                raise StoreError(f"{self.path}: chunk {rover_id}/{piece_id}/{memory}/{cx},{cy}: "
                                 f"{exc}") from exc
            count += 1
        return count

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> MapStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Transaction:
    """BEGIN IMMEDIATE ... COMMIT (or ROLLBACK on error)."""

    def __init__(self, db: sqlite3.Connection) -> None:
        self._db = db

    def __enter__(self) -> None:
        self._db.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type: object, *_: object) -> None:
        self._db.execute("ROLLBACK" if exc_type else "COMMIT")


def snapshot_dirty(fleet: FleetMap) -> tuple[list[ChunkRecord], list[RoverRecord]]:
    """Copy out every chunk changed since the last snapshot, and every rover's record (with
    its track's rows where they changed)."""
    chunks: list[ChunkRecord] = []
    rovers: list[RoverRecord] = []
    for rover in fleet.rovers.values():
        track = rover.track
        assert track.settled is not None
        owned = [(piece.piece_id, piece.layers) for piece in track.pieces]
        owned.append((SETTLED_PIECE, track.settled))
        for piece_id, layers in owned:
            for memory in ("stm", "ltm"):
                layer: CellLayer = layers[memory]
                for key in layer.take_dirty():
                    chunk = layer.chunks.get(key)
                    if chunk is None:  # removed (a shard's taken region given back)
                        chunks.append(ChunkRecord(rover.rover_id, piece_id, memory, key, {}, 0))
                        continue
                    arrays = {name: np.ascontiguousarray(a).astype(a.dtype.newbyteorder("<"))
                              .tobytes() for name, a in chunk.arrays().items()}
                    if "code_scale" in arrays:  # int8: the codes, then their scales
                        arrays["direction"] += arrays.pop("code_scale")
                    chunks.append(ChunkRecord(rover.rover_id, piece_id, memory, key, arrays,
                                              chunk.size))
        pieces = submaps = None
        if track.saved_version != track.version:
            track.saved_version = track.version
            pieces, submaps = [], []
            for position, piece in enumerate(track.pieces):
                pieces.append((rover.rover_id, piece.piece_id, position,
                               _pose_blob(piece.origin), piece.changed_s))
                submaps.extend((rover.rover_id, piece.piece_id, k, sm.start_s,
                                _pose_blob(sm.map_T_odom), sm.placed_s, _pose_blob(sm.anchor),
                                sm.first_frame_s) for k, sm in enumerate(piece.submaps))
        rovers.append(RoverRecord(
            rover.rover_id, None if track.current is None else track.current.copy(),
            track.current_s, rover.frames_fused, rover.last_stamp_s, track.settled_T.copy(),
            track.travel_m, track.last_xy, track.last_frame_s, pieces, submaps,
            tuple(sorted(track.take_removed()))))
    return chunks, rovers


def _pose_blob(pose: NDArray[np.float64] | None) -> bytes | None:
    return None if pose is None else np.asarray(pose, "<f8").tobytes()


def _blob_pose(blob: bytes | None, name: str) -> NDArray[np.float64] | None:
    return None if blob is None else _array(blob, "<f8", 16, name).reshape(4, 4)


def _array(blob: bytes, dtype: np.dtype | str, count: int, name: str) -> NDArray[np.generic]:
    dt = np.dtype(dtype)
    if not isinstance(blob, bytes) or len(blob) != count * dt.itemsize:
        raise StoreError(f"array {name}: {len(blob)} bytes, expected {count * dt.itemsize}")
    return np.frombuffer(blob, dt).astype(dt.newbyteorder("="))


class BackgroundCommitter:
    """Commits snapshots on a thread of its own, so fusion never waits for fsync.

    The fusion thread takes a snapshot (a copy of the dirty chunks: well under a millisecond)
    only while the writer is idle; while a commit is in flight the chunks simply stay dirty and
    go with the next snapshot, so nothing is dropped and at most one commit interval plus one
    commit is ever at risk.
    """

    def __init__(self, store: MapStore) -> None:
        self.store = store
        self.commits = 0
        self.commit_ms_total = 0.0
        self.errors = 0
        self._idle = threading.Event()
        self._idle.set()
        self._work: queue.Queue[tuple | None] = queue.Queue(maxsize=1)
        self._thread = threading.Thread(target=self._run, name="map-writer", daemon=True)
        self._thread.start()

    def idle(self) -> bool:
        return self._idle.is_set()

    def submit(self, chunks: list[ChunkRecord], rovers: list[RoverRecord],
               tracks: Sequence[TrackPoint] = (),
               migrations: MigrationRecords | None = None,
               done: Callable[[bool], None] | None = None) -> None:
        """Hand a snapshot over; call only when `idle()`. `done` is told, on the writer's
        thread, whether the commit is durable."""
        self._idle.clear()
        self._work.put((chunks, rovers, tracks, migrations, done))

    def flush(self, timeout_s: float = 30.0) -> bool:
        return self._idle.wait(timeout_s)

    def close(self) -> None:
        self.flush()
        self._work.put(None)
        self._thread.join(timeout=30)
        self.store.close()

    def _run(self) -> None:
        while (item := self._work.get()) is not None:
            *snapshot, done = item
            start = time.perf_counter()
            ok = False
            try:
                self.store.commit(*snapshot)
                self.commits += 1
                ok = True
            except sqlite3.Error:
                logger.exception("map commit failed")
                self.errors += 1
            self.commit_ms_total += (time.perf_counter() - start) * 1e3
            if done is not None:
                done(ok)
            self._idle.set()
