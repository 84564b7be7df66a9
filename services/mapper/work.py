"""The fusion thread's inbox: joined frames, bounded, and corrections, never dropped.

Frames come faster than a busy host fuses them, so their share of the inbox is bounded and the
oldest waiting frame gives way to a new one (newest evidence wins, the loss counted). A
correction is small, rare and not repeated by its sender: dropping one would leave a rover's
evidence misplaced for good, so corrections are never evicted, and they keep their place in the
order of arrival among the frames.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

ItemT = TypeVar("ItemT")


class WorkQueue(Generic[ItemT]):
    """A FIFO of at most `max_frames` frames, with any number of other items among them."""

    def __init__(self, max_frames: int, is_frame: Callable[[ItemT], bool]) -> None:
        if max_frames < 1:
            raise ValueError("max_frames >= 1")
        self.max_frames = max_frames
        self._is_frame = is_frame
        self._items: deque[ItemT] = deque()
        self._frames = 0
        self._ready = threading.Condition()

    def put(self, item: ItemT) -> ItemT | None:
        """Append `item`; return the frame it evicted (the oldest waiting), if the frames were
        at their bound."""
        evicted = None
        with self._ready:
            if self._is_frame(item):
                if self._frames >= self.max_frames:
                    evicted = self._remove_oldest_frame()
                else:
                    self._frames += 1
            self._items.append(item)
            self._ready.notify()
        return evicted

    def get(self, timeout_s: float) -> ItemT | None:
        """The oldest item, waiting at most `timeout_s` for one (None when none came)."""
        with self._ready:
            if not self._items and not self._ready.wait_for(lambda: self._items, timeout_s):
                return None
            item = self._items.popleft()
            if self._is_frame(item):
                self._frames -= 1
            return item

    def _remove_oldest_frame(self) -> ItemT:
        for index, queued in enumerate(self._items):
            if self._is_frame(queued):
                del self._items[index]
                return queued
        raise AssertionError("the frame count says a frame is queued")

    def qsize(self) -> int:
        with self._ready:
            return len(self._items)

    def frames(self) -> int:
        with self._ready:
            return self._frames
