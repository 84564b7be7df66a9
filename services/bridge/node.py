"""The bridge: a rover's frames from a source onto Zenoh, paced by sensor time (no torch here).

Publishing never blocks on a slow consumer: frames go out with congestion control DROP, so under
load the network drops the older sample and the newest wins. At `--speed max` the bridge keeps at
most `max_in_flight` frames ahead of the map's update events for this rover (waiting at most
`in_flight_timeout_s` for them), so a replay runs as fast as the pipeline takes it.
"""

from __future__ import annotations

import logging
import math
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import zenoh
import zenoh.ext as zext

from crossmaps.services.bridge.sources import FrameSource
from crossmaps.shared import wire
from crossmaps.shared.health import HealthResponder, with_prefix
from crossmaps.shared.metrics import Series, service_registry
from crossmaps.shared.progress import progress

if TYPE_CHECKING:
    from prometheus_client.registry import CollectorRegistry

logger = logging.getLogger(__name__)

CORRECTION_CACHE_SAMPLES = 64
"""Corrections a rover keeps for a mapper that missed some (sent while the router was down)."""
HEARTBEAT_S = 0.5
"""Heartbeat of the correction publisher: how a mapper notices a correction it never got."""


def declare_correction_publisher(session: zenoh.Session, keys: wire.Keys,
                                 rover_id: str) -> zext.AdvancedPublisher:
    """A rover's map <- odom corrections, cached with heartbeat miss detection so that one put
    while the router is down still reaches the mapper when the link is back (the mapper's
    advanced subscriber recovers it). Pairs with the mapper's correction subscriber."""
    return zext.declare_advanced_publisher(
        session, keys.correction(rover_id),
        encoding=zenoh.Encoding(wire.encoding_of(wire.MapCorrection)),
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
        cache=zext.CacheConfig(CORRECTION_CACHE_SAMPLES),
        sample_miss_detection=zext.MissDetectionConfig(heartbeat=HEARTBEAT_S),
        publisher_detection=True)


def declare_update_subscriber(
        session: zenoh.Session, keys: wire.Keys, on_sample: Callable[[zenoh.Sample], None],
        on_miss: Callable[[zext.Miss], None]) -> tuple[zext.AdvancedSubscriber,
                                                       zext.SampleMissListener]:
    """The mapper's update events, recovered from its cache after a reconnection; `on_miss`
    hears of those that could not be. No history: old events are not acknowledgements."""
    subscriber = zext.declare_advanced_subscriber(
        session, keys.map_update(), on_sample, recovery=zext.RecoveryConfig(heartbeat=True))
    return subscriber, subscriber.sample_miss_listener(on_miss)


@dataclass(frozen=True)
class BridgeConfig:
    rover_id: str
    speed: float = 1.0
    """Replay speed relative to sensor time; math.inf = as fast as the pipeline takes it."""
    key_prefix: str = wire.DEFAULT_PREFIX
    jpeg_quality: int = 90
    max_in_flight: int = 1
    """At --speed max: frames sent ahead of the map's acknowledgement. One keeps a replay
    lossless (the encoder's newest-wins never has an older frame of ours to drop)."""
    in_flight_timeout_s: float = 10.0
    """At --speed max: how long to wait for an acknowledgement before sending anyway."""
    progress_interval_s: float = 5.0
    max_frames: int | None = None
    """Stop after this many frames (None: the whole source)."""
    subscriber_wait_s: float = 5.0
    """At start, how long to wait for a subscriber of our frames (an encoder, the mapper)."""

    def __post_init__(self) -> None:
        wire.validate_rover_id(self.rover_id)
        if not self.speed > 0:
            raise ValueError("speed must be > 0 (math.inf for max)")


@dataclass
class BridgeStats:
    frames_sent: int = 0
    corrections_sent: int = 0
    frames_acknowledged: int = 0
    in_flight_timeouts: int = 0
    updates_missed: int = 0
    """Map-update events lost beyond recovery (the update subscriber's miss listener)."""
    put_ms_max: float = 0.0


METRICS = (
    Series("frames_sent", "crossmaps_bridge_frames_sent_total", "Frames published."),
    Series("corrections_sent", "crossmaps_bridge_corrections_sent_total",
           "Map <- odom corrections published."),
    Series("frames_acknowledged", "crossmaps_bridge_frames_acknowledged_total",
           "Frames the mapper reported fused (at --speed max)."),
    Series("in_flight_timeouts", "crossmaps_bridge_in_flight_timeouts_total",
           "Times the bridge stopped waiting for an acknowledgement (at --speed max)."),
    Series("updates_missed", "crossmaps_bridge_updates_missed_total",
           "Map-update events lost beyond recovery (at --speed max)."),
    Series("put_ms_max", "crossmaps_bridge_put_seconds_max", "The longest put of a frame.",
           kind="gauge", scale=1e-3),
    Series("source.", "crossmaps_bridge_source_events_total",
           "What the source counted: frames yielded, frames and samples skipped by cause "
           "(its stats()).", prefix=True, label="event"),
)
"""The bridge's counters as Prometheus metrics (`shared/metrics.py`)."""


