"""The map file: incremental commits round-trip exactly; foreign or damaged files are refused
clearly and left untouched."""

import hashlib
import sqlite3

import numpy as np
import pytest

from crossmaps.services.mapper.fleet import FleetMap
from crossmaps.services.mapper.store import MapStore, StoreError, snapshot_dirty
from crossmaps.shared.geometry import se2_matrix
from tests.helpers import random_frame, small_config

DIM = 8


def _fleet(frames=4, seed=0):
    config = small_config().replace(promotion={"min_confidence": 0.0, "min_coherence": 0.0})
    fleet = FleetMap(config, DIM)
    rng = np.random.default_rng(seed)
    for rover in ("a", "b"):
        for i in range(frames):
            depth, intrinsics, pose, emb, layout = random_frame(rng, config, DIM)
            fleet.integrate(rover, float(i), depth, intrinsics, pose, emb, layout)
    fleet.set_map_T_odom("b", se2_matrix(1.0, 2.0, 0.3))
    return fleet


def _same(fa, fb):
    assert fa.rovers.keys() == fb.rovers.keys()
    for rid in fa.rovers:
        ra, rb = fa.rovers[rid], fb.rovers[rid]
        np.testing.assert_array_equal(ra.map_T_odom, rb.map_T_odom)
        assert ra.frames_fused == rb.frames_fused
        for memory in ("stm", "ltm"):
            ga, gb = getattr(ra, memory).gather(), getattr(rb, memory).gather()
            order_a = np.lexsort(ga["cells"].T)
            order_b = np.lexsort(gb["cells"].T)
            for k in ga:
                np.testing.assert_array_equal(ga[k][order_a], gb[k][order_b], err_msg=k)


def test_incremental_commits_round_trip(tmp_path):
    path = tmp_path / "map.sqlite"
    fleet = _fleet()
    with MapStore(path, fleet.config, DIM, "test-model") as store:
        store.commit(*snapshot_dirty(fleet))
        # more frames: only the touched chunks are dirty and rewritten
        config = fleet.config
        depth, intrinsics, pose, emb, layout = random_frame(np.random.default_rng(9), config, DIM)
        fleet.integrate("a", 10.0, depth, intrinsics, pose, emb, layout)
        chunks, rovers = snapshot_dirty(fleet)
        assert 0 < len(chunks) < sum(len(r.stm.chunks) + len(r.ltm.chunks)
                                     for r in fleet.rovers.values())
        store.commit(chunks, rovers)
    restored = FleetMap(fleet.config, DIM)
    with MapStore(path, fleet.config, DIM, "test-model") as store:
        assert store.load_into(restored) > 0
    _same(fleet, restored)


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_truncated_file_is_refused_and_untouched(tmp_path):
    path = tmp_path / "map.sqlite"
    fleet = _fleet(frames=6)
    with MapStore(path, fleet.config, DIM, "m") as store:
        store.commit(*snapshot_dirty(fleet))
        store._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    before = _digest(path)
    with pytest.raises(StoreError, match=r"damaged|truncated"):
        MapStore(path, fleet.config, DIM, "m")
    assert _digest(path) == before


def test_foreign_files_are_refused(tmp_path):
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"not a database at all" * 10)
    with pytest.raises(StoreError, match="not an SQLite"):
        MapStore(junk, small_config(), DIM, "m")
    other = tmp_path / "other.sqlite"
    with sqlite3.connect(other) as db:
        db.execute("CREATE TABLE t (x)")
    before = _digest(other)
    with pytest.raises(StoreError, match="not a CrossMaps map"):
        MapStore(other, small_config(), DIM, "m")
    assert _digest(other) == before


def test_model_mismatch_is_refused(tmp_path):
    path = tmp_path / "map.sqlite"
    MapStore(path, small_config(), DIM, "model-a").close()
    with pytest.raises(StoreError, match="model-a"):
        MapStore(path, small_config(), DIM, "model-b")


