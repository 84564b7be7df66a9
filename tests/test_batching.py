"""The micro-batcher: batch formation, layouts, replace-pending, errors, backpressure, threads."""

from __future__ import annotations

import threading
import time
from concurrent.futures import CancelledError, Future

import numpy as np
import pytest

from crossmaps.services.encoder.batching import (
    BatcherConfig,
    BatcherError,
    MicroBatcher,
    StaleFrameError,
)
from crossmaps.services.encoder.embedder import Embedder, FrameForEncoding
from crossmaps.shared.config import TileScale
from crossmaps.shared.tiles import TileLayout

SMALL = TileLayout(8, 6, (TileScale("coarse", 2, 1, 0.6), TileScale("fine", 4, 2, 1.0)))  # 10
OTHER = TileLayout(8, 6, (TileScale("only", 3, 1, 1.0),))  # 3 tiles
BIG = TileLayout(64, 48, (TileScale("big", 32, 8, 1.0),))  # 256 tiles: a batch on its own
WAIT_S = 10.0  # generous bound for futures; tests never depend on timing


class RecordingEmbedder(Embedder):
    """Tile k of a frame embeds as [frame id, k, tile count]; records every batch it sees.

    With `gate` set, each call first signals `entered` and then waits for the gate, so a test can
    hold the worker while it queues frames.
    """

    def __init__(self, gate: threading.Event | None = None, fail_ids: set[int] | None = None):
        self.batches: list[tuple[TileLayout, list[int]]] = []
        self.gate = gate
        self.entered = threading.Event()
        self.fail_ids = fail_ids or set()

    @property
    def dim(self) -> int:
        return 3

    @property
    def model_id(self) -> str:
        return "recording"

    def embed_tiles(self, frames: list[FrameForEncoding],
                    layout: TileLayout) -> list[np.ndarray]:
        ids = [int(f.stamp_s) for f in frames]
        self.batches.append((layout, ids))
        self.entered.set()
        if self.gate is not None:
            assert self.gate.wait(WAIT_S)
        if self.fail_ids & set(ids):
            raise RuntimeError(f"cannot embed {sorted(self.fail_ids & set(ids))}")
        t = layout.tile_count
        return [np.stack([np.full(t, i), np.arange(t), np.full(t, t)], 1).astype(np.float32)
                for i in ids]

    def embed_text(self, texts: list[str]) -> np.ndarray:
        raise NotImplementedError


def frame(i: int) -> FrameForEncoding:
    return FrameForEncoding(np.zeros((6, 8, 3), np.uint8), stamp_s=float(i))


def check_result(future: Future, i: int, layout: TileLayout) -> None:
    result = future.result(WAIT_S)
    assert result.shape == (layout.tile_count, 3)
    assert np.all(result[:, 0] == i) and np.all(result[:, 2] == layout.tile_count)


def held_batcher(config: BatcherConfig) -> tuple[MicroBatcher, RecordingEmbedder,
                                                 threading.Event, Future]:
    """A batcher whose worker is busy with frame 0 until the returned gate is set.

    Frame 0 has more tiles than any test's batch, so it runs at once, without the wait bound.
    """
    assert BIG.tile_count >= config.max_batch_tiles
    gate = threading.Event()
    embedder = RecordingEmbedder(gate)
    batcher = MicroBatcher(embedder, config)
    first = batcher.submit(frame(0), BIG)
    assert embedder.entered.wait(WAIT_S)
    return batcher, embedder, gate, first


def test_queued_frames_form_full_batches() -> None:
    config = BatcherConfig(max_batch_tiles=30, max_wait_ms=0.0)
    batcher, embedder, gate, first = held_batcher(config)
    with batcher:
        futures = {i: batcher.submit(frame(i), SMALL) for i in range(1, 8)}
        gate.set()
        check_result(first, 0, BIG)
        for i, future in futures.items():
            check_result(future, i, SMALL)
    sizes = [len(ids) for _, ids in embedder.batches]
    # 7 queued frames of 10 tiles with room for 30: batches of 3, 3 and (closing) 1
    assert sizes == [1, 3, 3, 1]
    assert [i for _, ids in embedder.batches for i in ids] == list(range(8)), "FIFO order"
    stats = batcher.stats()
    assert stats.frames_in == stats.frames_done == 8 and stats.batches == 4
    tiles = BIG.tile_count + 7 * SMALL.tile_count
    assert stats.tiles_done == tiles
    assert stats.batch_fill == pytest.approx(tiles / 4 / 30)
    assert 0.0 <= stats.queue_wait_p50_ms <= stats.queue_wait_p99_ms


def test_frames_wait_for_a_full_batch() -> None:
    embedder = RecordingEmbedder()
    config = BatcherConfig(max_batch_tiles=30, max_wait_ms=60_000.0)
    with MicroBatcher(embedder, config) as batcher:
        futures = [batcher.submit(frame(i), SMALL) for i in range(3)]
        for i, future in enumerate(futures):
            check_result(future, i, SMALL)  # full after three: no waiting for the bound
    assert embedder.batches == [(SMALL, [0, 1, 2])]
    assert batcher.stats().batch_fill == 1.0


