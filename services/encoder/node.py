"""The encoder service: every rover's frames in, tile embeddings out, text embeddings on demand.

Several encoder processes share one stream without coordination messages: each announces itself
with a liveliness token, watches the others', and encodes only the frames whose (rover, seq) hash
falls to its rank among the live encoders, so in steady state each frame is encoded exactly once
(the mapper counts a duplicate, and a frame nobody encoded as an orphan, while membership changes).
Within its share, each rover's frames wait in a small bounded queue (`BatcherConfig.
per_key_frames`): a burst is encoded, and only past the bound does the rover's oldest waiting
frame make way (counted as `drop.superseded`); with `max_queue_wait_ms`, a frame that waited
longer is given up unencoded (`drop.stale`: on an overloaded host the mapper's join has let its
frame go). Frames of all rovers are batched together, and so are the texts of the questions
that arrive while the text model is busy.
"""

from __future__ import annotations

import logging
import os
import queue
import re
import socket
import threading
import time
import zlib
from collections import OrderedDict
from concurrent.futures import CancelledError, Future
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import zenoh
import zenoh.ext as zext

from crossmaps.services.encoder.batching import (
    BatcherConfig,
    BatcherError,
    MicroBatcher,
    StaleFrameError,
)
from crossmaps.services.encoder.embedder import Embedder, FrameForEncoding
from crossmaps.shared import wire
from crossmaps.shared.config import TilingConfig
from crossmaps.shared.health import HealthResponder, with_prefix
from crossmaps.shared.metrics import Series, service_registry
from crossmaps.shared.tiles import TileLayout
from crossmaps.shared.transport import refuse_queued

if TYPE_CHECKING:
    from prometheus_client.registry import CollectorRegistry

logger = logging.getLogger(__name__)

TEXT_BATCH = 64
"""Most texts embedded by one call of the text model."""
HEARTBEAT_S = 0.5
"""Heartbeat of the tiles publishers: how a mapper shard notices tiles it never got."""


def default_encoder_id() -> str:
    host = re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname())[:40] or "host"
    return f"enc-{host}-{os.getpid()}"


@dataclass(frozen=True)
class EncoderConfig:
    encoder_id: str = field(default_factory=default_encoder_id)
    key_prefix: str = wire.DEFAULT_PREFIX
    tiling: TilingConfig = field(default_factory=TilingConfig)
    batch: BatcherConfig = field(default_factory=BatcherConfig)
    text_dtype: str = "float32"
    stop_timeout_s: float = 0.5
    """How long a stopping encoder waits for the batch inside the model (a CPU CLIP takes
    seconds a frame): frames still waiting are dropped at once, and a batch still running
    after this is abandoned with the process, so that SIGINT/SIGTERM stop it within a second."""

    tiles_cache_samples: int = 128
    """Tile sets each rover's tiles publisher keeps for a mapper shard that restarted or lost
    some on the way (its advanced subscriber asks for them; pairs with the bridge's
    `frame_cache_samples`). One is tile_count x dim float16: the default layout's 160 tiles
    of 512 are 164 kB, so 128 cost ~21 MB per rover (at most `TILE_PUBLISHERS` rovers)."""

    def __post_init__(self) -> None:
        wire.Keys(self.key_prefix).encoder_alive(self.encoder_id)  # validates the id
        if self.tiles_cache_samples < 1:
            raise ValueError("tiles_cache_samples must be >= 1")


TILE_PUBLISHERS = 32
"""Rovers whose tiles publishers (and caches) an encoder keeps, twice the 16-rover fleet the
mapper's join is sized for (~670 MB of caches at most, at dim 512); past this the one that
published least recently is undeclared (its cache with it)."""


def owner_rank(rover_id: str, seq: int, encoders: int) -> int:
    """Which of `encoders` live encoders (sorted by id) encodes a frame."""
    return zlib.crc32(f"{rover_id}/{seq}".encode()) % encoders