def test_tracks_round_trip(tmp_path):
    path = tmp_path / "map.sqlite"
    fleet = _fleet(frames=1)
    rows = [("a", float(i), 0.1 * i, 0.0, 0.5) for i in range(5)] + [("b", 2.0, 1.0, 2.0, -1.0)]
    with MapStore(path, fleet.config, DIM, "test-model") as store:
        store.commit(*snapshot_dirty(fleet), rows[:3])
        store.commit([], [], rows[3:])
        store.commit([], [], rows[:1])  # the same point again replaces it
    with MapStore(path, fleet.config, DIM, "test-model", read_only=True) as store:
        assert store.load_tracks(last=10) == {
            "a": [r[1:] for r in rows[:5]], "b": [rows[5][1:]]}
        assert store.load_tracks(last=2) == {"a": [r[1:] for r in rows[3:5]], "b": [rows[5][1:]]}
def test_a_restart_restores_every_submap_and_transform(tmp_path):
    """Corrections that split a rover's evidence into pieces, and one that settles: after
    incremental commits (a split deletes its piece's rows in the same transaction), the
    restored map has the same submaps, transforms and pieces, and scores the same."""
    config = small_config().replace(submaps={"span_s": 1.0, "span_m": 100.0, "settle_s": 1.5})
    fleet = FleetMap(config, DIM)
    rng = np.random.default_rng(4)
    path = tmp_path / "map.sqlite"
    with MapStore(path, config, DIM, "m") as store:
        for i in range(14):
            stamp = 0.5 * i
            if i in (4, 12):
                fleet.correct("a", se2_matrix(0.5, 0.2, 0.01 * i), applies_from_s=stamp,
                              stamp_s=stamp)
            if i == 9:
                fleet.correct_trajectory(
                    "a", [1.0, 3.0, 4.5], [se2_matrix(0.1, 0.0, 0.0), se2_matrix(0.4, 0.1, 0.05),
                                           se2_matrix(0.6, 0.3, 0.12)], stamp_s=stamp)
            for rover in ("a", "b"):
                depth, intrinsics, pose, emb, layout = random_frame(rng, config, DIM)
                fleet.integrate(rover, stamp, depth, intrinsics, pose, emb, layout)
            if i % 3 == 0:
                store.commit(*snapshot_dirty(fleet))
        store.commit(*snapshot_dirty(fleet))
    track = fleet.rovers["a"].track
    assert len(track.pieces) >= 2 and track.counts["settled"] >= 1, track.counts
    assert fleet.rovers["b"].track.counts["splits"] == 0
    restored = FleetMap(config, DIM)
    with MapStore(path, config, DIM, "m") as store:
        store.load_into(restored)
    for rid, rover in fleet.rovers.items():
        mine, theirs = rover.track, restored.rovers[rid].track
        np.testing.assert_array_equal(mine.current, theirs.current)
        np.testing.assert_array_equal(mine.settled_T, theirs.settled_T)
        assert [p.piece_id for p in mine.pieces] == [p.piece_id for p in theirs.pieces]
        for a, b in zip(mine.submaps, theirs.submaps, strict=True):
            assert (a.start_s, a.placed_s, a.first_frame_s) == (b.start_s, b.placed_s,
                                                                b.first_frame_s)
            np.testing.assert_array_equal(a.map_T_odom, b.map_T_odom)
            assert (a.anchor is None) == (b.anchor is None)
    q = rng.normal(size=DIM)
    for memory in ("stm", "ltm"):
        a, b = fleet.scores(q, memory), restored.scores(q, memory)
        order_a, order_b = np.lexsort(a.cells.T), np.lexsort(b.cells.T)
        for field in ("cells", "cosine", "coherence", "confidence", "rank"):
            np.testing.assert_array_equal(getattr(a, field)[order_a],
                                          getattr(b, field)[order_b], err_msg=field)
    # A version 1 file (one layer pair per rover) is refused with the versions named.
    old = tmp_path / "old.sqlite"
    MapStore(old, config, DIM, "m").close()
    with sqlite3.connect(old) as db:
        db.execute("PRAGMA user_version = 1")
    with pytest.raises(StoreError, match="schema version 1; this build reads 4"):
        MapStore(old, config, DIM, "m")
