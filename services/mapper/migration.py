"""Cells that a correction moves across a shard border migrate to the shard that owns them now.

A shard fuses the points that land in its regions, placed by the map <- odom of the piece they
fuse into (`sharding.py`). A correction re-places a piece, and the piece's cells go with it:
some may now lie in another shard's region. Every shard sees every correction, so every shard
knows every piece's transform, and the rule is a local one: after a correction, each shard
takes out of its placed layers the cells that now lie outside its regions (`take_unowned`)
and sends them, with their full per-cell state (a chunk row: direction, norm, weights, count,
viewpoints, passes, height, stamps), to each region's owner (`wire.CellMigration`).

The hand-over, with no coordinator of our own (Zenoh gets to the owner's queryable):

1. the sender takes the cells out of its layers and keeps them in its outbox; its next commit
   deletes them from its chunks and writes the outbox in one transaction, so its file always
   holds them, in the layers or in the outbox;
2. the receiver applies a migration it does not hold yet under the same placement of the
   layer (`apply`), commits the cells with the migration's id, and acknowledges
   (`wire.MigrationAck`); an id it holds already is acknowledged as a duplicate, never
   applied twice;
3. on the acknowledgement the sender lets the outbox entry go (its next commit deletes it). A
   sender that dies before the acknowledgement restores its outbox from its file and sends
   it again, under the same id.

Until then the sender names the regions it is handing over in its answers (the query service
flags them, `handover_regions`). A receiver that has not applied the correction yet refuses
(`pose`) and is asked again: it cannot place the cells. Received cells go into the receiver's
layer of the same piece verbatim (a cell it does not hold: its state exactly as the sender
had it, so the split map is the one map's); a cell it holds already (it fused a frame there
before the migration came) takes the two accumulations added, as overlapping layers compose
(`fleet.merge_layer`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
import threading
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from crossmaps.services.mapper.cells import SCALAR_FIELDS, CellLayer, Chunk
from crossmaps.services.mapper.fleet import IDENTITY, FleetMap, merge_layer
from crossmaps.services.mapper.scoring import place_cells
from crossmaps.shared import wire
from crossmaps.shared.shards import Ownership

logger = logging.getLogger(__name__)

STATE_FIELDS = tuple(name for name, _ in wire.MIGRATED_STATE)
assert set(STATE_FIELDS) == set(SCALAR_FIELDS) - {"local"}, "wire.MIGRATED_STATE is stale"


@dataclass(frozen=True)
class LayerRef:
    """Which layer of a rover, named as every shard names it: a piece by its start (pieces
    are consecutive spans of sensor time; -inf for a rover's first), or its settled layers."""

    rover_id: str
    memory: str
    settled: bool
    piece_start_s: float


@dataclass
class Outgoing:
    """Cells of one layer taken out for one owner (several messages when many)."""

    ref: LayerRef
    receiver: str
    map_T_layer: NDArray[np.float64]
    cells: NDArray[np.int64]
    """(n, 2) layer cells."""
    arrays: dict[str, NDArray[np.generic]]
    """Their chunk rows (`Chunk.arrays` without `local`)."""


def layers_of(fleet: FleetMap) -> Iterable[tuple[LayerRef, CellLayer, NDArray[np.float64] | None]]:
    """Every layer of the map with its name and placement."""
    for rover in fleet.rovers.values():
        track = rover.track
        assert track.settled is not None
        for memory in ("stm", "ltm"):
            for piece in track.pieces:
                yield (LayerRef(rover.rover_id, memory, False, piece.start_s),
                       piece.layers[memory], piece.map_T_odom)
            yield (LayerRef(rover.rover_id, memory, True, -math.inf), track.settled[memory],
                   track.settled_T)


def find_layer(fleet: FleetMap, ref: LayerRef
               ) -> tuple[CellLayer, NDArray[np.float64] | None] | None:
    """The layer a migration names, with its placement (None: no such rover or piece)."""
    rover = fleet.rovers.get(ref.rover_id)
    if rover is None:
        return None
    track = rover.track
    assert track.settled is not None
    if ref.settled:
        return track.settled[ref.memory], track.settled_T
    for piece in track.pieces:
        if piece.start_s == ref.piece_start_s:
            return piece.layers[ref.memory], piece.map_T_odom
    return None


def take_unowned(fleet: FleetMap, ownership: Ownership, shard_id: str,
                 owners: Ownership | None = None) -> list[Outgoing]:
    """Remove from every placed layer the cells that, placed in the map, lie outside the
    regions `shard_id` owns, and return them by layer and by their owner in `owners` (the
    same ownership by default; a shard's hand-over gives the configured one, so that what a
    gone shard's regions receive waits for that shard). An unplaced rover's layers
    are kept whole (every shard keeps them). The kept cells keep their slots' order and their
    chunks' places (a chunk left with none goes), and the chunks are marked dirty, so the map
    file loses the taken cells at the next commit."""
    res = fleet.config.fusion.resolution_m
    out: list[Outgoing] = []
    for ref, layer, pose in layers_of(fleet):
        if pose is None or not layer.chunks:
            continue
        taken: dict[str, list[tuple[NDArray[np.int64], dict[str, NDArray[np.generic]]]]] = {}
        changed = []
        for key, chunk in list(layer.chunks.items()):
            if chunk.size == 0:
                continue
            cells = chunk.cells()
            placed = place_cells(cells, res, pose)
            keep = ownership.mask(placed, shard_id)
            if bool(keep.all()):
                continue
            arrays = chunk.arrays()
            gone = ~keep
            to = owners_of(owners or ownership, placed[gone])
            rows = {name: a[gone] for name, a in arrays.items() if name != "local"}
            for owner in sorted(set(to)):
                pick = np.array([o == owner for o in to], bool)
                taken.setdefault(owner, []).append(
                    (cells[gone][pick], {name: a[pick] for name, a in rows.items()}))
            if not keep.any():  # the row goes from the map file with it
                del layer.chunks[key]
            else:
                layer.chunks[key] = Chunk.from_arrays(
                    key, layer.chunk_cells, {name: a[keep] for name, a in arrays.items()})
            changed.append(key)
        if changed:
            layer.mark_dirty(changed)
        for owner, parts in taken.items():
            out.append(Outgoing(ref, owner, np.array(pose, np.float64),
                                np.concatenate([c for c, _ in parts]),
                                {name: np.concatenate([a[name] for _, a in parts])
                                 for name in parts[0][1]}))
    return out


def owners_of(ownership: Ownership, cells: NDArray[np.int64]) -> list[str]:
    """The owner of each map cell's region."""
    regions = ownership.regions_of(cells)
    unique, inverse = np.unique(regions, axis=0, return_inverse=True)
    owners = [ownership.owner((int(r[0]), int(r[1]))) for r in unique]
    return [owners[i] for i in inverse.reshape(-1).tolist()]


def messages(sender: str, outgoing: Outgoing) -> list[wire.CellMigration]:
    """One layer's cells for one owner as migrations of at most `MAX_MIGRATION_CELLS`, each
    named by its content (sender, layer, cells and state): the same cells give the same id."""
    ref = outgoing.ref
    out = []
    step = wire.MAX_MIGRATION_CELLS
    for start in range(0, outgoing.cells.shape[0], step):
        part = slice(start, start + step)
        message = wire.CellMigration.build(
            migration_id="pending", sender=sender, receiver=outgoing.receiver,
            rover_id=ref.rover_id, memory=ref.memory, settled=ref.settled,
            piece_start_s=None if ref.settled or not math.isfinite(ref.piece_start_s)
            else ref.piece_start_s, map_T_layer=outgoing.map_T_layer,
            cells=outgoing.cells[part], arrays={k: v[part] for k, v in outgoing.arrays.items()})
        digest = hashlib.blake2b(wire.encode(message), digest_size=12).hexdigest()
        out.append(dataclasses.replace(message, migration_id=f"{sender}-{digest}"))
    return out


def ref_of(message: wire.CellMigration) -> LayerRef:
    start = -math.inf if message.settled or message.piece_start_s is None else \
        message.piece_start_s
    return LayerRef(message.rover_id, message.memory, message.settled, start)


def apply(fleet: FleetMap, message: wire.CellMigration) -> str | None:
    """Put a migration's cells into the receiver's layer of the same piece; returns None, or
    why it cannot (`MigrationAck.reason`: ``layer``, ``pose``, ``shape``), leaving the map
    unchanged. A cell the layer does not hold goes in verbatim (its row appended to its
    chunk); one it holds takes both accumulations (`merge_layer`, under the identity)."""
    found = find_layer(fleet, ref_of(message))
    if found is None:
        return "layer"
    layer, pose = found
    if pose is None or not np.array_equal(pose, message.map_T_layer_matrix()):
        return "pose"
    if message.dim != layer.dim or np.dtype(message.dtype) != np.dtype(layer.dtype):
        return "shape"
    n = layer.chunk_cells
    cells = message.cells_array()
    rows = {"direction": message.direction_array(), **message.state_arrays()}
    if message.dtype == "int8":
        rows["code_scale"] = message.code_scale_array()
    keys = np.floor_divide(cells, n)
    local = ((cells[:, 0] - keys[:, 0] * n) + (cells[:, 1] - keys[:, 1] * n) * n).astype(
        np.int32)
    packed = keys[:, 0] * (1 << 32) + (keys[:, 1] & 0xFFFFFFFF)
    held_rows: list[NDArray[np.int64]] = []
    changed = []
    for value in np.unique(packed).tolist():
        pick = np.flatnonzero(packed == value)
        key = (int(keys[pick[0], 0]), int(keys[pick[0], 1]))
        chunk = layer.chunks.get(key)
        if chunk is not None:
            held = chunk.lookup(local[pick]) >= 0
            held_rows.append(pick[held])
            pick = pick[~held]
            if pick.size == 0:
                continue
        new = {name: a[pick] for name, a in rows.items()}
        new["local"] = local[pick]
        if chunk is not None and chunk.size:
            old = chunk.arrays()
            new = {name: np.concatenate([old[name], new[name]]) for name in old}
        layer.chunks[key] = Chunk.from_arrays(key, n, new)
        changed.append(key)
    if changed:
        layer.mark_dirty(changed)
    both = np.concatenate(held_rows) if held_rows else np.zeros(0, np.int64)
    if both.size:
        merge_rows(fleet, layer, message.memory == "stm", cells[both],
                   {name: a[both] for name, a in rows.items()})
    return None


def merge_rows(fleet: FleetMap, layer: CellLayer, decays: bool, cells: NDArray[np.int64],
               rows: dict[str, NDArray[np.generic]]) -> None:
    """Add migrated cells' accumulations to the cells the layer holds there already."""
    n = layer.chunk_cells
    incoming = CellLayer(layer.dim, layer.resolution_m, n, layer.dtype)
    keys = np.floor_divide(cells, n)
    local = ((cells[:, 0] - keys[:, 0] * n) + (cells[:, 1] - keys[:, 1] * n) * n).astype(
        np.int32)
    for key in {(int(k[0]), int(k[1])) for k in keys.tolist()}:
        pick = np.flatnonzero((keys[:, 0] == key[0]) & (keys[:, 1] == key[1]))
        incoming.chunks[key] = Chunk.from_arrays(
            key, n, {**{name: a[pick] for name, a in rows.items()}, "local": local[pick]})
    merge_layer(layer, incoming, IDENTITY, decays, fleet.config.fusion)
    for key, chunk in incoming.chunks.items():  # merge_layer leaves heights as they were
        into = layer.chunks[key]
        slots = into.lookup(chunk.local[:chunk.size])
        into.top_m[slots] = np.maximum(into.top_m[slots], chunk.top_m[:chunk.size])


@dataclass
class _Sent:
    """An outbox entry: the encoded migration (kept once: a big hand-over holds its cells'
    rows here until acknowledged) and what the outbox needs to know of it."""

    receiver: str
    count: int
    payload: bytes
    regions: frozenset[tuple[int, int]]
    durable: bool = False
    """In this shard's map file (or it has none): it may be sent."""


@dataclass
class MigrationRecords:
    """What a commit writes of the hand-over: outbox entries new (id, receiver, payload) and
    done (ids), and migrations applied here (id, sender, cells)."""

    outbox: list[tuple[str, str, bytes]] = field(default_factory=list)
    done: list[str] = field(default_factory=list)
    applied: list[tuple[str, str, int]] = field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.outbox or self.done or self.applied)


