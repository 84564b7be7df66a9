"""A client of the running system: text embeddings from an encoder, scores and statistics from the
mapper, over Zenoh queries (used by the query service, `crossmaps up`, benchmarks and tests)."""

from __future__ import annotations

import logging
import time

import numpy as np
import zenoh
from numpy.typing import NDArray

from crossmaps.shared import wire

logger = logging.getLogger(__name__)


class ServiceError(RuntimeError):
    """A service did not answer, or answered with an error."""


class MapClient:
    def __init__(self, session: zenoh.Session, key_prefix: str = wire.DEFAULT_PREFIX,
                 timeout_s: float = 10.0) -> None:
        self.session = session
        self.keys = wire.Keys(key_prefix)
        self.timeout_s = timeout_s

    def _ask(self, key: str, request: wire.Message, kind: type[wire.M],
             timeout_s: float | None = None) -> wire.M:
        replies = self.session.get(key, payload=wire.encode(request),
                                   timeout=timeout_s or self.timeout_s)
        errors = []
        for reply in replies:
            if reply.ok is not None:
                try:
                    return wire.decode(reply.ok.payload.to_bytes(), kind)
                except wire.WireError as exc:
                    errors.append(f"bad reply: {exc}")
            else:
                errors.append(reply.err.payload.to_string())
        raise ServiceError(f"{key}: " + ("; ".join(errors) if errors else "no reply"))

    def embed_text(self, texts: list[str]) -> tuple[str, NDArray[np.float32]]:
        """(model_id, (len(texts), dim) unit embeddings) from an encoder."""
        reply = self._ask(self.keys.encoder_text(), wire.TextEmbeddingRequest(tuple(texts)),
                          wire.TextEmbeddingReply)
        return reply.model_id, reply.embeddings_array()

    def score(self, embedding: NDArray[np.floating], memory: str = "fused", top_k: int = 5,
              region_m: tuple[float, float, float, float] | None = None,
              include_heatmap: bool = False) -> wire.ScoreReply:
        request = wire.ScoreRequest.build(embedding, memory=memory, top_k=top_k,
                                          region_m=region_m, include_heatmap=include_heatmap)
        return self._ask(self.keys.map_score(), request, wire.ScoreReply)

    def ask(self, text: str, memory: str = "fused", top_k: int = 5,
            include_heatmap: bool = False) -> wire.ScoreReply:
        """A question in words to the query service (`crossmaps/query`), which embeds it and
        asks the mapper, or every shard of a split map."""
        request = wire.TextQueryRequest(text, memory=memory, top_k=top_k,
                                        include_heatmap=include_heatmap)
        return self._ask(self.keys.query(), request, wire.ScoreReply)

    def stats(self) -> wire.MapStats:
        return self._ask(self.keys.map_stats(), wire.MapStatsRequest(), wire.MapStats)

    def poses(self, max_points: int = 500) -> wire.RoverPoses:
        """Every rover's newest camera pose and recent track in the map frame."""
        return self._ask(self.keys.map_poses(), wire.RoverPosesRequest(max_points=max_points),
                         wire.RoverPoses)

    def landmarks(self) -> wire.Landmarks:
        """The LTM's cells in the map frame, as a confidence grid."""
        return self._ask(self.keys.map_landmarks(), wire.LandmarksRequest(), wire.Landmarks)

    def health(self, service: str = wire.ANY, timeout_s: float = 2.0) -> list[wire.ServiceHealth]:
        """Every answering service's counters (all services by default)."""
        out = []
        for reply in self.session.get(self.keys.health(service, wire.ANY),
                                      payload=wire.encode(wire.HealthRequest()), timeout=timeout_s):
            if reply.ok is not None:
                try:
                    out.append(wire.decode(reply.ok.payload.to_bytes(), wire.ServiceHealth))
                except wire.WireError as exc:
                    logger.warning("bad health reply: %s", exc)
        return out

    def alive(self) -> dict[str, bool]:
        """Whether the mapper and at least one encoder hold liveliness tokens now."""
        def any_token(key: str) -> bool:
            return any(r.ok is not None for r in self.session.liveliness().get(key, timeout=1.0))

        return {"mapper": any_token(self.keys.mapper_alive()),
                "encoder": any_token(self.keys.encoder_alive(wire.ANY))}

    def wait_until_alive(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(self.alive().values()):
                return
            time.sleep(0.2)
        raise ServiceError(f"mapper and encoder not alive after {timeout_s:.0f} s: {self.alive()}")