class Bridge:
    """Streams one source as one rover."""

    def __init__(self, session: zenoh.Session, config: BridgeConfig) -> None:
        self.session = session
        self.config = config
        self.keys = wire.Keys(config.key_prefix)
        self.stats = BridgeStats()
        self.stream_id = secrets.randbits(63)
        """This process's frames are (rover_id, stream_id, seq): see wire.Frame.stream_id."""
        self._acked = threading.Condition()
        self._last_acked_seq = -1

    def metrics_registry(self, source: FrameSource) -> CollectorRegistry:
        """The bridge's Prometheus metrics while it streams `source`: its counts and the
        source's (`METRICS`), and the process's."""
        return service_registry(
            "bridge", self.config.rover_id,
            lambda: {**vars(self.stats), **with_prefix("source", source.stats())}, METRICS)

    def _on_update(self, sample: zenoh.Sample) -> None:
        try:
            update = wire.decode(sample.payload.to_bytes(), wire.MapUpdate)
        except wire.WireError:
            return
        if update.rover_id != self.config.rover_id:
            return
        with self._acked:
            self.stats.frames_acknowledged += 1
            self._last_acked_seq = max(self._last_acked_seq, update.seq)
            self._acked.notify_all()

    def _on_update_miss(self, miss: zext.Miss) -> None:
        with self._acked:
            self.stats.updates_missed += miss.nb

    def run(self, source: FrameSource, stop: threading.Event | None = None,
            on_frame: Callable[[int], None] | None = None) -> BridgeStats:
        """Publish every frame of `source`; returns the counts."""
        stop = stop or threading.Event()
        cfg, keys = self.config, self.keys
        token = self.session.liveliness().declare_token(keys.rover_alive(cfg.rover_id))
        # Live, a frame that meets a congested link is dropped: the rover must never wait on
        # the network. A replay at --speed max has one frame in flight and must lose none: a
        # router that drops a frame's fragments on its way to the mapper (its queue full for a
        # moment, as on a loaded host) while the encoder gets them leaves tiles with no frame.
        replay = math.isinf(cfg.speed)
        frames = self.session.declare_publisher(
            keys.frame(cfg.rover_id), encoding=zenoh.Encoding(wire.encoding_of(wire.Frame)),
            congestion_control=(zenoh.CongestionControl.BLOCK if replay
                                else zenoh.CongestionControl.DROP))
        corrections = declare_correction_publisher(self.session, keys, cfg.rover_id)
        updates = (declare_update_subscriber(self.session, keys, self._on_update,
                                             self._on_update_miss)
                   if replay else None)
        health = HealthResponder(self.session, keys, "bridge", cfg.rover_id,
                                 lambda: {**vars(self.stats), "put_ms_max": int(
                                     self.stats.put_ms_max), **source.stats()})
        self._wait_for_subscribers(frames, stop)
        start_wall = time.monotonic()
        first_stamp: float | None = None
        last_progress = start_wall
        bar = progress(total=_length(source, cfg.max_frames), desc=cfg.rover_id, unit="frame")
        try:
            for frame in source:
                if stop.is_set() or (cfg.max_frames is not None
                                     and self.stats.frames_sent >= cfg.max_frames):
                    break
                if first_stamp is None:
                    first_stamp = frame.stamp_s
                if math.isinf(cfg.speed):
                    self._wait_for_window(frame.seq, stop)
                else:
                    due = start_wall + (frame.stamp_s - first_stamp) / cfg.speed
                    stop.wait(max(0.0, due - time.monotonic()))
                correction = frame.correction_message(cfg.rover_id, applies_from_s=None)
                if correction is not None:
                    corrections.put(wire.encode(correction))
                    self.stats.corrections_sent += 1
                payload = wire.encode(frame.to_wire(cfg.rover_id, cfg.jpeg_quality,
                                                    self.stream_id))
                put_start = time.perf_counter()
                frames.put(payload)
                self.stats.put_ms_max = max(self.stats.put_ms_max,
                                            (time.perf_counter() - put_start) * 1e3)
                self.stats.frames_sent += 1
                bar.update()
                if on_frame is not None:
                    on_frame(frame.seq)
                now = time.monotonic()
                if now - last_progress >= cfg.progress_interval_s:
                    logger.info("%s: %d frames sent (%s)", cfg.rover_id, self.stats.frames_sent,
                                source.stats())
                    last_progress = now
        finally:
            bar.close()
            if updates is not None:
                for entity in reversed(updates):
                    entity.undeclare()
            health.close()
            frames.undeclare()
            corrections.undeclare()
            token.undeclare()
        logger.info("%s: done, %d frames sent, put_ms_max %.3f, source %s", cfg.rover_id,
                    self.stats.frames_sent, self.stats.put_ms_max, source.stats())
        return self.stats

    def _wait_for_subscribers(self, frames: zenoh.Publisher, stop: threading.Event) -> None:
        """Give the network up to `subscriber_wait_s` to route our frames somewhere: a put
        before any subscriber is known goes nowhere, and a replay would lose its first frames."""
        deadline = time.monotonic() + self.config.subscriber_wait_s
        while not frames.matching_status.matching and not stop.is_set():
            if time.monotonic() >= deadline:
                logger.warning("%s: no subscriber to our frames yet; streaming anyway",
                               self.config.rover_id)
                return
            stop.wait(0.05)

    def _wait_for_window(self, seq: int, stop: threading.Event) -> None:
        deadline = time.monotonic() + self.config.in_flight_timeout_s
        with self._acked:
            while (self.stats.frames_sent - self.stats.frames_acknowledged
                   >= self.config.max_in_flight) and not stop.is_set():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    self.stats.in_flight_timeouts += 1
                    # The pipeline lost a frame (or the link was down): forget what is in
                    # flight rather than stall on it.
                    self.stats.frames_acknowledged = self.stats.frames_sent
                    return
                self._acked.wait(remaining)


def _length(source: FrameSource, max_frames: int | None) -> int | None:
    """Frames the bridge will send, where the source knows (a recording; not a live topic)."""
    try:
        total = len(source)  # type: ignore[arg-type]
    except TypeError:
        return max_frames
    return total if max_frames is None else min(total, max_frames)
