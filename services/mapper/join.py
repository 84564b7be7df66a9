"""Pairing each frame's geometry with its tile embeddings, which arrive separately.

The bridge publishes a frame (depth, pose, intrinsics) and an encoder later publishes that
frame's tile embeddings; the mapper needs both. Parts wait in a bounded buffer keyed by
(rover id, stream id, sequence number) for at most `timeout_s` of wall time; what never finds its
partner is counted as an orphan, what arrives after its partner's entry expired is counted as
late, and the oldest entry is evicted (and counted) when the buffer is full.
"""

from __future__ import annotations

import threading
from collections import Counter, OrderedDict
from dataclasses import dataclass
from typing import Generic, TypeVar

FrameT = TypeVar("FrameT")
TilesT = TypeVar("TilesT")

Key = tuple[str, int, int]
"""(rover id, stream id, sequence number): see wire.Frame.stream_id."""


@dataclass
class _Entry(Generic[FrameT, TilesT]):
    arrived_s: float
    frame: FrameT | None = None
    tiles: TilesT | None = None


class JoinBuffer(Generic[FrameT, TilesT]):
    """A bounded, thread-safe (rover, stream, seq) join with a timeout."""

    def __init__(self, max_entries: int = 256, timeout_s: float = 5.0) -> None:
        if max_entries < 1 or timeout_s <= 0:
            raise ValueError("max_entries >= 1 and timeout_s > 0")
        self.max_entries = max_entries
        self.timeout_s = timeout_s
        self._entries: OrderedDict[Key, _Entry[FrameT, TilesT]] = OrderedDict()
        self._done: OrderedDict[Key, None] = OrderedDict()
        self._expired: OrderedDict[Key, None] = OrderedDict()
        self._lock = threading.Lock()
        self.counts: Counter[str] = Counter()

    def add_frame(self, key: Key, frame: FrameT, now_s: float) -> tuple[FrameT, TilesT] | None:
        return self._add(key, now_s, frame=frame)

    def add_tiles(self, key: Key, tiles: TilesT, now_s: float) -> tuple[FrameT, TilesT] | None:
        return self._add(key, now_s, tiles=tiles)

    def _add(self, key: Key, now_s: float, frame: FrameT | None = None,
             tiles: TilesT | None = None) -> tuple[FrameT, TilesT] | None:
        part = "frame" if frame is not None else "tiles"
        with self._lock:
            self._expire(now_s)
            if key in self._done:
                self.counts[f"duplicate_{part}"] += 1
                return None
            entry = self._entries.get(key)
            if entry is None:
                if key in self._expired:
                    self.counts[f"late_{part}"] += 1
                    return None
                entry = self._entries[key] = _Entry(arrived_s=now_s)
                while len(self._entries) > self.max_entries:
                    old_key, old = self._entries.popitem(last=False)
                    self.counts["evicted_" + ("frame" if old.frame is not None else "tiles")] += 1
                    self._remember(self._expired, old_key)
            if frame is not None:
                if entry.frame is not None:
                    self.counts["duplicate_frame"] += 1
                entry.frame = frame
            else:
                if entry.tiles is not None:
                    self.counts["duplicate_tiles"] += 1
                entry.tiles = tiles
            if entry.frame is None or entry.tiles is None:
                return None
            del self._entries[key]
            self._remember(self._done, key)
            self.counts["joined"] += 1
            return entry.frame, entry.tiles

    def expire(self, now_s: float) -> None:
        with self._lock:
            self._expire(now_s)

    def _expire(self, now_s: float) -> None:
        while self._entries:
            key, entry = next(iter(self._entries.items()))
            if now_s - entry.arrived_s < self.timeout_s:
                break
            del self._entries[key]
            self.counts["orphan_" + ("frame" if entry.frame is not None else "tiles")] += 1
            self._remember(self._expired, key)

    def _remember(self, keys: OrderedDict[Key, None], key: Key) -> None:
        keys[key] = None
        while len(keys) > 4 * self.max_entries:
            keys.popitem(last=False)

    def pending(self) -> int:
        with self._lock:
            return len(self._entries)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)
