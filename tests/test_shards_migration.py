"""Cells that corrections move across shard borders migrate to their new owner (in process,
through the wire codec and each shard's map file): the drifting square's stream, with its
loop closures' trajectory corrections, into one map and into three shards gives the same
answers (issue 21 item 6)."""

from __future__ import annotations

import numpy as np
import pytest

from crossmaps.services.encoder.oracle import LabelOracleEmbedder
from crossmaps.services.mapper import migration, scoring
from crossmaps.services.mapper.fleet import FleetMap
from crossmaps.services.mapper.sharding import MapperShard
from crossmaps.services.mapper.store import MapStore, snapshot_dirty
from crossmaps.shared import wire
from crossmaps.shared.shards import Ownership, ShardConfig
from tests.helpers import small_config
from tests.test_sharding import InProcessFanOut, drifting_square

SHARDS = ("a", "b", "c")
FRAMES = 100
"""25 s of the drifting square: loop closures at 8, 16 and 24 s re-anchor its submaps."""


@pytest.fixture(scope="module")
def stream():
    """The projected frames, with each loop closure's trajectory before the frame it comes
    with."""
    config, dim, frames = drifting_square(FRAMES)
    texts = list(LabelOracleEmbedder().embed_text(["a sofa", "a bookshelf", "a plant",
                                                   "the floor"]))
    return config, dim, [(p, pose, trajectory, stamp) for stamp, p, pose, trajectory
                         in frames], texts


class Split:
    """Three shards of regions of one 8-cell chunk (0.8 m: the corrections carry cells over
    many borders), each with its map file."""

    def __init__(self, config, dim, tmp_path, migrate: bool = True) -> None:
        self.config, self.dim, self.tmp_path, self.migrate = config, dim, tmp_path, migrate
        self.shard_config = ShardConfig(shard_ids=SHARDS, region_chunks=1)
        self.shards = {s: (MapperShard(s, self.shard_config, config), FleetMap(config, dim))
                       for s in SHARDS}
        self.stores = {s: MapStore(tmp_path / f"{s}.sqlite", config, dim, "oracle")
                       for s in SHARDS}
        self.sent = 0

    def commit(self, shard_id: str) -> None:
        shard, fleet = self.shards[shard_id]
        records = shard.migrations.take_unsaved()
        self.stores[shard_id].commit(*snapshot_dirty(fleet), migrations=records)
        shard.migrations.committed(records, True)

    def frame(self, projected, pose) -> None:
        for shard, fleet in self.shards.values():
            fleet.integrate_projected("r", projected, pose, shard.select)

    def correct(self, trajectory, stamp_s) -> list[wire.CellMigration]:
        """Every shard applies the correction, hands over what left its regions and commits
        (the cells leave its chunks and enter its outbox in one transaction)."""
        out = []
        for shard_id, (shard, fleet) in self.shards.items():
            fleet.correct_trajectory("r", [s for s, _ in trajectory],
                                     [p for _, p in trajectory], stamp_s)
            mine = shard.hand_over(fleet) if self.migrate else []
            assert not shard.migrations.sendable()  # not before its file holds the outbox
            self.commit(shard_id)
            assert [m for m, _, _ in shard.migrations.sendable()] == \
                [m.migration_id for m in mine]
            out += mine
        return out

    def deliver(self, message: wire.CellMigration) -> wire.MigrationAck:
        """Over the codec to the receiver, which applies and commits before it answers; the
        sender lets go on the answer and commits."""
        message = wire.decode(wire.encode(message), wire.CellMigration)
        shard, fleet = self.shards[message.receiver]
        ack = shard.receive(fleet, message)
        self.commit(message.receiver)
        ack = wire.decode(wire.encode(ack), wire.MigrationAck)
        self.shards[message.sender][0].migrations.acknowledged(ack)
        self.commit(message.sender)
        self.sent += ack.status == "applied"
        return ack

    def restart(self, shard_id: str) -> None:
        """The shard's process dies (nothing unsaved survives) and comes back from its file."""
        self.stores[shard_id].close()
        store = self.stores[shard_id] = MapStore(self.tmp_path / f"{shard_id}.sqlite",
                                                 self.config, self.dim, "oracle")
        fleet = FleetMap(self.config, self.dim)
        store.load_into(fleet)
        shard = MapperShard(shard_id, self.shard_config, self.config)
        outbox, applied = store.load_migrations()
        shard.migrations.restore(outbox, applied, shard.ownership(),
                                 self.config.fusion.resolution_m)
        self.shards[shard_id] = (shard, fleet)

    def fanout(self) -> InProcessFanOut:
        return InProcessFanOut(self.shards, self.shard_config, self.config.fusion.chunk_cells,
                               self.config.fusion.resolution_m)

    def close(self) -> None:
        for store in self.stores.values():
            store.close()


