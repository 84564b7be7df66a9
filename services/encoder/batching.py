"""A thread-safe micro-batcher: frames from many rovers, encoded together so the GPU stays busy.

Callers (Zenoh callbacks, one per rover stream) `submit` a frame and get a `Future`; one worker
thread gathers pending frames into a batch of at most `max_batch_tiles` tiles, waiting at most
`max_wait_ms` after the oldest pending frame arrived, and runs the embedder once for the batch.
A batch holds frames of one tile layout (the embedder's contract); frames of another layout wait
for the next batch, keeping their order.

Frames submitted under a key (a rover id) wait in a small bounded queue per key
(`per_key_frames`): a burst (after a lossy stretch, or several rovers at once) is encoded, not
dropped, and only when a key already has that many waiting does its oldest one make way, its
future cancelled and counted as replaced. So a slow GPU works through at most a few frames of
each rover's backlog, and never holds one rover's frames hostage to another's.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Hashable
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from crossmaps.services.encoder.embedder import Embedder, FrameForEncoding
from crossmaps.shared.tiles import TileLayout

logger = logging.getLogger(__name__)


class BatcherError(RuntimeError):
    """The batcher is closed or its queue is full."""


class StaleFrameError(RuntimeError):
    """A frame waited longer than `max_queue_wait_ms` and was given up unencoded."""


@dataclass(frozen=True)
class BatcherConfig:
    """Batch size, latency bound and queue bound of the micro-batcher."""

    max_batch_tiles: int = 640
    """Most tiles per embedder call (4 frames of the default 160-tile layout). A frame with more
    tiles than this forms a batch of its own."""
    max_wait_ms: float = 10.0
    """Longest time the oldest pending frame waits for others before its batch runs anyway."""
    max_pending_frames: int = 256
    """Frames waiting beyond this make `submit` raise (backpressure instead of unbounded RAM),
    unless the frame's key has one waiting: that one makes way."""
    per_key_frames: int = 4
    """Frames of one key that may wait for a batch; a newer one past this replaces the oldest
    (0: no bound per key, only `max_pending_frames`)."""
    max_queue_wait_ms: float | None = None
    """A frame that waited longer than this when its batch is taken is not encoded (its future
    fails with StaleFrameError, counted): on an overloaded host its frame has most likely left
    the mapper's join already, and encoding it would only make the fresh frames late too. Set
    it below the mapper's `join_timeout_s`; None (beside a CPU model whose frames take seconds
    each) never gives a frame up."""
    wait_samples: int = 2048
    """Queue waits kept for the p50/p99 figures."""

    def __post_init__(self) -> None:
        if self.max_batch_tiles < 1:
            raise ValueError(f"max_batch_tiles must be >= 1, got {self.max_batch_tiles}")
        if self.max_wait_ms < 0.0:
            raise ValueError(f"max_wait_ms must be >= 0, got {self.max_wait_ms}")
        if self.max_pending_frames < 1:
            raise ValueError(f"max_pending_frames must be >= 1, got {self.max_pending_frames}")
        if self.per_key_frames < 0:
            raise ValueError(f"per_key_frames must be >= 0, got {self.per_key_frames}")
        if self.wait_samples < 1:
            raise ValueError(f"wait_samples must be >= 1, got {self.wait_samples}")
        if self.max_queue_wait_ms is not None and not self.max_queue_wait_ms > 0:
            raise ValueError(f"max_queue_wait_ms must be > 0, got {self.max_queue_wait_ms}")


@dataclass(frozen=True)
class BatcherStats:
    """Counters since the batcher started; rates over the time spent inside the embedder."""

    frames_in: int
    frames_done: int
    frames_replaced: int
    frames_cancelled: int
    frames_rejected: int
    frames_stale: int
    """Frames given up unencoded after `max_queue_wait_ms`."""
    errors: int
    """Frames whose batch raised (their futures carry the exception)."""
    batches: int
    tiles_done: int
    tiles_per_s: float
    """Tiles encoded per second of embedder time (throughput while busy)."""
    busy_fraction: float
    """Share of the batcher's lifetime spent inside the embedder."""
    batch_fill: float
    """Mean tiles per batch / max_batch_tiles."""
    queue_wait_p50_ms: float
    queue_wait_p99_ms: float
    pending_frames: int
    running_frames: int
    """Frames of the batch inside the embedder now."""