class Migrations:
    """One shard's two sides of the hand-over: its outbox (sent, not acknowledged) and the ids
    it has applied. Thread-safe: the fusion thread hands over, Zenoh's threads receive and
    acknowledge, the writer's snapshot takes what is unsaved."""

    def __init__(self, shard_id: str) -> None:
        self.shard_id = shard_id
        self._outbox: OrderedDict[str, _Sent] = OrderedDict()
        self._applied: set[str] = set()
        self._unsaved = MigrationRecords()
        self._lock = threading.Lock()
        self.cells_out = 0
        """Cells taken out and sent (acknowledged)."""
        self.cells_in = 0
        """Cells received and applied."""
        self.duplicates = 0
        """Migrations received again after being applied (not applied twice)."""
        self.refused = 0
        """Migrations this shard refused (not placeable here yet)."""
        self.refusals = 0
        """Refusals of this shard's migrations by their receivers (asked again later)."""

    # -- sender --------------------------------------------------------------------------

    def hand_over(self, fleet: FleetMap, ownership: Ownership, resolution_m: float,
                  home: Ownership | None = None) -> list[wire.CellMigration]:
        """Take out the cells outside this shard's regions in `ownership` (the caller holds
        the map lock), each for its owner in `home` (`ownership` by default), and keep them
        in the outbox; returns the migrations to send."""
        out = []
        for outgoing in take_unowned(fleet, ownership, self.shard_id, home):
            regions = frozenset(
                (int(r[0]), int(r[1])) for r in np.unique(ownership.regions_of(
                    place_cells(outgoing.cells, resolution_m, outgoing.map_T_layer)), axis=0))
            for message in messages(self.shard_id, outgoing):
                out.append(message)
                payload = wire.encode(message)
                with self._lock:
                    self._outbox[message.migration_id] = _Sent(
                        message.receiver, message.count, payload, regions)
                    self._unsaved.outbox.append((message.migration_id, message.receiver,
                                                 payload))
        if out:
            logger.info("shard %s: handing over %d cells in %d migrations", self.shard_id,
                        sum(m.count for m in out), len(out))
        return out

    def pending(self) -> list[wire.CellMigration]:
        """The outbox: taken out and not acknowledged (decoded)."""
        with self._lock:
            payloads = [sent.payload for sent in self._outbox.values()]
        return [wire.decode(p, wire.CellMigration) for p in payloads]

    def sendable(self) -> list[tuple[str, str, bytes]]:
        """(id, receiver, encoded migration) of the outbox entries committed here
        (`committed`): to send, or send again. One sent before its sender's file held it
        could be restored into the sender's layers after a crash and so be held twice."""
        with self._lock:
            return [(m, sent.receiver, sent.payload) for m, sent in self._outbox.items()
                    if sent.durable]

    def committed(self, records: MigrationRecords, ok: bool) -> None:
        """A commit of `records` (`take_unsaved`) is durable (`ok`), or failed: its records
        are taken again by the next commit."""
        with self._lock:
            if not ok:
                unsaved, self._unsaved = self._unsaved, records
                self._unsaved.outbox += unsaved.outbox
                self._unsaved.done += unsaved.done
                self._unsaved.applied += unsaved.applied
                return
            for migration_id, _, _ in records.outbox:
                if migration_id in self._outbox:
                    self._outbox[migration_id].durable = True

    def acknowledged(self, ack: wire.MigrationAck) -> bool:
        """The receiver's answer: applied or duplicate lets the entry go (the next commit
        deletes it); refused keeps it. Returns whether it went."""
        with self._lock:
            sent = self._outbox.get(ack.migration_id)
            if sent is None or ack.receiver != sent.receiver:
                return False
            if ack.status == "refused":
                self.refusals += 1
                return False
            del self._outbox[ack.migration_id]
            self._unsaved.done.append(ack.migration_id)
            self.cells_out += sent.count
            return True

    def handover_regions(self) -> list[tuple[int, int]]:
        """The regions of the cells in the outbox (sorted)."""
        with self._lock:
            return sorted(set().union(*(s.regions for s in self._outbox.values())))

    def restore(self, outbox: list[tuple[str, bytes]], applied: Iterable[str],
                ownership: Ownership, resolution_m: float) -> None:
        """A restarted shard's outbox and applied ids from its map file."""
        with self._lock:
            self._applied.update(applied)
            for migration_id, payload in outbox:
                message = wire.decode(payload, wire.CellMigration)
                regions = frozenset((int(r[0]), int(r[1])) for r in np.unique(
                    ownership.regions_of(place_cells(message.cells_array(), resolution_m,
                                                     message.map_T_layer_matrix())), axis=0))
                self._outbox[migration_id] = _Sent(message.receiver, message.count, payload,
                                                   regions, durable=True)

    # -- receiver ------------------------------------------------------------------------

    def receive(self, fleet: FleetMap | None, message: wire.CellMigration) -> wire.MigrationAck:
        """Apply a migration sent here (the caller holds the map lock); the acknowledgement
        may be sent only once the next commit is durable (`take_unsaved`, then commit)."""
        def ack(status: str, reason: str | None = None) -> wire.MigrationAck:
            return wire.MigrationAck(migration_id=message.migration_id,
                                     receiver=self.shard_id, status=status,
                                     cells=message.count, reason=reason)

        if message.receiver != self.shard_id:
            self.refused += 1
            return ack("refused", "receiver")
        with self._lock:
            if message.migration_id in self._applied:
                self.duplicates += 1
                return ack("duplicate")
        if fleet is None:
            self.refused += 1
            return ack("refused", "no_map")
        reason = apply(fleet, message)
        if reason is not None:
            self.refused += 1
            return ack("refused", reason)
        with self._lock:
            self._applied.add(message.migration_id)
            self._unsaved.applied.append((message.migration_id, message.sender, message.count))
            self.cells_in += message.count
        return ack("applied")

    def take_unsaved(self) -> MigrationRecords:
        """What the next commit writes (with the chunks it changed)."""
        with self._lock:
            out, self._unsaved = self._unsaved, MigrationRecords()
            return out

    def counters(self) -> dict[str, int]:
        with self._lock:
            outbox = len(self._outbox)
        return {"shard.migrated_cells_out": self.cells_out,
                "shard.migrated_cells_in": self.cells_in,
                "shard.migrations_duplicate": self.duplicates,
                "shard.migrations_refused": self.refused,
                "shard.migrations_refused_there": self.refusals,
                "migrations_pending": outbox}
