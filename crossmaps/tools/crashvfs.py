"""Simulated power loss of the map file, in the style of SQLite's own crash tests.

`CrashVFS` is an apsw VFS shim over the default one. Writes go through to the real files, but
every write and truncate since a file's last xSync is remembered with the bytes it replaced. A
"power cut" first makes the VFS refuse everything (so closing the connection can neither
checkpoint nor delete the WAL), then, per file, keeps a random prefix of the unsynced operations
and undoes the rest, newest first; the `-shm` wal-index is memory, so it is dropped. What is left
on disk is what a disk that honours fsync, and nothing more, would hold after the cut.

`run_power_losses` drives the production `MapStore` (WAL, synchronous FULL, one writer, BEGIN
IMMEDIATE ... COMMIT) over this VFS: MapStore opens its connection through `sqlite3.connect`,
so for the writer that one call is redirected to apsw (which bundles SQLite 3.54.1) by
`_ApswSqlite3`, an adapter with the few `sqlite3.Connection` methods MapStore uses; store.py is
not changed. Every trial commits rounds of chunks, cuts the power at a random write (often in
the middle of a commit), then checks with Python's sqlite3 that the file passes
`PRAGMA integrity_check`, that no acknowledged commit is lost, that the recovered state is
exactly one committed round (no partial transaction), and that MapStore reopens and loads it.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import math
import random
import sqlite3
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import apsw
import numpy as np

from crossmaps.services.mapper import store as store_module
from crossmaps.services.mapper.cells import SCALAR_FIELDS
from crossmaps.services.mapper.fleet import FleetMap
from crossmaps.services.mapper.store import ChunkRecord, MapStore, RoverRecord, StoreError
from crossmaps.shared.config import MappingConfig

logger = logging.getLogger(__name__)

VFS_NAME = "crossmaps-crash"
MODEL_ID = "crash-test"
DIM = 16


class PowerCutError(OSError):
    """Raised by the VFS once the power is cut: nothing more reaches the disk."""


@dataclass
class _Op:
    offset: int
    old: bytes
    """The bytes the operation overwrote (or truncated away), to undo it."""
    old_size: int


@dataclass
class _FileState:
    path: Path
    unsynced: list[_Op] = field(default_factory=list)


class CrashVFS(apsw.VFS):
    """The default VFS with a power switch (see the module docstring)."""

    def __init__(self, name: str = VFS_NAME) -> None:
        super().__init__(name, "")
        self.name = name
        self.files: dict[str, _FileState] = {}
        self.cut = False
        self.writes_until_cut: int | None = None
        """Cut the power at this many more writes (None: only when `power_cut` is called)."""

    def xOpen(self, name: Any, flags: list[int]) -> apsw.VFSFile:
        filename = name.filename() if isinstance(name, apsw.URIFilename) else name
        return _CrashFile(self, filename, name, flags)

    def xDelete(self, filename: str, syncdir: bool) -> None:
        if self.cut:
            raise PowerCutError("power is off")
        self.files.pop(filename, None)
        super().xDelete(filename, syncdir)

    def state(self, filename: str) -> _FileState:
        return self.files.setdefault(filename, _FileState(Path(filename)))

    def power_cut(self) -> None:
        self.cut = True

    def lose_unsynced(self, rng: random.Random) -> int:
        """After `power_cut` and closing the connection: keep a random prefix of each file's
        unsynced operations, undo the rest. Returns the number of operations undone."""
        undone = 0
        for state in self.files.values():
            keep = rng.randint(0, len(state.unsynced))
            if not state.path.exists():
                continue
            with state.path.open("r+b") as f:
                for op in reversed(state.unsynced[keep:]):
                    f.seek(op.offset)
                    f.write(op.old)
                    f.truncate(max(op.old_size, 0))
                    undone += 1
            state.unsynced.clear()
        for state in self.files.values():
            shm = Path(f"{state.path}-shm")
            if str(state.path).endswith(".db") and shm.exists():
                shm.unlink()
        return undone


class _CrashFile(apsw.VFSFile):
    def __init__(self, vfs: CrashVFS, filename: str, name: Any, flags: list[int]) -> None:
        super().__init__("", name, flags)
        self._vfs = vfs
        self._state = vfs.state(filename)

    def _alive(self) -> None:
        vfs = self._vfs
        if vfs.cut:
            raise PowerCutError("power is off")
        if vfs.writes_until_cut is not None:
            vfs.writes_until_cut -= 1
            if vfs.writes_until_cut <= 0:
                vfs.cut = True
                raise PowerCutError("power cut during a write")

    def xWrite(self, data: bytes, offset: int) -> None:
        self._alive()
        size = self.xFileSize()
        old = super().xRead(len(data), offset) if offset < size else b""
        old = bytes(old[:max(0, min(len(data), size - offset))])
        self._state.unsynced.append(_Op(offset, old, size))
        super().xWrite(data, offset)

    def xTruncate(self, newsize: int) -> None:
        self._alive()
        size = self.xFileSize()
        if newsize < size:
            old = bytes(super().xRead(size - newsize, newsize))
            self._state.unsynced.append(_Op(newsize, old, size))
        super().xTruncate(newsize)

    def xSync(self, flags: int) -> None:
        if self._vfs.cut:
            raise PowerCutError("power is off")
        super().xSync(flags)
        self._state.unsynced.clear()


class _ApswConnection:
    """The `sqlite3.Connection` methods MapStore uses, over an apsw connection."""

    def __init__(self, db: apsw.Connection, synchronous: str) -> None:
        self._db = db
        self._synchronous = synchronous

    def execute(self, sql: str, params: Sequence[Any] = ()) -> apsw.Cursor:
        if sql.strip().upper().startswith("PRAGMA SYNCHRONOUS"):
            sql = f"PRAGMA synchronous={self._synchronous}"
        return self._db.cursor().execute(sql, tuple(params))

    def executemany(self, sql: str, rows: Iterable[Sequence[Any]]) -> apsw.Cursor | None:
        rows = [tuple(r) for r in rows]
        return self._db.cursor().executemany(sql, rows) if rows else None

    def executescript(self, script: str) -> None:
        for _ in self._db.cursor().execute(script):  # apsw runs statements as rows are read
            pass

    def close(self) -> None:
        with contextlib.suppress(apsw.Error, PowerCutError):
            self._db.close()


class _ApswSqlite3:
    """Stands in for the `sqlite3` module inside store.py while the writer opens."""

    DatabaseError = sqlite3.DatabaseError
    Error = sqlite3.Error

    def __init__(self, vfs: CrashVFS, synchronous: str) -> None:
        self._vfs, self._synchronous = vfs, synchronous
        self.opened: list[_ApswConnection] = []

    def connect(self, path: str | Path, **_: Any) -> _ApswConnection:
        conn = _ApswConnection(apsw.Connection(str(path), vfs=self._vfs.name),
                               self._synchronous)
        self.opened.append(conn)
        return conn


@contextlib.contextmanager
def crash_store(path: Path, vfs: CrashVFS, config: MappingConfig,
                synchronous: str = "FULL") -> Iterator[tuple[MapStore, _ApswSqlite3]]:
    """A production MapStore whose one connection runs on apsw over `vfs`. `synchronous`
    replaces the store's own setting only to show what a weaker one loses."""
    shim = _ApswSqlite3(vfs, synchronous)
    real = store_module.sqlite3
    store_module.sqlite3 = shim  # type: ignore[assignment]
    try:
        store = MapStore(path, config, DIM, MODEL_ID)
    finally:
        store_module.sqlite3 = real
    yield store, shim