METRICS = (
    Series("frames_encoded", "crossmaps_encoder_frames_encoded_total",
           "Frames whose tile embeddings this encoder published."),
    Series("frames_other_shard", "crossmaps_encoder_frames_other_shard_total",
           "Frames left to another live encoder (its share of the stream)."),
    Series("batches", "crossmaps_encoder_batches_total", "Batches of tiles through the model."),
    Series("tiles_done", "crossmaps_encoder_tiles_total", "Tiles embedded."),
    Series("tiles_per_s", "crossmaps_encoder_tiles_per_second",
           "Tiles embedded per second, lately.", kind="gauge"),
    Series("batch_fill_percent", "crossmaps_encoder_batch_fill_ratio",
           "How full the model's batches are, lately (1 = every batch full).", kind="gauge",
           scale=0.01),
    Series("queue_wait_p50_us", "crossmaps_encoder_queue_wait_p50_seconds",
           "Median wait of a frame for its batch, lately.", kind="gauge", scale=1e-6),
    Series("queue_wait_p99_us", "crossmaps_encoder_queue_wait_p99_seconds",
           "99th percentile of a frame's wait for its batch, lately.", kind="gauge", scale=1e-6),
    Series("pending_frames", "crossmaps_encoder_pending_frames",
           "Frames waiting for a batch now.", kind="gauge"),
    Series("running_frames", "crossmaps_encoder_running_frames",
           "Frames of the batch inside the model now.", kind="gauge"),
    Series("text_batches", "crossmaps_encoder_text_batches_total", "Calls of the text model."),
    Series("texts_embedded", "crossmaps_encoder_texts_embedded_total", "Texts embedded."),
    Series("drop.", "crossmaps_encoder_dropped_total", "Payloads and frames dropped, by reason.",
           prefix=True, label="reason"),
)
"""The encoder's health counters as Prometheus metrics (`shared/metrics.py`)."""


