"""The bridge: a rover's frames from a source onto Zenoh, paced by sensor time (no torch here).

Publishing never blocks on a slow consumer: frames go out with congestion control DROP, so under
load the network drops the older sample and the newest wins. At `--speed max` the bridge keeps at
most `max_in_flight` frames ahead of the map's update events for this rover, so a replay runs as
fast as the pipeline takes it and loses nothing, however slow the encoder: it waits as long as
the pipeline works (`PipelineWatch`: the encoders' and the mapper's liveliness, their queues),
and gives a frame up only when a service is gone or the whole pipeline has gone idle without
fusing it (a service dropped it, and counted it), counting it by reason. At the end the bridge
says what became of its frames: sent = fused + given up (by reason) + unacknowledged.

Corrections (map <- odom, corrected trajectories) must never be lost and never hold the frames
up: the frame loop hands them to a sender thread through a bounded queue (`CorrectionSender`),
which puts them reliably (BLOCK) on advanced publishers whose caches let the mapper recover
those sent while the link was down; each put is timed, and at the end the queue is drained
for at most `correction_drain_s`. Nothing is dropped unless the queue overflows (counted).
"""

from __future__ import annotations

import collections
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
from crossmaps.shared.client import MapClient
from crossmaps.shared.health import HealthResponder, with_prefix
from crossmaps.shared.metrics import Series, service_registry
from crossmaps.shared.progress import progress

if TYPE_CHECKING:
    from prometheus_client.registry import CollectorRegistry

logger = logging.getLogger(__name__)

CORRECTION_CACHE_SAMPLES = 64
"""Corrections a rover keeps for a mapper that missed some (sent while the router was down)."""
TRAJECTORY_CACHE_SAMPLES = 16
"""Trajectory corrections kept likewise (each up to `wire.MAX_TRAJECTORY_POSES` poses)."""
HEARTBEAT_S = 0.5
"""Heartbeat of the correction publisher: how a mapper notices a correction it never got."""
CORRECTION_QUEUE = 1024
"""Corrections waiting for the sender thread; past this the oldest is dropped (and counted)."""


def declare_correction_publisher(session: zenoh.Session, keys: wire.Keys, rover_id: str,
                                 trajectory: bool = False) -> zext.AdvancedPublisher:
    """A rover's map <- odom corrections (or its trajectory corrections), cached with heartbeat
    miss detection so that one put while the router is down still reaches the mapper when the
    link is back (the mapper's advanced subscriber recovers it). Pairs with the mapper's
    correction subscribers."""
    kind = wire.TrajectoryCorrection if trajectory else wire.MapCorrection
    return zext.declare_advanced_publisher(
        session, keys.trajectory(rover_id) if trajectory else keys.correction(rover_id),
        encoding=zenoh.Encoding(wire.encoding_of(kind)),
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
        cache=zext.CacheConfig(TRAJECTORY_CACHE_SAMPLES if trajectory
                               else CORRECTION_CACHE_SAMPLES),
        sample_miss_detection=zext.MissDetectionConfig(heartbeat=HEARTBEAT_S),
        publisher_detection=True)


def declare_frame_publisher(session: zenoh.Session, keys: wire.Keys, rover_id: str,
                            cache_samples: int, replay: bool) -> zext.AdvancedPublisher:
    """A rover's frames, the last `cache_samples` kept (`put` only adds to memory: it never
    waits for a subscriber), with sequence numbers and heartbeats: a mapper shard restarted
    from its map file recovers the frames it missed, in order, from the cache. Live, a frame
    that meets a congested link is dropped (the rover must never wait on the network; a
    subscriber with recovery fetches it from the cache); a replay at --speed max has one frame
    in flight and must lose none (BLOCK: a router that drops a frame's fragments on its way to
    the mapper, its queue full for a moment as on a loaded host, while the encoder gets them
    leaves tiles with no frame)."""
    return zext.declare_advanced_publisher(
        session, keys.frame(rover_id), encoding=zenoh.Encoding(wire.encoding_of(wire.Frame)),
        congestion_control=(zenoh.CongestionControl.BLOCK if replay
                            else zenoh.CongestionControl.DROP),
        cache=zext.CacheConfig(cache_samples),
        sample_miss_detection=zext.MissDetectionConfig(heartbeat=HEARTBEAT_S),
        publisher_detection=True)