# --------------------------------------------------------------------------------------------
# Trials


@dataclass
class PowerLossReport:
    trials: int
    corrupt: int
    """Trials whose file failed integrity_check, or that MapStore refused to reopen."""
    lost_acknowledged: int
    """Trials that lost a commit acknowledged before the cut."""
    partial: int
    """Trials whose recovered chunks are not exactly one committed round's."""
    cuts_mid_commit: int
    max_rounds_lost: int
    """Most commits lost in one trial, counting the one in flight at the cut (never
    acknowledged): 1 is within the budget of one commit interval plus one commit."""
    operations_undone: int


def _chunk(round_no: int, key: tuple[int, int], cells: int, dtype: str) -> ChunkRecord:
    rng = np.random.default_rng(round_no * 7919 + key[0] * 131 + key[1])
    arrays = {"direction": rng.standard_normal((cells, DIM)).astype(dtype).tobytes()}
    for name, kind in SCALAR_FIELDS.items():
        values = np.arange(cells) if name == "local" else rng.integers(0, 200, cells)
        arrays[name] = np.asarray(values, kind).astype(np.dtype(kind).newbyteorder("<")).tobytes()
    return ChunkRecord("rover0", 0, "stm", key, arrays, cells)


def _rover(round_no: int) -> RoverRecord:
    """rover0's record after `round_no` commits: one piece, one submap, at the identity."""
    eye = np.eye(4).astype("<f8").tobytes()
    return RoverRecord("rover0", np.eye(4), -math.inf, round_no, float(round_no), np.eye(4), 0.0,
                       None, float(round_no), pieces=[("rover0", 0, 0, eye, -math.inf)],
                       submaps=[("rover0", 0, 0, -math.inf, eye, -math.inf, None, None)])