class EncoderNode:
    def __init__(self, session: zenoh.Session, embedder: Embedder, config: EncoderConfig) -> None:
        self.session = session
        self.embedder = embedder
        self.config = config
        self.keys = wire.Keys(config.key_prefix)
        self.drops = wire.DropCounter()
        self.batcher = MicroBatcher(embedder, config.batch)
        self._peers: set[str] = {config.encoder_id}
        self._peers_lock = threading.Lock()
        self._layouts: dict[tuple[int, int], TileLayout] = {}
        self._declared: list = []
        self._tiles: OrderedDict[str, zext.AdvancedPublisher] = OrderedDict()
        """Each rover's tiles publisher, the most recently used last."""
        self._tiles_lock = threading.Lock()
        self.frames_encoded = 0
        self.frames_skipped_other_shard = 0
        self.text_batches = 0
        self.texts_embedded = 0
        self.batch_abandoned = False
        """Whether `close` left a batch inside the model (see `EncoderConfig.stop_timeout_s`)."""
        self._text_queries: queue.Queue[zenoh.Query] = queue.Queue()
        self._stop = threading.Event()
        self._text_worker = threading.Thread(target=self._run_text, name="encoder-text",
                                             daemon=True)

    def start(self) -> EncoderNode:
        keys, s = self.keys, self.session
        self._declared += [
            s.liveliness().declare_subscriber(keys.encoder_alive(wire.ANY), self._on_peer,
                                              history=True),
            s.declare_subscriber(keys.frame(wire.ANY), self._on_frame),
            s.declare_queryable(keys.encoder_text(), self._on_text),
        ]
        # Alive once it subscribes: a replaying bridge that sees the token may send at once.
        self._token = s.liveliness().declare_token(keys.encoder_alive(self.config.encoder_id))
        self._text_worker.start()
        self._health = HealthResponder(s, keys, "encoder", self.config.encoder_id, self.counters)
        logger.info("encoder %s ready (%s, dim %d)", self.config.encoder_id,
                    self.embedder.model_id, self.embedder.dim)
        return self

    def counters(self) -> dict[str, int]:
        stats = self.batcher.stats()
        return {"frames_encoded": self.frames_encoded,
                "frames_other_shard": self.frames_skipped_other_shard,
                "batches": stats.batches, "tiles_done": stats.tiles_done,
                "tiles_per_s": int(stats.tiles_per_s),
                "batch_fill_percent": int(100 * stats.batch_fill),
                "queue_wait_p50_us": int(1000 * stats.queue_wait_p50_ms),
                "queue_wait_p99_us": int(1000 * stats.queue_wait_p99_ms),
                "pending_frames": stats.pending_frames, "running_frames": stats.running_frames,
                "text_batches": self.text_batches, "texts_embedded": self.texts_embedded,
                **with_prefix("drop", self.drops.snapshot())}

    def metrics_registry(self) -> CollectorRegistry:
        """The encoder's Prometheus metrics: its health counters (`METRICS`), the process's."""
        return service_registry("encoder", self.config.encoder_id, self.counters, METRICS)

    def close(self) -> None:
        """Stop within about `stop_timeout_s`: no new frames or questions, frames waiting for
        a batch dropped (logged), the batch in the model waited for only that long."""
        self._stop.set()
        self._health.close()
        for entity in self._declared:
            entity.undeclare()
        self._declared.clear()
        cancelled = self.batcher.close(self.config.stop_timeout_s, cancel_pending=True)
        self.batch_abandoned = self.batcher.running()
        if cancelled:
            logger.info("encoder stopping: %d frames waiting for a batch dropped", cancelled)
        if self._text_worker.is_alive():
            self._text_worker.join(timeout=self.config.stop_timeout_s)
        refuse_queued(self._text_queries, "the encoder is closing")
        with self._tiles_lock:
            for publisher in self._tiles.values():
                publisher.undeclare()
            self._tiles.clear()
        self._token.undeclare()

    def __enter__(self) -> EncoderNode:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- membership ---------------------------------------------------------------------

    def _on_peer(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        peer = parts[-2] if len(parts) >= 2 else ""
        with self._peers_lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._peers.discard(peer)
                self._peers.add(self.config.encoder_id)
            else:
                self._peers.add(peer)
        logger.info("encoders alive: %s", sorted(self._peers))

    def owns(self, rover_id: str, seq: int) -> bool:
        with self._peers_lock:
            peers = sorted(self._peers)
        return peers[owner_rank(rover_id, seq, len(peers))] == self.config.encoder_id

    # -- frames -------------------------------------------------------------------------

    def _on_frame(self, sample: zenoh.Sample) -> None:
        try:
            frame = wire.decode(sample.payload.to_bytes(), wire.Frame)
            if self.keys.rover_id_from_key(str(sample.key_expr)) != frame.rover_id:
                raise wire.WireError("rover_id", "payload rover_id differs from its key")
        except wire.WireError as exc:
            self.drops.record(exc)
            return
        if not self.owns(frame.rover_id, frame.seq):
            self.frames_skipped_other_shard += 1
            return
        try:
            item = FrameForEncoding(rgb=frame.decode_rgb(),
                                    class_image=frame.decode_class_image(),
                                    class_names=frame.class_names, stamp_s=frame.stamp_s)
        except wire.WireError as exc:
            self.drops.record(exc)
            return
        size = (frame.intrinsics.width, frame.intrinsics.height)
        layout = self._layouts.get(size)
        if layout is None:
            layout = self._layouts[size] = TileLayout.from_config(self.config.tiling, *size)
        started = time.perf_counter()
        try:
            future = self.batcher.submit(item, layout, key=frame.rover_id)
        except BatcherError:
            self.drops.add("overloaded")
            return
        future.add_done_callback(lambda f: self._publish(f, frame, layout, started))

    def _publish(self, future: Future, frame: wire.Frame, layout: TileLayout,
                 started: float) -> None:
        if self._stop.is_set():
            return  # stopping: the session is closing (the cancelled frames are logged)
        try:
            embeddings = future.result()
        except CancelledError:
            self.drops.add("superseded")  # a newer frame of the same rover replaced it
            return
        except StaleFrameError:
            self.drops.add("stale")  # it waited past max_queue_wait_ms: its frame is gone
            return
        except Exception as exc:
            logger.warning("encoding %s/%d failed: %s", frame.rover_id, frame.seq, exc)
            self.drops.add("encode_error")
            return
        message = wire.TileEmbeddings.build(
            rover_id=frame.rover_id, seq=frame.seq, stamp_s=frame.stamp_s,
            model_id=self.embedder.model_id, layout=layout, embeddings=embeddings,
            encoder_id=self.config.encoder_id, encode_ms=(time.perf_counter() - started) * 1e3,
            stream_id=frame.stream_id)
        with self._tiles_lock:
            if self._stop.is_set():
                return
            self._tiles_publisher(frame.rover_id).put(wire.encode(message))
        self.frames_encoded += 1

    def _tiles_publisher(self, rover_id: str) -> zext.AdvancedPublisher:
        """A rover's tiles publisher (the caller holds `_tiles_lock`), cached with heartbeat
        miss detection so that a restarted mapper shard recovers the tiles of the frames it
        missed (`EncoderConfig.tiles_cache_samples`). BLOCK: tiles dropped on a congested
        link orphan a frame that crossed the rover's link (a replay's window then waits on
        it for nothing); waiting here holds the model back only as long as the mapper cannot
        take more anyway."""
        publisher = self._tiles.get(rover_id)
        if publisher is not None:
            self._tiles.move_to_end(rover_id)
            return publisher
        while len(self._tiles) >= TILE_PUBLISHERS:
            _, oldest = self._tiles.popitem(last=False)
            oldest.undeclare()
        publisher = self._tiles[rover_id] = zext.declare_advanced_publisher(
            self.session, self.keys.tiles(rover_id),
            encoding=zenoh.Encoding(wire.encoding_of(wire.TileEmbeddings)),
            congestion_control=zenoh.CongestionControl.BLOCK,
            cache=zext.CacheConfig(self.config.tiles_cache_samples),
            sample_miss_detection=zext.MissDetectionConfig(heartbeat=HEARTBEAT_S),
            publisher_detection=True)
        return publisher

    # -- text ---------------------------------------------------------------------------

    def _on_text(self, query: zenoh.Query) -> None:
        self._text_queries.put(query)

    def _run_text(self) -> None:
        """Answer text queries in batches: whatever arrived while the model embedded the last
        batch is embedded by one call (up to TEXT_BATCH texts). A lone question never waits;
        concurrent ones cost little more than one, as a transformer's call on a few short
        texts costs about what it does on one."""
        while not self._stop.is_set():
            try:
                batch = [self._text_queries.get(timeout=0.1)]
            except queue.Empty:
                continue
            requests = [r for r in map(self._text_request, batch) if r is not None]
            while sum(len(r.texts) for _, r in requests) < TEXT_BATCH:
                try:
                    request = self._text_request(self._text_queries.get_nowait())
                except queue.Empty:
                    break
                if request is not None:
                    requests.append(request)
            if requests:
                self._answer_texts(requests)

    def _text_request(self, query: zenoh.Query
                      ) -> tuple[zenoh.Query, wire.TextEmbeddingRequest] | None:
        """The query's request, or None once a bad one is answered with its error."""
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            return query, wire.decode(payload, wire.TextEmbeddingRequest)
        except wire.WireError as exc:
            self.drops.record(exc)
            with query:
                query.reply_err(f"{exc.reason}: {exc}")
            return None

    def _answer_texts(self, requests: list[tuple[zenoh.Query, wire.TextEmbeddingRequest]]
                      ) -> None:
        texts = [text for _, request in requests for text in request.texts]
        try:
            vectors = np.asarray(self.embedder.embed_text(texts), np.float32)
        except Exception as exc:
            logger.exception("text embedding failed")
            for query, _ in requests:
                with query:
                    query.reply_err(f"internal: {type(exc).__name__}")
            return
        self.text_batches += 1
        self.texts_embedded += len(texts)
        start = 0
        for query, request in requests:
            with query:
                try:
                    reply = wire.TextEmbeddingReply.build(
                        self.embedder.model_id, vectors[start:start + len(request.texts)],
                        self.config.text_dtype)
                    query.reply(query.key_expr, wire.encode(reply), encoding=zenoh.Encoding(
                        wire.encoding_of(wire.TextEmbeddingReply)))
                except wire.WireError as exc:
                    self.drops.record(exc)
                    query.reply_err(f"{exc.reason}: {exc}")
            start += len(request.texts)
