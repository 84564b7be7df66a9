"""The query service's Zenoh side: text in, places out, with no model and no map of its own.

A question in words is answered in two Zenoh queries: the text goes to an encoder (its
`encoder/text` queryable) for an embedding, which is cached here (LRU by text, one encoder call
for many identical concurrent questions), and the embedding goes to the mapper (`map/score`),
which scores it next to the map. The mapper, which has no text model, sends its targets' cell
directions; the query service classifies the question and each direction into the negative
phrases (shared/negatives.py, embedded through an encoder once) and gives each target its
calibrated probability and the answer its `found`. The same answer is served over HTTP
(`app.py`) and on the Zenoh queryable `keys.query()` (`TextQueryRequest` -> `ScoreReply`).

Zenoh's `get` blocks, so every upstream call runs on a worker thread; Zenoh's own callbacks
(liveliness, the queryable) only record or hand over work. The session opens in the background:
the HTTP server answers `/healthz` at once and `/readyz` turns 200 when the session is open and
the mapper and an encoder hold their liveliness tokens.
"""

from __future__ import annotations

import dataclasses
import logging
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np
import zenoh
from numpy.typing import NDArray

from crossmaps.services.query.config import QuerySettings
from crossmaps.services.query.fanout import FanOutAnswer, ShardFanOut, ShardsUnavailableError
from crossmaps.services.query.metrics import QueryMetrics
from crossmaps.services.query.views import ViewFeeds
from crossmaps.shared import wire
from crossmaps.shared.calibration import load_calibration
from crossmaps.shared.health import HealthResponder, with_prefix
from crossmaps.shared.metrics import label_totals
from crossmaps.shared.negatives import NEGATIVE_PHRASES, agreement
from crossmaps.shared.shards import Membership, shard_of_alive_key
from crossmaps.shared.transport import open_session

logger = logging.getLogger(__name__)


class UpstreamError(RuntimeError):
    """An upstream service failed a request; `status` is the HTTP status it becomes."""

    status = 502
    kind = "error"

    def __init__(self, service: str, detail: str) -> None:
        super().__init__(f"{service}: {detail}")
        self.service = service
        self.detail = detail


class UpstreamUnavailableError(UpstreamError):
    """Nobody answers: no session yet, or no mapper / encoder queryable on the network."""

    status = 503
    kind = "unavailable"


class UpstreamTimeoutError(UpstreamError):
    """A service is there but did not answer in time."""

    status = 504
    kind = "timeout"


class ViewRefusedError(UpstreamError):
    """The mapper refused a view (too many, a width that is not the map's): 422."""

    status = 422
    kind = "refused"


