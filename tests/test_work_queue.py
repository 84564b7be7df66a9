"""The fusion thread's inbox: frames bounded (the oldest gives way), corrections never lost."""

from __future__ import annotations

import threading

from crossmaps.services.mapper.work import WorkQueue


def _queue(max_frames: int) -> WorkQueue[str]:
    return WorkQueue(max_frames, is_frame=lambda item: item.startswith("f"))


def _drain(work: WorkQueue[str]) -> list[str]:
    items = []
    while (item := work.get(timeout_s=0.0)) is not None:
        items.append(item)
    return items


def test_the_oldest_frame_gives_way_and_corrections_stay_in_order() -> None:
    work = _queue(2)
    assert work.put("c0") is None
    assert work.put("f1") is None
    assert work.put("c1") is None
    assert work.put("f2") is None
    assert work.put("f3") == "f1"  # two frames at most: f1, the oldest frame, is evicted
    assert work.put("c2") is None  # corrections do not count against the bound
    assert (work.qsize(), work.frames()) == (5, 2)
    assert _drain(work) == ["c0", "c1", "f2", "f3", "c2"]
    assert (work.qsize(), work.frames()) == (0, 0)


def test_a_queue_full_of_corrections_still_takes_frames() -> None:
    work = _queue(1)
    for i in range(100):
        assert work.put(f"c{i}") is None
    assert work.put("f0") is None
    assert work.put("f1") == "f0"
    assert len(_drain(work)) == 101


def test_get_waits_for_an_item_and_times_out_without_one() -> None:
    work = _queue(4)
    assert work.get(timeout_s=0.01) is None
    threading.Timer(0.05, work.put, args=("f0",)).start()
    assert work.get(timeout_s=5.0) == "f0"