def test_lone_frame_runs_after_the_wait_bound() -> None:
    embedder = RecordingEmbedder()
    with MicroBatcher(embedder, BatcherConfig(max_batch_tiles=1000, max_wait_ms=1.0)) as batcher:
        check_result(batcher.submit(frame(5), SMALL), 5, SMALL)
        assert batcher.stats().pending_frames == 0
    assert embedder.batches == [(SMALL, [5])]


def test_a_frame_larger_than_the_batch_runs_alone() -> None:
    config = BatcherConfig(max_batch_tiles=4, max_wait_ms=0.0)
    batcher, embedder, gate, first = held_batcher(config)
    with batcher:
        futures = [batcher.submit(frame(i), SMALL) for i in (1, 2)]
        gate.set()
        check_result(first, 0, BIG)
        for i, future in zip((1, 2), futures, strict=True):
            check_result(future, i, SMALL)
    assert [ids for _, ids in embedder.batches] == [[0], [1], [2]]


def test_batches_never_mix_layouts() -> None:
    config = BatcherConfig(max_batch_tiles=100, max_wait_ms=0.0)
    batcher, embedder, gate, first = held_batcher(config)
    layouts = [OTHER if i % 2 else SMALL for i in range(1, 9)]
    with batcher:
        futures = [batcher.submit(frame(i), lay) for i, lay in enumerate(layouts, start=1)]
        gate.set()
        check_result(first, 0, BIG)
        for i, (future, lay) in enumerate(zip(futures, layouts, strict=True), start=1):
            check_result(future, i, lay)
    for layout, ids in embedder.batches:
        assert all(layouts[i - 1] == layout for i in ids if i > 0)
    # the oldest frame's layout goes first, each layout keeps its order
    assert embedder.batches[1] == (OTHER, [1, 3, 5, 7])
    assert embedder.batches[2] == (SMALL, [2, 4, 6, 8])


@pytest.mark.parametrize("bound", [1, 2, 0])
def test_each_key_queues_a_few_frames_and_drops_its_oldest_past_them(bound: int) -> None:
    # A burst of three frames of rover-a while the model is busy: with a queue of one, the
    # newest wins; of two, the two newest are encoded; unbounded, all three. rover-b's frame
    # is never dropped for rover-a's.
    config = BatcherConfig(max_batch_tiles=100, max_wait_ms=0.0, per_key_frames=bound)
    batcher, embedder, gate, first = held_batcher(config)
    with batcher:
        burst = [batcher.submit(frame(i), SMALL, key="rover-a") for i in (1, 3, 4)]
        other = batcher.submit(frame(2), SMALL, key="rover-b")
        gate.set()
        check_result(first, 0, BIG)
        check_result(other, 2, SMALL)
        kept = {1: 1, 2: 2, 0: 3}[bound]
        for future in burst[:3 - kept]:
            assert future.cancelled()
            with pytest.raises(CancelledError):
                future.result(WAIT_S)
        for future, i in zip(burst[3 - kept:], (1, 3, 4)[3 - kept:], strict=True):
            check_result(future, i, SMALL)
    stats = batcher.stats()
    assert stats.frames_replaced == 3 - kept
    assert stats.frames_done == 2 + kept
    done_ids = sorted(i for _, ids in embedder.batches for i in ids)
    assert done_ids == sorted([0, 2, *(1, 3, 4)[3 - kept:]])


def test_a_frame_in_flight_is_not_replaced() -> None:
    config = BatcherConfig(max_batch_tiles=100, max_wait_ms=0.0)
    gate = threading.Event()
    embedder = RecordingEmbedder(gate)
    with MicroBatcher(embedder, config) as batcher:
        running = batcher.submit(frame(1), BIG, key="rover-a")
        assert embedder.entered.wait(WAIT_S)
        newer = batcher.submit(frame(2), BIG, key="rover-a")
        gate.set()
        check_result(running, 1, BIG)
        check_result(newer, 2, BIG)
    assert batcher.stats().frames_replaced == 0


def test_caller_cancelled_frames_are_skipped() -> None:
    config = BatcherConfig(max_batch_tiles=100, max_wait_ms=0.0)
    batcher, embedder, gate, first = held_batcher(config)
    with batcher:
        dropped = batcher.submit(frame(1), SMALL)
        kept = batcher.submit(frame(2), SMALL)
        assert dropped.cancel()
        gate.set()
        check_result(first, 0, BIG)
        check_result(kept, 2, SMALL)
    assert [ids for _, ids in embedder.batches] == [[0], [2]]
    assert batcher.stats().frames_cancelled == 1


def test_errors_reach_the_batch_and_the_batcher_goes_on() -> None:
    embedder = RecordingEmbedder(fail_ids={1})
    with MicroBatcher(embedder, BatcherConfig(max_wait_ms=0.0)) as batcher:
        bad = batcher.submit(frame(1), SMALL)
        with pytest.raises(RuntimeError, match="cannot embed"):
            bad.result(WAIT_S)
        check_result(batcher.submit(frame(2), SMALL), 2, SMALL)
    stats = batcher.stats()
    assert stats.errors == 1 and stats.frames_done == 1