def _assert_answers_equal(one: FleetMap, split: Split, texts) -> int:
    """Targets equal (their places; their scores within float32 rounding: a cell's
    accumulations sum in another order where a shard's chunk holds it in another slot),
    cells scored equal, heatmaps within float tolerance; returns the targets compared."""
    fanout = split.fanout()
    compared = 0
    for memory in ("stm", "ltm", "fused"):
        for text in texts:
            expected = one.query(text, memory, 5, None)
            request = wire.TextQueryRequest(text="x", memory=memory, top_k=5,
                                            include_heatmap=True)
            answer = fanout.ask(None, text, request, 5.0)
            assert not answer.partial and not answer.handover_regions
            got = [(t.x_m, t.y_m) for t in answer.reply.targets]
            want = [(t.x_m, t.y_m) for t in expected.targets]
            assert got == want, memory  # the same places; their values within float32
            for mine, theirs in zip(answer.reply.targets, expected.targets, strict=True):
                assert (mine.score, mine.confidence) == pytest.approx(
                    (theirs.score, theirs.confidence), rel=1e-6, abs=1e-7)
            compared += len(want)
            assert answer.reply.cells_scored == len(expected.scores)
            if len(expected.scores):
                raster = scoring.heatmap(expected.scores)
                assert answer.reply.heatmap.origin_m == raster.origin_m
                np.testing.assert_allclose(answer.reply.heatmap.array(), raster.values,
                                           rtol=1e-6, atol=1e-7)
    assert fanout.candidates_not_theirs == 0
    return compared


def _owned_elsewhere(split: Split) -> int:
    """Cells the shards hold outside their regions (placed layers)."""
    ownership = Ownership.from_config(split.shard_config, split.config.fusion.chunk_cells)
    res = split.config.fusion.resolution_m
    held = 0
    for shard_id, (_, fleet) in split.shards.items():
        for _, layer, pose in migration.layers_of(fleet):
            for chunk in layer:
                if pose is not None and chunk.size:
                    cells = scoring.place_cells(chunk.cells(), res, pose)
                    held += int((~ownership.mask(cells, shard_id)).sum())
    return held


def test_cells_moved_across_borders_migrate_and_the_split_map_answers_as_the_one(
        stream, tmp_path):
    """Each loop closure re-anchors submaps and carries cells over borders; each shard hands
    over what left its regions, the owners apply and commit, and from then on the three
    shards answer as the one map: the same targets, cells scored and heatmaps. Before the
    acknowledgements the answers name the regions in hand-over; without migration, the
    moved cells are answered by no one."""
    config, dim, frames, texts = stream
    one = FleetMap(config, dim)
    for name in "ms":
        (tmp_path / name).mkdir()
    split = Split(config, dim, tmp_path / "m")
    still = Split(config, dim, tmp_path / "s", migrate=False)
    corrections = migrated = 0
    for projected, pose, trajectory, stamp in frames:
        if trajectory is not None:
            one.correct_trajectory("r", [s for s, _ in trajectory], [p for _, p in trajectory],
                                   stamp)
            outbox = split.correct(trajectory, stamp)
            still.correct(trajectory, stamp)
            corrections += 1
            assert outbox and _owned_elsewhere(split) == 0
            flagged = split.fanout().ask(None, texts[0], wire.TextQueryRequest(
                text="x", memory="stm", top_k=5), 5.0)
            assert flagged.handover_regions and set(flagged.handover_regions) == set().union(
                *(s.migrations.handover_regions() for s, _ in split.shards.values()))
            for message in outbox:
                assert split.deliver(message).status == "applied"
                migrated += message.count
            assert not any(s.migrations.pending() for s, _ in split.shards.values())
        one.integrate_projected("r", projected, pose)
        split.frame(projected, pose)
        still.frame(projected, pose)
    assert corrections == 3 and migrated > 0
    for memory in ("stm", "ltm"):
        assert sum(f.cell_counts()[memory] for _, f in split.shards.values()) == \
            one.cell_counts()[memory]
    assert _assert_answers_equal(one, split, texts) >= 10
    counters = [s.counters() for s, _ in split.shards.values()]
    assert sum(c["shard.migrated_cells_out"] for c in counters) == migrated == \
        sum(c["shard.migrated_cells_in"] for c in counters)
    # The control: without migration the moved cells are held where no one answers for them.
    assert _owned_elsewhere(still) > 0
    request = wire.TextQueryRequest(text="x", memory="stm", top_k=5)
    assert still.fanout().ask(None, texts[0], request, 5.0).reply.cells_scored < \
        len(one.scores(texts[0], "stm"))
    split.close()
    still.close()