@dataclass
class _Pending:
    frame: FrameForEncoding
    layout: TileLayout
    key: Hashable | None
    future: Future[NDArray[np.float32]]
    submitted_s: float = field(default_factory=time.monotonic)


class MicroBatcher:
    """Groups submitted frames into embedder batches on one worker thread (a context manager)."""

    def __init__(self, embedder: Embedder, config: BatcherConfig | None = None,
                 name: str = "encoder-batcher") -> None:
        self.embedder = embedder
        self.config = config or BatcherConfig()
        self._pending: deque[_Pending] = deque()
        self._by_key: dict[Hashable, deque[_Pending]] = {}
        """Each key's frames waiting, oldest first."""
        self._cond = threading.Condition()
        self._closed = False
        self._started_s = time.monotonic()
        self._waits_ms: deque[float] = deque(maxlen=self.config.wait_samples)
        self._frames_in = self._frames_done = self._replaced = self._cancelled = 0
        self._rejected = self._errors = self._batches = self._tiles = self._stale = 0
        self._busy_s = 0.0
        self._running = 0
        self._worker = threading.Thread(target=self._run, name=name, daemon=True)
        self._worker.start()

    def submit(self, frame: FrameForEncoding, layout: TileLayout,
               key: Hashable | None = None) -> Future[NDArray[np.float32]]:
        """Queue a frame; the future resolves to its (layout.tile_count, dim) embeddings.

        Add work with `future.add_done_callback` (it runs on the worker thread: keep it short).
        With `per_key_frames` of the same `key` already waiting, the oldest is cancelled.
        """
        future: Future[NDArray[np.float32]] = Future()
        item = _Pending(frame, layout, key, future)
        bound = self.config.per_key_frames
        with self._cond:
            if self._closed:
                raise BatcherError("batcher is closed")
            waiting = self._by_key.setdefault(key, deque()) if key is not None else None
            full = len(self._pending) >= self.config.max_pending_frames
            # Past its own bound, or with the whole queue full, a key's oldest makes way.
            replaced = waiting[0] if waiting and (full or (bound and len(waiting) >= bound)) \
                else None
            if replaced is None and full:
                self._rejected += 1
                if waiting is not None and not waiting:
                    del self._by_key[key]
                raise BatcherError(f"{len(self._pending)} frames pending: encoder overloaded")
            self._frames_in += 1
            if replaced is not None:
                waiting.popleft()
                _remove(self._pending, replaced)
                self._replaced += 1
            self._pending.append(item)
            if waiting is not None:
                waiting.append(item)
            self._cond.notify()
        if replaced is not None:
            replaced.future.cancel()
        return future

    def stats(self) -> BatcherStats:
        with self._cond:
            waits = np.asarray(self._waits_ms, float)
            lifetime_s = max(time.monotonic() - self._started_s, 1e-9)
            return BatcherStats(
                frames_in=self._frames_in, frames_done=self._frames_done,
                frames_replaced=self._replaced, frames_cancelled=self._cancelled,
                frames_rejected=self._rejected, frames_stale=self._stale, errors=self._errors,
                batches=self._batches,
                tiles_done=self._tiles,
                tiles_per_s=self._tiles / self._busy_s if self._busy_s > 0 else 0.0,
                busy_fraction=min(1.0, self._busy_s / lifetime_s),
                batch_fill=(self._tiles / self._batches / self.config.max_batch_tiles
                            if self._batches else 0.0),
                queue_wait_p50_ms=float(np.percentile(waits, 50)) if waits.size else 0.0,
                queue_wait_p99_ms=float(np.percentile(waits, 99)) if waits.size else 0.0,
                pending_frames=len(self._pending), running_frames=self._running)

    def close(self, timeout_s: float = 30.0, cancel_pending: bool = False) -> int:
        """Stop accepting frames and stop the worker: finish those pending (`cancel_pending`
        False), or cancel them and wait only for the batch inside the embedder. Waits at most
        `timeout_s`; a batch still running then is left to the (daemon) worker, whose futures
        resolve when it ends. Returns the frames cancelled."""
        cancelled: list[_Pending] = []
        with self._cond:
            self._closed = True
            if cancel_pending:
                cancelled = list(self._pending)
                self._pending.clear()
                self._by_key.clear()
                self._cancelled += len(cancelled)
            self._cond.notify_all()
        for item in cancelled:
            item.future.cancel()
        self._worker.join(timeout_s)
        if self._worker.is_alive():
            logger.info("batcher worker still inside the embedder after %.1f s; leaving it",
                        timeout_s)
        return len(cancelled)

    def running(self) -> bool:
        """Whether the worker thread is still running (after `close`: a batch left inside)."""
        return self._worker.is_alive()

    def __enter__(self) -> MicroBatcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        while True:
            batch = self._next_batch()
            if batch is None:
                return
            self._encode(batch)

    def _next_batch(self) -> list[_Pending] | None:
        """Block until a batch is due (full, or its oldest frame waited max_wait_ms)."""
        max_wait_s = self.config.max_wait_ms / 1000.0
        with self._cond:
            while True:
                if self._pending:
                    head = self._pending[0]
                    tiles = sum(p.layout.tile_count for p in self._pending
                                if p.layout == head.layout)
                    due_s = head.submitted_s + max_wait_s
                    now = time.monotonic()
                    if tiles >= self.config.max_batch_tiles or now >= due_s or self._closed:
                        return self._take_batch(now)
                    self._cond.wait(due_s - now)
                elif self._closed:
                    return None
                else:
                    self._cond.wait()

    def _take_batch(self, now_s: float) -> list[_Pending]:
        """Pop the oldest frame and the next frames of its layout that fit (lock held)."""
        layout = self._pending[0].layout
        batch: list[_Pending] = []
        stale: list[_Pending] = []
        tiles = 0
        kept: deque[_Pending] = deque()
        while self._pending:
            item = self._pending.popleft()
            fits = item.layout == layout and (
                not batch or tiles + layout.tile_count <= self.config.max_batch_tiles)
            if not fits:
                kept.append(item)
                continue
            if item.key is not None:
                waiting = self._by_key[item.key]
                _remove(waiting, item)
                if not waiting:
                    del self._by_key[item.key]
            if not item.future.set_running_or_notify_cancel():
                self._cancelled += 1
                continue
            waited_ms = (now_s - item.submitted_s) * 1000.0
            if self.config.max_queue_wait_ms is not None \
                    and waited_ms > self.config.max_queue_wait_ms:
                self._stale += 1
                stale.append(item)
                continue
            self._waits_ms.append(waited_ms)
            batch.append(item)
            tiles += layout.tile_count
        self._pending = kept
        for item in stale:  # outside the batch: their callers hear at once
            item.future.set_exception(StaleFrameError(f"waited over "
                                                      f"{self.config.max_queue_wait_ms} ms"))
        return batch

    def _encode(self, batch: list[_Pending]) -> None:
        if not batch:
            return
        layout = batch[0].layout
        started = time.monotonic()
        with self._cond:
            self._running = len(batch)
        try:
            vectors = self.embedder.embed_tiles([p.frame for p in batch], layout)
            if len(vectors) != len(batch):
                raise BatcherError(f"embedder returned {len(vectors)} results for "
                                   f"{len(batch)} frames")
        except Exception as exc:  # the batch's callers get the exception through their futures
            logger.exception("embedding a batch of %d frames failed", len(batch))
            with self._cond:
                self._errors += len(batch)
                self._busy_s += time.monotonic() - started
                self._running = 0
            for item in batch:
                item.future.set_exception(exc)
            return
        with self._cond:
            self._busy_s += time.monotonic() - started
            self._running = 0
            self._batches += 1
            self._frames_done += len(batch)
            self._tiles += len(batch) * layout.tile_count
        for item, result in zip(batch, vectors, strict=True):
            item.future.set_result(result)


def _remove(items: deque[_Pending], item: _Pending) -> None:
    """Remove `item` by identity (equality would compare the frames' numpy arrays)."""
    del items[next(i for i, p in enumerate(items) if p is item)]