def _digest(blob: bytes) -> str:
    return hashlib.blake2b(blob, digest_size=8).hexdigest()


def _read_state(path: Path) -> tuple[str, int | None, dict[tuple[int, int], str]]:
    """(integrity verdict, frames_fused of rover0, chunk key -> digest) with Python's sqlite3."""
    try:
        with contextlib.closing(sqlite3.connect(path)) as db:
            verdict = db.execute("PRAGMA integrity_check").fetchone()[0]
            if verdict != "ok":
                return verdict, None, {}
            row = db.execute("SELECT frames_fused FROM rovers WHERE rover_id='rover0'"
                             ).fetchone()
            chunks = {(cx, cy): _digest(blob) for cx, cy, blob in
                      db.execute("SELECT cx, cy, direction FROM chunks")}
    except sqlite3.DatabaseError as exc:  # the schema itself was lost or damaged
        return str(exc), None, {}
    return verdict, (row[0] if row else 0), chunks


def run_power_losses(trials: int = 30, seed: int = 0, synchronous: str = "FULL",
                     max_rounds: int = 10, cells_per_chunk: int = 512,
                     directory: str | Path | None = None) -> PowerLossReport:
    """`trials` power cuts of a fresh map file each (see the module docstring).

    A round rewrites 8 of 32 chunks (~0.3 MiB with the defaults) and records the round number as
    rover0's frames_fused, so the recovered round says which commit survived; ten rounds pass
    the WAL's automatic checkpoint (1000 pages) in about half of the trials.
    """
    rng = random.Random(seed)
    config = MappingConfig()
    dtype = config.fusion.embedding_dtype
    vfs = CrashVFS(f"{VFS_NAME}-{seed}-{rng.randrange(1 << 30)}")
    corrupt = lost = partial = mid_commit = max_lost = undone = 0
    keys = [(x, y) for x in range(8) for y in range(4)]
    with tempfile.TemporaryDirectory(prefix="crossmaps-crash-", dir=directory) as tmp:
        for trial in range(trials):
            path = Path(tmp) / f"map-{trial}.db"
            vfs.cut, vfs.writes_until_cut = False, None
            vfs.files.clear()
            rounds = rng.randint(1, max_rounds)
            history: dict[int, dict[tuple[int, int], str]] = {0: {}}
            acknowledged = 0
            with crash_store(path, vfs, config, synchronous) as (store, _):
                vfs.writes_until_cut = rng.randint(1, rounds * 120)
                state: dict[tuple[int, int], str] = {}
                for round_no in range(1, rounds + 1):
                    chunks = [_chunk(round_no, k, cells_per_chunk, dtype)
                              for k in rng.sample(keys, 8)]
                    rover = _rover(round_no)
                    state = {**state, **{c.key: _digest(c.arrays["direction"]) for c in chunks}}
                    history[round_no] = state
                    try:
                        store.commit(chunks, [rover])
                    except (apsw.Error, PowerCutError):
                        mid_commit += 1
                        break
                    acknowledged = round_no
                vfs.power_cut()
                store.close()
            attempted = max(history)
            undone += vfs.lose_unsynced(rng)
            verdict, recovered, chunks_now = _read_state(path)
            try:
                if verdict != "ok":
                    raise StoreError(f"integrity_check: {verdict}")
                with MapStore(path, config, DIM, MODEL_ID) as reopened:
                    reopened.load_into(FleetMap(config, DIM))
            except StoreError as exc:
                corrupt += 1
                logger.warning("trial %d: %s", trial, exc)
                continue
            recovered = recovered or 0
            lost += recovered < acknowledged
            max_lost = max(max_lost, attempted - recovered)
            partial += chunks_now != history.get(recovered)
    return PowerLossReport(trials=trials, corrupt=corrupt, lost_acknowledged=lost,
                           partial=partial, cuts_mid_commit=mid_commit,
                           max_rounds_lost=max_lost, operations_undone=undone)