def test_a_sender_that_dies_before_the_ack_sends_again_and_nothing_counts_twice(
        stream, tmp_path):
    """At the first loop closure every shard hands over and commits. The first migration is
    applied and committed by its receiver, but its sender dies before the acknowledgement;
    the others never leave. Restarted from their files, the senders send their whole outboxes
    again, under the same ids: the one already applied is acknowledged as a duplicate (not
    applied twice), the rest are applied. Then the split map answers as the one map, and
    every shard's file holds what it holds in memory."""
    config, dim, frames, texts = stream
    one = FleetMap(config, dim)
    split = Split(config, dim, tmp_path)
    first = True
    for projected, pose, trajectory, stamp in frames[:70]:
        if trajectory is not None:
            one.correct_trajectory("r", [s for s, _ in trajectory], [p for _, p in trajectory],
                                   stamp)
            outbox = split.correct(trajectory, stamp)
            if first:
                first = False
                head = wire.decode(wire.encode(outbox[0]), wire.CellMigration)
                receiver, fleet = split.shards[head.receiver]
                assert receiver.receive(fleet, head).status == "applied"
                split.commit(head.receiver)  # the ack is lost: its sender dies now
                for sender in sorted({m.sender for m in outbox}):
                    split.restart(sender)
                again = [m for s, _ in split.shards.values() for m in s.migrations.pending()]
                assert sorted(m.migration_id for m in again) == \
                    sorted(m.migration_id for m in outbox)
                statuses = [split.deliver(m).status for m in again]
                assert statuses.count("duplicate") == 1 and \
                    statuses.count("applied") == len(outbox) - 1
                assert sum(s.migrations.duplicates for s, _ in split.shards.values()) == 1
            else:
                for message in outbox:
                    assert split.deliver(message).status == "applied"
        one.integrate_projected("r", projected, pose)
        split.frame(projected, pose)
    assert not any(s.migrations.pending() for s, _ in split.shards.values())
    _assert_answers_equal(one, split, texts)
    for shard_id in SHARDS:
        split.commit(shard_id)
        split.restart(shard_id)
        assert not split.shards[shard_id][0].migrations.pending()
    _assert_answers_equal(one, split, texts)
    split.close()


def test_a_receiver_without_the_correction_refuses_and_takes_the_cells_once_it_has_it(
        stream, tmp_path):
    """A migration that reaches a shard before the correction that moved the cells (Zenoh
    does not order a correction's subscribers with another shard's get) is refused as
    ``pose``, the map unchanged, and the sender keeps it; once the receiver has applied the
    correction it takes it. A cell the receiver fused since is merged, not replaced."""
    config, dim, frames, _ = stream
    (tmp_path / "2").mkdir()
    split = Split(config, dim, tmp_path)
    at = next(i for i, f in enumerate(frames) if f[2] is not None)
    for projected, pose, _, _ in frames[:at]:
        split.frame(projected, pose)
    trajectory, stamp = frames[at][2], frames[at][3]
    sender, fleet = split.shards["a"]
    fleet.correct_trajectory("r", [s for s, _ in trajectory], [p for _, p in trajectory], stamp)
    outbox = sender.hand_over(fleet)
    assert outbox
    message = outbox[0]
    split2 = Split(config, dim, tmp_path / "2")
    for projected, pose, _, _ in frames[:at]:
        split2.frame(projected, pose)
    receiver, theirs = split2.shards[message.receiver]
    counts = theirs.cell_counts()
    ack = receiver.receive(theirs, message)
    assert (ack.status, ack.reason) == ("refused", "pose") and theirs.cell_counts() == counts
    assert not sender.migrations.acknowledged(ack) and sender.migrations.pending()
    theirs.correct_trajectory("r", [s for s, _ in trajectory], [p for _, p in trajectory],
                              stamp)
    assert receiver.receive(theirs, message).status == "applied"
    assert receiver.receive(theirs, message).status == "duplicate"
    split.close()
    split2.close()


def test_a_cell_the_receiver_holds_already_takes_both_accumulations(stream) -> None:
    """Merging by hand: a cell held by the receiver (fused there before the migration came)
    and the same cell migrated add their weights and counts, as two layers compose."""
    config, dim, frames, _ = stream
    fleet = FleetMap(config, dim)
    for projected, pose, _, _ in frames[:3]:
        fleet.integrate_projected("r", projected, pose)
    layer = fleet.rovers["r"].stm
    chunk = next(c for c in layer if c.size)
    cell = chunk.cells()[:1]
    row = {name: a[:1].copy() for name, a in chunk.arrays().items() if name != "local"}
    weight, count = float(chunk.weight[0]), int(chunk.count[0])
    row["top_m"] = np.array([chunk.top_m[0] + 1.0], np.float16)  # the migrated one stands taller
    ref = migration.LayerRef("r", "stm", False, fleet.rovers["r"].track.live.start_s)
    message = migration.messages("b", migration.Outgoing(
        ref, "a", np.eye(4), cell, row))[0]
    assert migration.apply(fleet, message) is None
    merged = layer.chunks[chunk.key]
    slot = int(merged.lookup(np.array([merged.local[0]]))[0])
    assert merged.weight[slot] == pytest.approx(2 * weight)
    assert int(merged.count[slot]) == 2 * count
    assert merged.top_m[slot] == row["top_m"][0]