def test_full_queue_rejects_but_replacement_is_allowed() -> None:
    config = BatcherConfig(max_batch_tiles=100, max_wait_ms=0.0, max_pending_frames=2)
    batcher, _embedder, gate, first = held_batcher(config)
    with batcher:
        a = batcher.submit(frame(1), SMALL, key="a")
        b = batcher.submit(frame(2), SMALL, key="b")
        with pytest.raises(BatcherError, match="pending"):
            batcher.submit(frame(3), SMALL, key="c")
        a2 = batcher.submit(frame(4), SMALL, key="a")  # a full queue: a's oldest makes way
        gate.set()
        check_result(first, 0, BIG)
        check_result(b, 2, SMALL)
        check_result(a2, 4, SMALL)
        assert a.cancelled()
    assert batcher.stats().frames_rejected == 1


def test_close_finishes_pending_frames_then_refuses() -> None:
    config = BatcherConfig(max_batch_tiles=100, max_wait_ms=0.0)
    batcher, _embedder, gate, first = held_batcher(config)
    pending = batcher.submit(frame(1), SMALL)
    closer = threading.Thread(target=batcher.close)
    closer.start()
    gate.set()
    check_result(first, 0, BIG)
    closer.join(WAIT_S)
    check_result(pending, 1, SMALL)
    with pytest.raises(BatcherError, match="closed"):
        batcher.submit(frame(2), SMALL)


def test_many_threads_submitting() -> None:
    embedder = RecordingEmbedder()
    config = BatcherConfig(max_batch_tiles=50, max_wait_ms=2.0, max_pending_frames=1000)
    per_thread, threads = 40, 6
    futures: dict[int, Future] = {}
    lock = threading.Lock()

    def produce(start: int) -> None:
        for i in range(start, start + per_thread):
            future = batcher.submit(frame(i), SMALL, key=None)
            with lock:
                futures[i] = future

    with MicroBatcher(embedder, config) as batcher:
        workers = [threading.Thread(target=produce, args=(t * per_thread,))
                   for t in range(threads)]
        for worker in workers:
            worker.start()
        for worker in workers:
            worker.join(WAIT_S)
        for i, future in futures.items():
            check_result(future, i, SMALL)
    assert len(futures) == per_thread * threads
    seen = [i for _, ids in embedder.batches for i in ids]
    assert sorted(seen) == list(range(per_thread * threads))
    assert max(len(ids) for _, ids in embedder.batches) <= 5
    stats = batcher.stats()
    assert stats.frames_done == per_thread * threads and stats.errors == 0


def test_config_is_validated() -> None:
    with pytest.raises(ValueError):
        BatcherConfig(max_batch_tiles=0)
    with pytest.raises(ValueError):
        BatcherConfig(max_wait_ms=-1.0)


def test_close_cancelling_drops_the_waiting_and_leaves_the_running_batch() -> None:
    # A stopping encoder: frames waiting are cancelled at once, the batch inside the model is
    # not waited for beyond the timeout, and its future still resolves when it ends.
    config = BatcherConfig(max_batch_tiles=100, max_wait_ms=0.0, per_key_frames=0)
    gate = threading.Event()
    embedder = RecordingEmbedder(gate)
    batcher = MicroBatcher(embedder, config)
    running = batcher.submit(frame(1), BIG)
    assert embedder.entered.wait(WAIT_S)
    assert batcher.stats().running_frames == 1
    waiting = [batcher.submit(frame(i), BIG) for i in (2, 3)]
    assert batcher.close(timeout_s=0.0, cancel_pending=True) == 2
    assert all(f.cancelled() for f in waiting) and batcher.running()
    assert batcher.stats().pending_frames == 0
    with pytest.raises(BatcherError):
        batcher.submit(frame(4), BIG)
    gate.set()
    check_result(running, 1, BIG)
    batcher.close()
    assert not batcher.running() and batcher.stats().running_frames == 0
    assert [ids for _, ids in embedder.batches] == [[1]]


def test_frames_that_waited_past_the_bound_are_given_up_unencoded() -> None:
    config = BatcherConfig(max_batch_tiles=100, max_wait_ms=0.0, max_queue_wait_ms=50.0)
    batcher, embedder, gate, first = held_batcher(config)
    with batcher:
        old = [batcher.submit(frame(i), SMALL, key=f"rover-{i}") for i in (1, 2)]
        time.sleep(0.2)  # both wait past 50 ms behind frame 0
        gate.set()
        check_result(first, 0, BIG)
        for future in old:
            with pytest.raises(StaleFrameError):
                future.result(WAIT_S)
        fresh = batcher.submit(frame(3), SMALL, key="rover-1")
        check_result(fresh, 3, SMALL)
    assert [ids for _, ids in embedder.batches] == [[0], [3]]
    stats = batcher.stats()
    assert (stats.frames_stale, stats.frames_done) == (2, 2)