class CorrectionSender:
    """Puts a rover's corrections on a thread of its own, in order, so that the frame loop
    never waits for them: `send` only queues (at most `capacity`, the oldest dropped and
    counted past that); the thread's puts are reliable and cached (`declare_correction_
    publisher`) and timed (`put_ms_max`). `close` drains what is queued for at most
    `drain_s`, then counts the rest as dropped."""

    def __init__(self, session: zenoh.Session, keys: wire.Keys, rover_id: str,
                 capacity: int = CORRECTION_QUEUE) -> None:
        self._publishers = {False: declare_correction_publisher(session, keys, rover_id),
                            True: declare_correction_publisher(session, keys, rover_id, True)}
        self._queue: collections.deque[tuple[bool, bytes]] = collections.deque()
        self._capacity = capacity
        self._ready = threading.Condition()
        self._closing = False
        self.sent = 0
        self.trajectories_sent = 0
        self.dropped = 0
        self.put_ms_max = 0.0
        self._busy = False
        self._thread = threading.Thread(target=self._run, name="bridge-corrections",
                                        daemon=True)
        self._thread.start()

    def send(self, message: wire.MapCorrection | wire.TrajectoryCorrection) -> None:
        """Queue a correction (never blocks)."""
        payload = wire.encode(message)
        with self._ready:
            if len(self._queue) >= self._capacity:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append((isinstance(message, wire.TrajectoryCorrection), payload))
            self._ready.notify()

    def pending(self) -> int:
        with self._ready:
            return len(self._queue) + self._busy

    def _run(self) -> None:
        while True:
            with self._ready:
                while not self._queue and not self._closing:
                    self._ready.wait()
                if not self._queue:
                    return
                trajectory, payload = self._queue.popleft()
                self._busy = True
            start = time.perf_counter()
            try:
                self._publishers[trajectory].put(payload)
            except zenoh.ZError:
                logger.exception("correction put failed")
                with self._ready:
                    self.dropped += 1
            else:
                with self._ready:
                    self.sent += 1
                    self.trajectories_sent += trajectory
            finally:
                with self._ready:
                    self._busy = False
                    self.put_ms_max = max(self.put_ms_max, (time.perf_counter() - start) * 1e3)
                    self._ready.notify_all()

    def close(self, drain_s: float = 10.0) -> None:
        deadline = time.monotonic() + drain_s
        with self._ready:
            while (self._queue or self._busy) and time.monotonic() < deadline:
                self._ready.wait(max(0.0, deadline - time.monotonic()))
            self.dropped += len(self._queue)
            self._queue.clear()
            self._closing = True
            self._ready.notify_all()
        self._thread.join(timeout=max(1.0, deadline - time.monotonic()))
        for publisher in self._publishers.values():
            publisher.undeclare()


def declare_update_subscriber(
        session: zenoh.Session, keys: wire.Keys, on_sample: Callable[[zenoh.Sample], None],
        on_miss: Callable[[zext.Miss], None]) -> tuple[zext.AdvancedSubscriber,
                                                       zext.SampleMissListener]:
    """The mapper's update events, recovered from its cache after a reconnection; `on_miss`
    hears of those that could not be. No history: old events are not acknowledgements."""
    subscriber = zext.declare_advanced_subscriber(
        session, keys.map_update(), on_sample, recovery=zext.RecoveryConfig(heartbeat=True))
    return subscriber, subscriber.sample_miss_listener(on_miss)


GIVE_UP_REASONS = ("encoder_gone", "mapper_gone", "pipeline_idle")
"""Why a `--speed max` bridge stops waiting for a frame's acknowledgement."""
ACK_TRACKED = 8192
"""Frames whose acknowledgement the bridge still matches; older ones stay unacknowledged."""