class TextEmbeddingCache:
    """An LRU cache of text embeddings with single flight: concurrent misses of the same text
    wait for one computation instead of each asking the encoder."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._lock = threading.Lock()
        self._entries: OrderedDict[str, NDArray[np.float32]] = OrderedDict()
        self._pending: dict[str, Future[NDArray[np.float32]]] = {}

    def get(self, text: str, compute: Callable[[str], NDArray[np.float32]]
            ) -> tuple[NDArray[np.float32], bool]:
        """(embedding, whether it came from the cache); `compute`'s errors propagate to every
        waiter and nothing is cached."""
        with self._lock:
            vector = self._entries.get(text)
            if vector is not None:
                self._entries.move_to_end(text)
                return vector, True
            pending = self._pending.get(text)
            owner = pending is None
            if owner:
                pending = self._pending[text] = Future()
        if not owner:
            return pending.result(), True
        try:
            vector = compute(text)
        except BaseException as exc:
            with self._lock:
                self._pending.pop(text, None)
            pending.set_exception(exc)
            raise
        vector.setflags(write=False)
        with self._lock:
            self._pending.pop(text, None)
            if self.capacity > 0:
                self._entries[text] = vector
                while len(self._entries) > self.capacity:
                    self._entries.popitem(last=False)
        pending.set_result(vector)
        return vector, False

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)


class QueryService:
    """The Zenoh session, the upstream clients and the answer to one question."""

    def __init__(self, settings: QuerySettings, metrics: QueryMetrics | None = None) -> None:
        self.settings = settings
        self.metrics = metrics or QueryMetrics()
        self.keys = wire.Keys(settings.key_prefix)
        self.cache = TextEmbeddingCache(settings.text_cache_entries)
        self._phrases: NDArray[np.float32] | None = None
        """The negative phrases' embeddings (shared/negatives.py), embedded as soon as an
        encoder comes (or by the first question that needs them) and again after the encoders
        change."""
        self._phrases_lock = threading.Lock()
        self._phrases_generation = 0
        """Counts the encoder changes: phrases embedded across one are not kept."""
        self.drops = wire.DropCounter()
        self.feeds = ViewFeeds(self.keys, self.drops.record)
        """The followed views' answers, fanned out to their event-stream clients."""
        self._lock = threading.Lock()
        self._session: zenoh.Session | None = None
        self._closing = False
        self._opened = threading.Event()
        self._declared: list = []
        self._health: HealthResponder | None = None
        self.fanout = (ShardFanOut(
            self.keys, settings.shards, settings.shard_chunk_cells, settings.tile_cell_m,
            Membership(settings.shards.shard_ids, settings.shards.rejoin_hold_s)
            if settings.shards.live_owners else None)
            if settings.shards.sharded else None)
        """Questions to a map split across mapper shards (`fanout.py`); None: one mapper."""
        self._alive: dict[str, set[str]] = {"mapper": set(), "encoder": set()}
        self._pool = ThreadPoolExecutor(settings.zenoh_query_threads,
                                        thread_name_prefix="query-zenoh")
        self._opener = threading.Thread(target=self._open, name="query-zenoh-open", daemon=True)
        self._last_update: tuple[float, wire.MapUpdate] | None = None
        """(monotonic time received, the newest map/update event)."""
        self._rover_updates: dict[str, float] = {}
        """Per rover, the monotonic time its last map/update event was received."""
        observe = self.metrics.add_observed
        observe("crossmaps_query_upstream_alive",
                "Liveliness tokens seen, by service (mapper, encoder).", ("service",),
                self._alive_counts)
        observe("crossmaps_query_text_cache_entries", "Text embeddings held in the cache.", (),
                lambda: {(): float(len(self.cache))})
        observe("crossmaps_map_cells", "Cells in the map by memory, at the last map/update "
                "event.", ("memory",), self._map_cells)
        observe("crossmaps_map_update_age_seconds", "Seconds since the last map/update event "
                "(absent before the first).", (), self._map_age)
        observe("crossmaps_query_view_clients", "Event-stream clients following views.", (),
                lambda: {(): float(self.feeds.clients())})
        observe("crossmaps_query_view_events_total", "View answers sent to event-stream "
                "clients (once per client).", (), lambda: {(): float(self.feeds.events)},
                kind="counter")
        observe("crossmaps_query_dropped_total", "Zenoh payloads refused, by reason.",
                ("reason",), lambda: {(k,): float(v) for k, v in self.drops.snapshot().items()},
                kind="counter")

    # -- lifecycle ------------------------------------------------------------------------

    def start(self) -> QueryService:
        """Open the Zenoh session in the background (it waits for a router that is not up)."""
        self._opener.start()
        return self

    def wait_open(self, timeout_s: float) -> bool:
        return self._opened.wait(timeout_s)

    def _open(self) -> None:
        try:
            session = open_session(self.settings.zenoh)
        except Exception:
            logger.exception("cannot open the Zenoh session")
            return
        with self._lock:
            if self._closing:
                session.close()
                return
            self._session = session
            liveliness = session.liveliness()
            self._declared += [
                liveliness.declare_subscriber(self.keys.mapper_alive(),
                                              self._presence("mapper"), history=True),
                liveliness.declare_subscriber(self.keys.encoder_alive(wire.ANY),
                                              self._presence("encoder"), history=True),
                session.declare_subscriber(self.keys.map_update(), self._on_map_update),
            ]
            if self.fanout is not None and self.fanout.membership is not None:
                self._declared.append(liveliness.declare_subscriber(
                    self.keys.shard_alive(wire.ANY), self._on_shard_token, history=True))
            self._health = HealthResponder(session, self.keys, "query",
                                           self.settings.instance_id, self.counters)
            if self.settings.zenoh_queryable:
                self._declared += [
                    session.declare_queryable(self.keys.query(), self._on_query),
                    session.declare_queryable(self.keys.views(), self._on_views_query)]
        self._opened.set()
        logger.info("query service connected to Zenoh (%s)", ", ".join(self.settings.zenoh.connect))

    def close(self) -> None:
        with self._lock:
            self._closing = True
            declared, self._declared = self._declared, []
            session, self._session = self._session, None
            health, self._health = self._health, None
        if health is not None:
            health.close()
        self.feeds.close()
        for entity in declared:
            try:
                entity.undeclare()
            except zenoh.ZError:
                logger.debug("undeclare failed during close", exc_info=True)
        self._pool.shutdown(wait=True, cancel_futures=True)
        if session is not None:
            session.close()

    def counters(self) -> dict[str, int]:
        """For `crossmaps/health/query/<id>`: answers by status, cache use, drops by reason."""
        by_status: dict[str, int] = {}
        for (_, _, status), count in label_totals(self.metrics.queries).items():
            by_status[status] = by_status.get(status, 0) + int(count)
        cache = {result: int(count)
                 for (result,), count in label_totals(self.metrics.cache).items()}
        return {**with_prefix("queries", by_status), **with_prefix("cache", cache),
                "view_clients": self.feeds.clients(), "view_events": self.feeds.events,
                "cache.entries": len(self.cache), **with_prefix("drop", self.drops.snapshot()),
                **({} if self.fanout is None else self.fanout.counters())}

    # -- presence -------------------------------------------------------------------------

    def _on_shard_token(self, sample: zenoh.Sample) -> None:
        """A mapper shard's token came or went: the live shards a question goes to."""
        shard = shard_of_alive_key(str(sample.key_expr))
        membership = None if self.fanout is None else self.fanout.membership
        if membership is None or shard is None:
            return
        if sample.kind == zenoh.SampleKind.DELETE:
            membership.gone(shard)
        else:
            membership.present(shard)

    def _presence(self, service: str) -> Callable[[zenoh.Sample], None]:
        def on_token(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            with self._lock:
                tokens = self._alive[service]
                before = len(tokens)
                if sample.kind == zenoh.SampleKind.DELETE:
                    tokens.discard(key)
                else:
                    tokens.add(key)
                changed = len(tokens) != before
            if changed and service == "encoder":
                # Another encoder may run another model: embeddings cached from the old set
                # could be scored against a map they do not belong to.
                self.cache.clear()
                self._phrases = None
                self._phrases_generation += 1
                if self._alive[service]:
                    threading.Thread(target=self._warm_phrases, name="phrases",
                                     daemon=True).start()
            if changed:
                logger.info("%s tokens alive: %d", service, len(self._alive[service]))
        return on_token

    def _alive_counts(self) -> dict[tuple[str, ...], float]:
        with self._lock:
            return {(name,): float(len(tokens)) for name, tokens in self._alive.items()}

    def _on_map_update(self, sample: zenoh.Sample) -> None:
        try:
            update = wire.decode(sample.payload.to_bytes(), wire.MapUpdate)
        except wire.WireError as exc:
            self.drops.record(exc)
            return
        self.metrics.map_updates.labels(update.rover_id).inc()
        if update.latency_ms is not None:
            self.metrics.fusion_latency.observe(update.latency_ms / 1e3)
        with self._lock:
            self._last_update = (time.monotonic(), update)
            self._rover_updates[update.rover_id] = self._last_update[0]

    def _map_cells(self) -> dict[tuple[str, ...], float]:
        with self._lock:
            if self._last_update is None:
                return {}
            update = self._last_update[1]
        return {("stm",): float(update.cells_stm), ("ltm",): float(update.cells_ltm)}

    def _map_age(self) -> dict[tuple[str, ...], float]:
        with self._lock:
            if self._last_update is None:
                return {}
            return {(): time.monotonic() - self._last_update[0]}

    def readiness(self) -> dict[str, bool]:
        """Whether the session is open and the mapper and at least one encoder are alive."""
        with self._lock:
            return {"zenoh": self._session is not None,
                    "mapper": bool(self._alive["mapper"]),
                    "encoder": bool(self._alive["encoder"])}

    # -- upstream -------------------------------------------------------------------------

    def _ask(self, service: str, key: str, request: wire.Message, kind: type[wire.M]) -> wire.M:
        session = self._session
        if session is None:
            raise UpstreamUnavailableError("zenoh", "the Zenoh session is not open yet")
        timeout_s = self.settings.upstream_timeout_s
        started = time.monotonic()
        errors: list[str] = []
        timed_out = False
        try:
            replies = session.get(key, payload=wire.encode(request),
                                  encoding=zenoh.Encoding(wire.encoding_of(type(request))),
                                  timeout=timeout_s)
            for reply in replies:
                if reply.ok is not None:
                    try:
                        return wire.decode(reply.ok.payload.to_bytes(), kind)
                    except wire.WireError as exc:
                        errors.append(f"bad reply ({exc})")
                else:
                    text = reply.err.payload.to_string()
                    timed_out |= text == "Timeout"
                    errors.append(text[:300])
        except zenoh.ZError as exc:
            self.metrics.upstream_errors.labels(service, "unavailable").inc()
            raise UpstreamUnavailableError(service, f"Zenoh query failed: {exc}") from exc
        if timed_out or (not errors and time.monotonic() - started >= 0.95 * timeout_s):
            self.metrics.upstream_errors.labels(service, "timeout").inc()
            raise UpstreamTimeoutError(service, f"no answer within {timeout_s:g} s")
        if not errors:
            self.metrics.upstream_errors.labels(service, "unavailable").inc()
            raise UpstreamUnavailableError(service, "no service answers on " + key)
        self.metrics.upstream_errors.labels(service, "error").inc()
        raise UpstreamError(service, "; ".join(errors))

    def _embed_uncached(self, text: str) -> NDArray[np.float32]:
        reply = self._ask("encoder", self.keys.encoder_text(), wire.TextEmbeddingRequest((text,)),
                          wire.TextEmbeddingReply)
        if reply.count != 1:
            raise UpstreamError("encoder", f"{reply.count} embeddings for one text")
        return reply.embeddings_array()[0].copy()

    def embed(self, text: str) -> NDArray[np.float32]:
        """The text's embedding, from the cache or an encoder."""
        vector, hit = self.cache.get(text, self._embed_uncached)
        self.metrics.cache.labels("hit" if hit else "miss").inc()
        return vector

    @property
    def phrases_ready(self) -> bool:
        """Whether the negative phrases are embedded (a question need not wait for them)."""
        return self._phrases is not None

    def _warm_phrases(self) -> None:
        """Embed the negative phrases as soon as an encoder comes, ahead of the first question
        that needs them: on a busy host their batches took longer than a question's deadline
        (a first question answered 504). One that fails is asked again by that question."""
        try:
            self.phrases()
        except (UpstreamError, zenoh.ZError) as exc:
            logger.info("the negative phrases were not embedded ahead: %s", exc)

    def phrases(self) -> NDArray[np.float32]:
        """(N, D) embeddings of `NEGATIVE_PHRASES`, from an encoder (MAX_TEXTS at a time) once."""
        with self._phrases_lock:
            current = self._phrases  # read once: an encoder change may reset it meanwhile
            if current is not None:
                return current
            generation = self._phrases_generation
            parts = []
            for at in range(0, len(NEGATIVE_PHRASES), wire.MAX_TEXTS):
                texts = NEGATIVE_PHRASES[at:at + wire.MAX_TEXTS]
                reply = self._ask("encoder", self.keys.encoder_text(),
                                  wire.TextEmbeddingRequest(texts), wire.TextEmbeddingReply)
                if reply.count != len(texts):
                    raise UpstreamError("encoder", f"{reply.count} embeddings for "
                                                   f"{len(texts)} texts")
                parts.append(reply.embeddings_array())
            phrases = np.concatenate(parts).astype(np.float32)
            if generation == self._phrases_generation:
                self._phrases = phrases
            return phrases

    def contrasted(self, reply: wire.ScoreReply, embedding: NDArray[np.float32]
                   ) -> wire.ScoreReply:
        """A mapper's reply with each target's probability, and `found`, given by the
        calibration with the target's agreement (shared/negatives.py: the question and the
        target's cell direction over the negative phrases); the directions dropped. Without
        directions (or a calibration that takes none) the mapper's probabilities stand."""
        calibration = load_calibration()
        directions = reply.directions
        if directions is None or not calibration.uses_agreement or not reply.targets:
            return dataclasses.replace(reply, directions=None)
        phrases = self.phrases()
        if phrases.shape[1] != directions.dim or embedding.shape[0] != directions.dim:
            logger.warning("directions of width %d against phrases of %d: no agreement",
                           directions.dim, phrases.shape[1])
            return dataclasses.replace(reply, directions=None)
        targets = tuple(dataclasses.replace(t, probability=calibration.probability(
            t.score, t.confidence, agreement(embedding, d, phrases)))
            for t, d in zip(reply.targets, directions.array(), strict=True))
        return dataclasses.replace(reply, targets=targets, directions=None,
                                   found=calibration.found(targets[0].probability))

    def query(self, request: wire.TextQueryRequest, interface: str = "http") -> wire.ScoreReply:
        """Embed the text and score it on the mapper; counted under `interface`."""
        return self.query_coverage(request, interface)[0]

    def query_coverage(self, request: wire.TextQueryRequest, interface: str = "http"
                       ) -> tuple[wire.ScoreReply, FanOutAnswer | None]:
        """`query`, and on a sharded map which shards answered (None: one mapper)."""
        started = time.perf_counter()
        fanned: FanOutAnswer | None = None
        try:
            embedding = self.embed(request.text)
            score = wire.ScoreRequest.build(embedding, memory=request.memory, top_k=request.top_k,
                                            region_m=request.region_m,
                                            include_heatmap=request.include_heatmap,
                                            heatmap_grid=request.heatmap_grid)
            if self.fanout is not None:
                fanned = self.ask_shards(embedding, request)
                fanned = dataclasses.replace(fanned,
                                             reply=self.contrasted(fanned.reply, embedding))
                reply = fanned.reply
            else:
                reply = self.contrasted(
                    self._ask("mapper", self.keys.map_score(), score, wire.ScoreReply),
                    embedding)
        except UpstreamError as exc:
            self.metrics.queries.labels(request.memory, interface, str(exc.status)).inc()
            raise
        except wire.WireError as exc:  # an embedding the score request refuses
            self.metrics.queries.labels(request.memory, interface, "502").inc()
            self.metrics.upstream_errors.labels("encoder", "error").inc()
            raise UpstreamError("encoder", f"unusable embedding: {exc}") from exc
        self.metrics.queries.labels(request.memory, interface, "200").inc()
        self.metrics.latency.labels(request.memory).observe(time.perf_counter() - started)
        return reply, fanned

    def ask_shards(self, embedding: NDArray[np.float32],
                   request: wire.TextQueryRequest) -> FanOutAnswer:
        """A question to every mapper shard, merged (`fanout.ShardFanOut`); partial, with
        what is missing named, when a shard does not answer within the upstream timeout."""
        assert self.fanout is not None
        if request.heatmap_grid is not None:
            raise UpstreamError("mapper", "heatmap tiles of a sharded map are not built yet")
        session = self._session
        if session is None:
            raise UpstreamUnavailableError("zenoh", "the Zenoh session is not open yet")
        try:
            answer = self.fanout.ask(session, embedding, request,
                                     self.settings.upstream_timeout_s)
        except ShardsUnavailableError as exc:
            self.metrics.upstream_errors.labels("mapper", "unavailable").inc()
            raise UpstreamUnavailableError("mapper", str(exc)) from exc
        except zenoh.ZError as exc:
            self.metrics.upstream_errors.labels("mapper", "unavailable").inc()
            raise UpstreamUnavailableError("mapper", f"Zenoh query failed: {exc}") from exc
        if answer.partial:
            self.metrics.upstream_errors.labels("mapper", "partial").inc()
            logger.warning("partial answer: shards %s missing (%d regions)",
                           ",".join(answer.missing_shards), len(answer.missing_regions))
        if answer.taken_regions:
            self.metrics.upstream_errors.labels("mapper", "taken").inc()
        if answer.handover_regions:
            self.metrics.upstream_errors.labels("mapper", "handover").inc()
        return answer

    def stats(self) -> wire.MapStats:
        return self._ask("mapper", self.keys.map_stats(), wire.MapStatsRequest(), wire.MapStats)

    def poses(self, max_points: int) -> wire.RoverPoses:
        return self._ask("mapper", self.keys.map_poses(),
                         wire.RoverPosesRequest(max_points=max_points), wire.RoverPoses)

    def landmarks(self) -> wire.Landmarks:
        return self._ask("mapper", self.keys.map_landmarks(), wire.LandmarksRequest(),
                         wire.Landmarks)

    # -- views ----------------------------------------------------------------------------

    def session(self) -> zenoh.Session:
        session = self._session
        if session is None:
            raise UpstreamUnavailableError("zenoh", "the Zenoh session is not open yet")
        return session

    def views(self, request: wire.ViewRequest) -> wire.ViewReply:
        """A `ViewRequest` of a client (texts, no embeddings) done on the mapper: `create`
        embeds the texts first (through the cache) and names the view when the client did
        not. A refusal of the mapper (a bad spec) raises ViewRefusedError."""
        if request.op == "create":
            assert request.spec is not None
            try:
                vectors = [self.embed(text) for text in request.spec.texts]
                embeddings = b"".join(v.astype("<f4").tobytes() for v in vectors)
                request = wire.ViewRequest(
                    op="create", view_id=request.view_id or secrets.token_hex(8),
                    spec=request.spec, text_embeddings=embeddings,
                    dim=int(vectors[0].shape[0]) if vectors else 0)
            except wire.WireError as exc:
                raise UpstreamError("encoder", f"unusable embedding: {exc}") from exc
        try:
            return self._ask("mapper", self.keys.map_views(), request, wire.ViewReply)
        except UpstreamError as exc:
            reason = exc.detail.partition(":")[0]
            if type(exc) is UpstreamError and reason in wire.REASONS and reason != "internal":
                raise ViewRefusedError("mapper", exc.detail) from None
            raise

    def _on_views_query(self, query: zenoh.Query) -> None:
        self._pool.submit(self._answer_views_query, query)

    def _answer_views_query(self, query: zenoh.Query) -> None:
        with query:
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                request = wire.decode(payload, wire.ViewRequest)
                if request.text_embeddings:
                    raise wire.WireError("fields", "send texts; the service embeds them")
            except wire.WireError as exc:
                self.drops.record(exc)
                query.reply_err(f"{exc.reason}: {exc}")
                return
            try:
                reply = self.views(request)
                query.reply(query.key_expr, wire.encode(reply),
                            encoding=zenoh.Encoding(wire.encoding_of(wire.ViewReply)))
            except UpstreamError as exc:
                query.reply_err(f"{exc.kind}: {exc}")
            except Exception as exc:  # never leave a query unanswered
                logger.exception("views query failed")
                query.reply_err(f"internal: {type(exc).__name__}")

    def update_ages(self) -> dict[str, float]:
        """Per rover, wall seconds since this service received its last map update."""
        now = time.monotonic()
        with self._lock:
            return {rover: now - seen for rover, seen in self._rover_updates.items()}

    # -- the Zenoh queryable ----------------------------------------------------------------

    def _on_query(self, query: zenoh.Query) -> None:
        self._pool.submit(self._answer_query, query)

    def _answer_query(self, query: zenoh.Query) -> None:
        with query:
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                request = wire.decode(payload, wire.TextQueryRequest)
            except wire.WireError as exc:
                self.drops.record(exc)
                self.metrics.queries.labels("invalid", "zenoh", "422").inc()
                query.reply_err(f"{exc.reason}: {exc}")
                return
            try:
                reply = self.query(request, "zenoh")
                query.reply(query.key_expr, wire.encode(reply),
                            encoding=zenoh.Encoding(wire.encoding_of(wire.ScoreReply)))
            except UpstreamError as exc:
                query.reply_err(f"{exc.kind}: {exc}")
            except Exception as exc:  # never leave a query unanswered
                logger.exception("query failed")
                query.reply_err(f"internal: {type(exc).__name__}")
