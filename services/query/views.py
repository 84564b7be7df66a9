"""Views on the query service's side: each view's answers, from the mapper's advanced publisher
(`crossmaps/view/<id>/answer`), fanned out to the server-sent-event clients that follow it.

One Zenoh subscriber per followed view, whatever the number of its clients: the first client
declares it (with history, so the last answer arrives at once), the last one to leave undeclares
it, so a client that goes away costs nothing. Zenoh's callbacks hand each answer to the clients'
event loops; a client's queue keeps the newest answers only (an answer is a state, not a log: a
slow client skips to the newest).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh
import zenoh.ext as zext

from crossmaps.shared import wire

logger = logging.getLogger(__name__)

CLIENT_QUEUE = 8
"""Answers a client may have waiting; past this the oldest is dropped (it is superseded)."""


def event_text(answer: wire.ViewAnswer, intent: str = "inspect") -> str:
    """One server-sent event of an answer: `event: answer`, `id: <seq>` and its JSON data
    (`{"view", "seq", "stamp_s", "answers": [{"text", "targets": [{"x_m", "y_m", "score",
    "confidence"}]}]}`, and for an explorer's view its `explore` targets with their reasons)."""
    data: dict = {"view": answer.view_id, "seq": answer.seq, "stamp_s": answer.stamp_s,
                  "answers": [{"text": a.text, "targets": [
                      {"x_m": t.x_m, "y_m": t.y_m, "score": t.score, "confidence": t.confidence}
                      for t in a.targets]} for a in answer.answers]}
    if intent == "explore":
        data["explore"] = [{"x_m": t.x_m, "y_m": t.y_m, "reason": t.reason,
                            "priority": t.priority, "cells": t.cells} for t in answer.explore]
    return f"event: answer\nid: {answer.seq}\ndata: {json.dumps(data)}\n\n"


@dataclass(eq=False)
class Listener:
    """One client's queue of answers, on its event loop."""

    loop: asyncio.AbstractEventLoop
    queue: asyncio.Queue[wire.ViewAnswer] = field(
        default_factory=lambda: asyncio.Queue(CLIENT_QUEUE))

    def offer(self, answer: wire.ViewAnswer) -> None:
        """From any thread: the answer joins the queue (the oldest leaves when it is full)."""
        def put() -> None:
            if self.queue.full():
                self.queue.get_nowait()
            self.queue.put_nowait(answer)
        with contextlib.suppress(RuntimeError):  # a closed loop: the client is gone
            self.loop.call_soon_threadsafe(put)


@dataclass
class _Feed:
    subscriber: zext.AdvancedSubscriber
    listeners: set[Listener] = field(default_factory=set)
    last: wire.ViewAnswer | None = None


class ViewFeeds:
    """The followed views' subscribers and their clients."""

    def __init__(self, keys: wire.Keys, on_drop: Callable[[wire.WireError], None]) -> None:
        self.keys = keys
        self._on_drop = on_drop
        self._lock = threading.Lock()
        self._feeds: dict[str, _Feed] = {}
        self.events = 0
        """Answers handed to clients (counted once per client)."""

    def follow(self, session: zenoh.Session, view_id: str,
               loop: asyncio.AbstractEventLoop) -> Listener:
        """A new client of a view: its queue gets the last answer at once (when there is one)
        and every later one."""
        listener = Listener(loop)
        with self._lock:
            feed = self._feeds.get(view_id)
            if feed is None:
                feed = self._feeds[view_id] = _Feed(zext.declare_advanced_subscriber(
                    session, self.keys.view_answer(view_id), self._receiver(view_id),
                    history=zext.HistoryConfig(detect_late_publishers=True, max_samples=1),
                    subscriber_detection=True))
            feed.listeners.add(listener)
            if feed.last is not None:
                listener.offer(feed.last)
        return listener

    def leave(self, view_id: str, listener: Listener) -> None:
        """A client gone: the last one of a view undeclares its subscriber."""
        with self._lock:
            feed = self._feeds.get(view_id)
            if feed is None:
                return
            feed.listeners.discard(listener)
            if feed.listeners:
                return
            del self._feeds[view_id]
        try:
            feed.subscriber.undeclare()
        except zenoh.ZError:
            logger.debug("undeclaring a view's subscriber failed", exc_info=True)

    def clients(self) -> int:
        with self._lock:
            return sum(len(f.listeners) for f in self._feeds.values())

    def close(self) -> None:
        with self._lock:
            feeds, self._feeds = list(self._feeds.values()), {}
        for feed in feeds:
            try:
                feed.subscriber.undeclare()
            except zenoh.ZError:
                logger.debug("undeclaring a view's subscriber failed", exc_info=True)

    def _receiver(self, view_id: str) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                answer = wire.decode(sample.payload.to_bytes(), wire.ViewAnswer)
                if answer.view_id != view_id:
                    raise wire.WireError("key", "payload view_id differs from its key")
            except wire.WireError as exc:
                self._on_drop(exc)
                return
            with self._lock:
                feed = self._feeds.get(view_id)
                if feed is None or (feed.last is not None and answer.seq <= feed.last.seq
                                    and answer.answered_wall_s <= feed.last.answered_wall_s):
                    return  # gone, or an answer we had (history and live may both bring it)
                feed.last = answer
                listeners = list(feed.listeners)
                self.events += len(listeners)
            for listener in listeners:
                listener.offer(answer)
        return on_sample