class PipelineWatch:
    """What a `--speed max` bridge knows of the pipeline its frames go through: whether an
    encoder and the mapper hold liveliness tokens (subscribed with history, so kept current at
    no cost), and, asked, whether any of them has work in hand (their health: an encoder's
    frames waiting for a batch or inside the model, the mapper's work queue and the frames and
    tiles its join holds). A service that does not answer counts as busy: unknown is not idle."""

    def __init__(self, session: zenoh.Session, keys: wire.Keys,
                 health_timeout_s: float = 1.0) -> None:
        self._client = MapClient(session, keys.prefix)
        self._health_timeout_s = health_timeout_s
        self._lock = threading.Lock()
        self._encoders: set[str] = set()
        self._mapper = False
        liveliness = session.liveliness()
        self._subscribers = [
            liveliness.declare_subscriber(keys.encoder_alive(wire.ANY), self._on_encoder,
                                          history=True),
            liveliness.declare_subscriber(keys.mapper_alive(), self._on_mapper, history=True)]

    def _on_encoder(self, sample: zenoh.Sample) -> None:
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._encoders.discard(str(sample.key_expr))
            else:
                self._encoders.add(str(sample.key_expr))

    def _on_mapper(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._mapper = sample.kind != zenoh.SampleKind.DELETE

    def missing(self) -> str | None:
        """"encoder_gone" when no encoder is alive, "mapper_gone" without a mapper, else None."""
        with self._lock:
            if not self._encoders:
                return "encoder_gone"
            return None if self._mapper else "mapper_gone"

    def busy(self) -> bool:
        """Whether an encoder or the mapper has a frame in hand (or does not say)."""
        with self._lock:
            encoders = len(self._encoders)
        answers = {"encoder": self._client.health("encoder", self._health_timeout_s),
                   "mapper": self._client.health("mapper", self._health_timeout_s)}
        if len(answers["encoder"]) < encoders or not answers["mapper"]:
            return True
        work = (("encoder", ("pending_frames", "running_frames")),
                ("mapper", ("queue", "join_pending")))
        return any(h.counters.get(name, 0) > 0 for service, names in work
                   for h in answers[service] for name in names)

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


@dataclass(frozen=True)
class BridgeConfig:
    rover_id: str
    speed: float = 1.0
    """Replay speed relative to sensor time; math.inf = as fast as the pipeline takes it."""
    key_prefix: str = wire.DEFAULT_PREFIX
    jpeg_quality: int = 90
    max_in_flight: int = 1
    """At --speed max: frames sent ahead of the map's acknowledgement."""
    progress_check_s: float = 1.0
    """At --speed max, while the window is full: how often the pipeline is looked at."""
    service_gone_s: float = 5.0
    """At --speed max: with no encoder or no mapper alive this long, the frames in flight are
    given up (counted as encoder_gone or mapper_gone)."""
    idle_checks: int = 3
    """At --speed max: this many looks in a row at a pipeline with nothing in hand and no
    acknowledgement of any rover, and the frames in flight are given up (pipeline_idle: a
    service dropped them, and counted them)."""
    progress_interval_s: float = 5.0
    max_frames: int | None = None
    """Stop after this many frames (None: the whole source)."""
    subscriber_wait_s: float = 5.0
    """At start, how long to wait for a subscriber of our frames (an encoder, the mapper)."""
    correction_drain_s: float = 10.0
    """At the end, how long queued corrections may take to go out."""
    frame_cache_samples: int = 128
    """Frames the frame publisher keeps (`declare_frame_publisher`) for a mapper shard that
    restarted or lost some on the way (its advanced subscriber asks for them): 12.8 s at
    10 Hz. A frame is its JPEG colour and encoded depth: 6-14 kB at the simulator's 160 x 120,
    at most ~140 kB at 320 x 240, so 128 cost at most ~18 MB of the rover's memory."""

    def __post_init__(self) -> None:
        wire.validate_rover_id(self.rover_id)
        if not self.speed > 0:
            raise ValueError("speed must be > 0 (math.inf for max)")
        if self.frame_cache_samples < 1:
            raise ValueError("frame_cache_samples must be >= 1")


@dataclass
class BridgeStats:
    """What the bridge did. `frames_sent` = `frames_acknowledged` (the mapper fused them) +
    the `given_up_*` (by reason) + `frames_unacknowledged` (`account`)."""

    frames_sent: int = 0
    corrections_sent: int = 0
    """Corrections (map <- odom and trajectories) put on the network."""
    trajectories_sent: int = 0
    corrections_dropped: int = 0
    """Corrections lost to an overflowing queue or a failed put (never silently)."""
    correction_put_ms_max: float = 0.0
    frames_acknowledged: int = 0
    """Frames of this bridge the mapper reported fused."""
    given_up_encoder_gone: int = 0
    given_up_mapper_gone: int = 0
    given_up_pipeline_idle: int = 0
    """At --speed max: frames no longer waited for, by reason (`GIVE_UP_REASONS`)."""
    updates_missed: int = 0
    """Map-update events lost beyond recovery (the update subscriber's miss listener)."""
    put_ms_max: float = 0.0

    @property
    def frames_given_up(self) -> int:
        return sum(getattr(self, f"given_up_{reason}") for reason in GIVE_UP_REASONS)

    @property
    def frames_unacknowledged(self) -> int:
        """Sent, neither acknowledged nor given up: in flight, or dropped by a service (its
        counters say why) at live speed."""
        return self.frames_sent - self.frames_acknowledged - self.frames_given_up

    def account(self) -> str:
        """What became of the frames sent, adding up."""
        given_up = ", ".join(f"{reason} {getattr(self, f'given_up_{reason}')}"
                             for reason in GIVE_UP_REASONS)
        return (f"{self.frames_sent} frames sent = {self.frames_acknowledged} fused + "
                f"{self.frames_given_up} given up ({given_up}) + "
                f"{self.frames_unacknowledged} unacknowledged")


METRICS = (
    Series("frames_sent", "crossmaps_bridge_frames_sent_total", "Frames published."),
    Series("corrections_sent", "crossmaps_bridge_corrections_sent_total",
           "Map <- odom corrections published."),
    Series("frames_acknowledged", "crossmaps_bridge_frames_acknowledged_total",
           "Frames of this bridge the mapper reported fused."),
    Series("given_up_encoder_gone", "crossmaps_bridge_given_up_encoder_gone_total",
           "Frames no longer waited for: no encoder alive (at --speed max)."),
    Series("given_up_mapper_gone", "crossmaps_bridge_given_up_mapper_gone_total",
           "Frames no longer waited for: no mapper alive (at --speed max)."),
    Series("given_up_pipeline_idle", "crossmaps_bridge_given_up_pipeline_idle_total",
           "Frames no longer waited for: the pipeline idle without them (at --speed max)."),
    Series("updates_missed", "crossmaps_bridge_updates_missed_total",
           "Map-update events lost beyond recovery (at --speed max)."),
    Series("put_ms_max", "crossmaps_bridge_put_seconds_max", "The longest put of a frame.",
           kind="gauge", scale=1e-3),
    Series("trajectories_sent", "crossmaps_bridge_trajectories_sent_total",
           "Trajectory corrections published."),
    Series("corrections_dropped", "crossmaps_bridge_corrections_dropped_total",
           "Corrections lost to an overflowing queue or a failed put."),
    Series("correction_put_ms_max", "crossmaps_bridge_correction_put_seconds_max",
           "The longest put of a correction.", kind="gauge", scale=1e-3),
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
        self._unacknowledged: dict[int, str | None] = {}
        """seq -> None while in flight, or the reason it was given up; insertion order."""
        self._updates_seen = 0
        """Map updates of any rover: the pipeline at work."""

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
        with self._acked:
            self._updates_seen += 1
            if update.rover_id != self.config.rover_id or update.seq not in self._unacknowledged:
                return  # another rover's, or an event of an earlier stream of ours
            reason = self._unacknowledged.pop(update.seq)
            self.stats.frames_acknowledged += 1
            if reason is not None:  # given up, and fused after all
                setattr(self.stats, f"given_up_{reason}",
                        getattr(self.stats, f"given_up_{reason}") - 1)
            self._acked.notify_all()

    def _sent(self, seq: int) -> None:
        with self._acked:
            self._unacknowledged[seq] = None
            self.stats.frames_sent += 1
            while len(self._unacknowledged) > ACK_TRACKED:
                del self._unacknowledged[next(iter(self._unacknowledged))]

    def _in_flight(self) -> int:
        return (self.stats.frames_sent - self.stats.frames_acknowledged
                - self.stats.frames_given_up)

    def _give_up(self, reason: str) -> None:
        """Stop waiting for every frame in flight (lock held), counting them under `reason`."""
        given = [seq for seq, why in self._unacknowledged.items() if why is None]
        for seq in given:
            self._unacknowledged[seq] = reason
        setattr(self.stats, f"given_up_{reason}",
                getattr(self.stats, f"given_up_{reason}") + self._in_flight())
        logger.warning("%s: gave up %d frames in flight (%s)", self.config.rover_id,
                       len(given), reason)

    def _on_update_miss(self, miss: zext.Miss) -> None:
        with self._acked:
            self.stats.updates_missed += miss.nb

    def run(self, source: FrameSource, stop: threading.Event | None = None,
            on_frame: Callable[[int], None] | None = None) -> BridgeStats:
        """Publish every frame of `source`; returns the counts."""
        stop = stop or threading.Event()
        cfg, keys = self.config, self.keys
        token = self.session.liveliness().declare_token(keys.rover_alive(cfg.rover_id))
        replay = math.isinf(cfg.speed)
        frames = declare_frame_publisher(self.session, keys, cfg.rover_id,
                                         cfg.frame_cache_samples, replay)
        # Never put on: its matching status says whether our frames reach a subscriber.
        matching = self.session.declare_publisher(keys.frame(cfg.rover_id))
        corrections = CorrectionSender(self.session, keys, cfg.rover_id)
        # Acknowledgements are heard at any speed (the account at the end); only a replay
        # waits for them, watching the pipeline meanwhile.
        updates = declare_update_subscriber(self.session, keys, self._on_update,
                                            self._on_update_miss)
        watch = PipelineWatch(self.session, keys) if replay else None

        def counters() -> dict[str, int]:
            self._count_corrections(corrections)
            return {**vars(self.stats), "put_ms_max": int(self.stats.put_ms_max),
                    "correction_put_ms_max": int(self.stats.correction_put_ms_max),
                    "corrections_pending": corrections.pending(), **source.stats()}

        health = HealthResponder(self.session, keys, "bridge", cfg.rover_id, counters)
        self._wait_for_subscribers(matching, stop, watch)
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
                if watch is not None:
                    self._wait_for_window(stop, watch, cfg.max_in_flight)
                else:
                    due = start_wall + (frame.stamp_s - first_stamp) / cfg.speed
                    stop.wait(max(0.0, due - time.monotonic()))
                for correction in (frame.correction_message(cfg.rover_id),
                                   frame.trajectory_message(cfg.rover_id)):
                    if correction is not None:
                        corrections.send(correction)
                payload = wire.encode(frame.to_wire(cfg.rover_id, cfg.jpeg_quality,
                                                    self.stream_id))
                put_start = time.perf_counter()
                self._sent(frame.seq)  # before the put: its acknowledgement may come at once
                frames.put(payload)
                self.stats.put_ms_max = max(self.stats.put_ms_max,
                                            (time.perf_counter() - put_start) * 1e3)
                bar.update()
                if on_frame is not None:
                    on_frame(frame.seq)
                now = time.monotonic()
                if now - last_progress >= cfg.progress_interval_s:
                    logger.info("%s: %d frames sent (%s)", cfg.rover_id, self.stats.frames_sent,
                                source.stats())
                    last_progress = now
            if watch is not None:
                self._wait_for_window(stop, watch, 1)  # the last frames' acknowledgements
        finally:
            bar.close()
            if watch is not None:
                watch.close()
            for entity in reversed(updates):
                entity.undeclare()
            health.close()
            matching.undeclare()
            frames.undeclare()
            corrections.close(cfg.correction_drain_s)
            self._count_corrections(corrections)
            token.undeclare()
        logger.info("%s: done, %s; put_ms_max %.3f, source %s", cfg.rover_id,
                    self.stats.account(), self.stats.put_ms_max, source.stats())
        return self.stats

    def _count_corrections(self, sender: CorrectionSender) -> None:
        self.stats.corrections_sent = sender.sent
        self.stats.trajectories_sent = sender.trajectories_sent
        self.stats.corrections_dropped = sender.dropped
        self.stats.correction_put_ms_max = sender.put_ms_max

    def _wait_for_subscribers(self, frames: zenoh.Publisher, stop: threading.Event,
                              watch: PipelineWatch | None) -> None:
        """Give the network up to `subscriber_wait_s` to route our frames somewhere: a put
        before any subscriber is known goes nowhere, and a replay would lose its first frames.
        A replay waits for an encoder and the mapper too (their tokens follow their
        subscriptions): one subscriber alone, the mapper, orphaned the first frame."""
        deadline = time.monotonic() + self.config.subscriber_wait_s
        while not stop.is_set() and not (frames.matching_status.matching and (
                watch is None or watch.missing() is None)):
            if time.monotonic() >= deadline:
                logger.warning("%s: no subscriber to our frames yet; streaming anyway",
                               self.config.rover_id)
                return
            stop.wait(0.05)

    def _wait_for_window(self, stop: threading.Event, watch: PipelineWatch, room: int) -> None:
        """Block until fewer than `room` frames are in flight, for as long as the pipeline
        works on them: a frame is given up only when a service has been gone for
        `service_gone_s` or the pipeline was idle without it at `idle_checks` looks in a row."""
        cfg = self.config
        idle = 0
        gone_since: float | None = None
        while not stop.is_set():
            with self._acked:
                if self._in_flight() < room:
                    return
                seen = self._updates_seen
                self._acked.wait(cfg.progress_check_s)
                if self._in_flight() < room:
                    return
                progressed = self._updates_seen != seen
            missing = watch.missing()
            if missing is not None:
                now = time.monotonic()
                gone_since = now if gone_since is None else gone_since
                if now - gone_since >= cfg.service_gone_s:
                    with self._acked:
                        self._give_up(missing)
                    return
                continue
            gone_since = None
            if progressed or watch.busy():
                idle = 0
                continue
            idle += 1
            if idle >= cfg.idle_checks:
                with self._acked:
                    self._give_up("pipeline_idle")
                return


def _length(source: FrameSource, max_frames: int | None) -> int | None:
    """Frames the bridge will send, where the source knows (a recording; not a live topic)."""
    try:
        total = len(source)  # type: ignore[arg-type]
    except TypeError:
        return max_frames
    return total if max_frames is None else min(total, max_frames)
