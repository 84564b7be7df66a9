"""The map on disk: chunks of plain arrays committed incrementally to SQLite (never pickle).

Why SQLite: it is embedded, transactional and crash-safe in WAL mode, and its file is one
self-describing, versioned artefact. Every chunk is one row of raw little-endian arrays keyed by
(rover, memory, chunk x, chunk y), so a commit writes only the chunks that changed, and a chunk can
be copied to, or served from, another host as it is. With `synchronous=FULL` an acknowledged
commit survives a power loss (WAL + NORMAL can lose everything since the last checkpoint); one
connection does every write, which also avoids SQLite's WAL-reset bug (3.7.0-3.51.2) that needs
two writers.

Opening checks, read-only and before anything is written, that the file is SQLite, that it is a
CrossMaps map (application id) of a schema version we read, and that `PRAGMA quick_check`
passes; a foreign, damaged or truncated file raises `StoreError` and is left untouched.
"""

from __future__ import annotations

import json
import logging
import queue
import sqlite3
import threading
import time
from collections.abc import Sequence
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from crossmaps.services.mapper.cells import SCALAR_FIELDS, CellLayer, Chunk
from crossmaps.services.mapper.fleet import FleetMap
from crossmaps.shared.config import MappingConfig

logger = logging.getLogger(__name__)

APPLICATION_ID = 0x43524D50  # "CRMP"
SCHEMA_VERSION = 1
SQLITE_MAGIC = b"SQLite format 3\x00"
_ARRAY_COLUMNS = ("direction", *SCALAR_FIELDS)

_SCHEMA = f"""
PRAGMA application_id = {APPLICATION_ID};
PRAGMA user_version = {SCHEMA_VERSION};
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE rovers (
    rover_id TEXT PRIMARY KEY,
    map_T_odom BLOB NOT NULL,
    frames_fused INTEGER NOT NULL,
    last_stamp_s REAL NOT NULL
);
CREATE TABLE chunks (
    rover_id TEXT NOT NULL,
    memory TEXT NOT NULL CHECK (memory IN ('stm', 'ltm')),
    cx INTEGER NOT NULL,
    cy INTEGER NOT NULL,
    cells INTEGER NOT NULL,
    {", ".join(f"{c} BLOB NOT NULL" for c in _ARRAY_COLUMNS)},
    PRIMARY KEY (rover_id, memory, cx, cy)
);
"""


_TRACKS = """
CREATE TABLE IF NOT EXISTS tracks (
    rover_id TEXT NOT NULL,
    stamp_s REAL NOT NULL,
    x_m REAL NOT NULL,
    y_m REAL NOT NULL,
    yaw_rad REAL NOT NULL,
    PRIMARY KEY (rover_id, stamp_s)
)
"""
"""Each rover's thinned camera track in its odom frame (`overview.Trajectories`). A file written
before it had the table gets it when a mapper opens it; a reader finds none in an older file."""

TrackPoint = tuple[str, float, float, float, float]
"""(rover_id, stamp_s, x_m, y_m, yaw_rad) of a track point, in the rover's odom frame."""


class StoreError(RuntimeError):
    """A map file that cannot be used: foreign, damaged, truncated or of another schema."""


@dataclass(frozen=True)
class ChunkRecord:
    """One chunk's arrays, copied out of the live map for the writer."""

    rover_id: str
    memory: str
    key: tuple[int, int]
    arrays: dict[str, bytes]
    cells: int