def test_a_migration_that_cannot_be_right_is_refused_on_the_wire() -> None:
    """Bytes that do not match the count, a value that is not finite, a cell twice, a shard
    migrating to itself: refused with their reasons, never applied."""
    rows = {"direction": np.eye(2, dtype=np.float32),
            **{name: np.ones(2, kind) for name, kind in wire.MIGRATED_STATE}}
    base = dict(migration_id="a-1", sender="a", receiver="b", rover_id="r", memory="stm",
                settled=False, piece_start_s=None, map_T_layer=np.eye(4),
                cells=np.array([[0, 0], [1, 0]]), arrays=rows)
    good = wire.CellMigration.build(**base)
    assert wire.decode(wire.encode(good), wire.CellMigration) == good
    np.testing.assert_array_equal(good.state_arrays()["count"], [1, 1])
    for change, reason in (({"sender": "b"}, "fields"),
                           ({"cells": np.array([[0, 0], [0, 0]])}, "fields"),
                           ({"arrays": {**rows, "weight": np.array([1.0, np.inf], "<f4")}},
                            "range")):
        with pytest.raises(wire.WireError) as refused:
            wire.CellMigration.build(**{**base, **change})
        assert refused.value.reason == reason, change
    payload = wire.encode(good).replace(good.state, good.state[:-1] + b"\x00\x00")
    with pytest.raises(wire.WireError) as short:
        wire.decode(payload, wire.CellMigration)
    assert short.value.reason in ("shape", "msgpack")
    shard = MapperShard("c", ShardConfig(shard_ids=SHARDS), small_config())
    ack = shard.receive(None, good)  # addressed to b
    assert (ack.status, ack.reason) == ("refused", "receiver")


def test_cells_moved_into_a_gone_shards_regions_wait_for_it(stream, tmp_path) -> None:
    """c's token is gone, so a holds some of c's regions as their taker: a correction's
    cells that land in c's home regions are addressed to c (they wait in a's outbox, flagged,
    until c is back), not to the shard that took the region, which drops what it holds there
    on c's return; those landing in a's own or taken regions stay with a."""
    from crossmaps.shared.shards import Membership

    config, dim, frames, _ = stream
    members = Membership(SHARDS, 2.0, own="a", clock=lambda: 0.0)
    for shard_id in SHARDS:
        members.present(shard_id)
    members.gone("c")
    shard_config = ShardConfig(shard_ids=SHARDS, region_chunks=1)
    shard, fleet = MapperShard("a", shard_config, config, members), FleetMap(config, dim)
    at = next(i for i, f in enumerate(frames) if f[2] is not None)
    for projected, pose, _, _ in frames[:at]:
        shard.follow(fleet)
        fleet.integrate_projected("r", projected, pose, shard.select)
    trajectory, stamp = frames[at][2], frames[at][3]
    fleet.correct_trajectory("r", [s for s, _ in trajectory], [p for _, p in trajectory], stamp)
    outbox = shard.hand_over(fleet)
    home = Ownership.from_config(shard_config, config.fusion.chunk_cells)
    live = shard.ownership()
    res = config.fusion.resolution_m
    for message in outbox:
        cells = scoring.place_cells(message.cells_array(), res, message.map_T_layer_matrix())
        assert set(migration.owners_of(home, cells)) == {message.receiver}
        assert not live.mask(cells, "a").any()
    assert {m.receiver for m in outbox} == {"b", "c"}
    assert set(shard.migrations.handover_regions()) >= {
        tuple(r) for m in outbox if m.receiver == "c" for r in home.regions_of(
            scoring.place_cells(m.cells_array(), res, m.map_T_layer_matrix())).tolist()}


def test_a_failed_commit_gives_its_records_to_the_next() -> None:
    """The writer could not commit the hand-over's records: the next commit takes them, with
    what came since, and nothing of the outbox counts as durable (sendable) meanwhile."""
    records = migration.MigrationRecords(outbox=[("a-1", "b", b"x")], done=["a-0"],
                                         applied=[("c-1", "c", 3)])
    later = migration.Migrations("a")
    later._unsaved.done.append("a-2")
    later.committed(records, False)
    again = later.take_unsaved()
    assert (again.outbox, again.done, again.applied) == (
        [("a-1", "b", b"x")], ["a-0", "a-2"], [("c-1", "c", 3)])
    assert not later.take_unsaved() and not later.sendable()
