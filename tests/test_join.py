"""The (rover, stream, seq) join of frames with tile embeddings: pairing, timeouts, bounds,
duplicates."""

from crossmaps.services.mapper.join import JoinBuffer


def test_pairs_in_either_order():
    join: JoinBuffer[str, str] = JoinBuffer(max_entries=8, timeout_s=1.0)
    assert join.add_frame(("a", 1), "f1", 0.0) is None
    assert join.add_tiles(("a", 1), "t1", 0.1) == ("f1", "t1")
    assert join.add_tiles(("b", 1), "t2", 0.2) is None
    assert join.add_frame(("b", 1), "f2", 0.3) == ("f2", "t2")
    assert join.snapshot() == {"joined": 2}
    assert join.pending() == 0


def test_orphans_and_late_parts_are_counted():
    join: JoinBuffer[str, str] = JoinBuffer(max_entries=8, timeout_s=1.0)
    join.add_frame(("a", 1), "f1", 0.0)
    join.add_tiles(("a", 2), "t2", 0.5)
    join.expire(1.2)  # the frame is past its timeout, the tiles are not
    assert join.snapshot() == {"orphan_frame": 1}
    assert join.add_tiles(("a", 1), "t1", 1.3) is None  # its frame already expired
    join.expire(2.0)
    assert join.snapshot() == {"orphan_frame": 1, "orphan_tiles": 1, "late_tiles": 1}


def test_bounded_with_eviction_and_duplicates():
    join: JoinBuffer[str, str] = JoinBuffer(max_entries=2, timeout_s=10.0)
    for seq in range(3):
        join.add_frame(("a", seq), f"f{seq}", 0.0)
    assert join.pending() == 2
    assert join.snapshot() == {"evicted_frame": 1}
    assert join.add_tiles(("a", 2), "t2", 0.1) == ("f2", "t2")
    assert join.add_tiles(("a", 2), "t2-again", 0.2) is None  # a second encoder's copy
    assert join.snapshot()["duplicate_tiles"] == 1


def test_a_rebooted_rover_is_a_new_stream_not_a_duplicate():
    """A rover's bridge restarts with seq 0 again but a new stream id: its frames join."""
    join: JoinBuffer[str, str] = JoinBuffer(max_entries=8, timeout_s=10.0)
    assert join.add_frame(("a", 11, 0), "f-boot1", 0.0) is None
    assert join.add_tiles(("a", 11, 0), "t-boot1", 0.1) == ("f-boot1", "t-boot1")
    assert join.add_frame(("a", 22, 0), "f-boot2", 0.2) is None
    assert join.add_tiles(("a", 22, 0), "t-boot2", 0.3) == ("f-boot2", "t-boot2")
    assert join.add_frame(("a", 11, 0), "f-boot1-again", 0.4) is None
    assert join.snapshot() == {"joined": 2, "duplicate_frame": 1}