@dataclass(frozen=True)
class RoverRecord:
    rover_id: str
    map_T_odom: NDArray[np.float64]
    frames_fused: int
    last_stamp_s: float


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
        self._db.execute(_TRACKS)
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
               tracks: Sequence[TrackPoint] = ()) -> None:
        """Write changed chunks, rover records and new track points in one transaction
        (durable on return)."""
        rows = [(c.rover_id, c.memory, c.key[0], c.key[1], c.cells,
                 *(c.arrays[name] for name in _ARRAY_COLUMNS)) for c in chunks]
        marks = ", ".join("?" for _ in range(5 + len(_ARRAY_COLUMNS)))
        with self._transaction():
            self._db.executemany(f"INSERT OR REPLACE INTO chunks VALUES ({marks})", rows)
            self._db.executemany(
                "INSERT OR REPLACE INTO rovers VALUES (?, ?, ?, ?)",
                [(r.rover_id, np.asarray(r.map_T_odom, "<f8").tobytes(), r.frames_fused,
                  r.last_stamp_s) for r in rovers])
            if tracks:
                self._db.executemany("INSERT OR REPLACE INTO tracks VALUES (?, ?, ?, ?, ?)",
                                     tracks)

    def load_tracks(self, last: int) -> dict[str, list[tuple[float, float, float, float]]]:
        """Per rover, its newest `last` track points (stamp_s, x_m, y_m, yaw_rad), oldest
        first; none from a file written before tracks were kept."""
        known = self._db.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND "
                                 "name = 'tracks'").fetchone()
        if known is None:
            return {}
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
        for rover_id, pose, frames, last in self._db.execute("SELECT * FROM rovers"):
            rover = fleet.rover(rover_id)
            rover.map_T_odom = _array(pose, "<f8", 16, "map_T_odom").reshape(4, 4)
            rover.frames_fused, rover.last_stamp_s = int(frames), float(last)
            fleet.last_update_s = max(fleet.last_update_s, rover.last_stamp_s)
        count = 0
        for row in self._db.execute("SELECT * FROM chunks"):
            rover_id, memory, cx, cy, cells, *blobs = row
            arrays = {"direction": _array(blobs[0], dtype, cells * fleet.dim, "direction")
                      .reshape(cells, fleet.dim)}
            for name, blob in zip(SCALAR_FIELDS, blobs[1:], strict=True):
                arrays[name] = _array(blob, np.dtype(SCALAR_FIELDS[name]).newbyteorder("<"),
                                      cells, name)
            layer: CellLayer = getattr(fleet.rover(rover_id), memory)
            try:
                layer.chunks[(cx, cy)] = Chunk.from_arrays((cx, cy), fusion.chunk_cells, arrays)
            except ValueError as exc:
                raise StoreError(f"{self.path}: chunk {rover_id}/{memory}/{cx},{cy}: "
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
    """Copy out every chunk changed since the last snapshot, and every rover's record."""
    chunks: list[ChunkRecord] = []
    for rover in fleet.rovers.values():
        for memory in ("stm", "ltm"):
            layer: CellLayer = getattr(rover, memory)
            for key in layer.take_dirty():
                chunk = layer.chunks.get(key)
                if chunk is None:
                    continue
                arrays = {name: np.ascontiguousarray(a).astype(a.dtype.newbyteorder("<"))
                          .tobytes() for name, a in chunk.arrays().items()}
                chunks.append(ChunkRecord(rover.rover_id, memory, key, arrays, chunk.size))
    rovers = [RoverRecord(r.rover_id, r.map_T_odom.copy(), r.frames_fused, r.last_stamp_s)
              for r in fleet.rovers.values()]
    return chunks, rovers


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
        self._work: queue.Queue[tuple[list[ChunkRecord], list[RoverRecord],
                                      Sequence[TrackPoint]] | None] = queue.Queue(maxsize=1)
        self._thread = threading.Thread(target=self._run, name="map-writer", daemon=True)
        self._thread.start()

    def idle(self) -> bool:
        return self._idle.is_set()

    def submit(self, chunks: list[ChunkRecord], rovers: list[RoverRecord],
               tracks: Sequence[TrackPoint] = ()) -> None:
        """Hand a snapshot over; call only when `idle()`."""
        self._idle.clear()
        self._work.put((chunks, rovers, tracks))

    def flush(self, timeout_s: float = 30.0) -> bool:
        return self._idle.wait(timeout_s)

    def close(self) -> None:
        self.flush()
        self._work.put(None)
        self._thread.join(timeout=30)
        self.store.close()

    def _run(self) -> None:
        while (item := self._work.get()) is not None:
            start = time.perf_counter()
            try:
                self.store.commit(*item)
                self.commits += 1
            except sqlite3.Error:
                logger.exception("map commit failed")
                self.errors += 1
            self.commit_ms_total += (time.perf_counter() - start) * 1e3
            self._idle.set()
