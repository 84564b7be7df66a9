"""Query text -> unit embedding: prompt templates, template ensembles and an LRU cache.

CLIP scores "a photo of a chair" better than "chair"; an ensemble of templates (the embeddings of
every template averaged, then renormalised) is steadier still. Operators and the query service
repeat the same few queries, so embeddings are cached per query string.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

logger = logging.getLogger(__name__)

DEFAULT_TEMPLATES: tuple[str, ...] = ("a photo of a {}",)


class TextConfigError(ValueError):
    """Unusable prompt templates or cache size."""


@dataclass(frozen=True)
class TextConfig:
    """How queries become prompts, and how many query embeddings are remembered.

    Every template holds one `{}` for the query; several templates form an ensemble. Use
    `("{}",)` to embed queries verbatim. `cache_entries` 0 disables the cache.
    """

    templates: tuple[str, ...] = DEFAULT_TEMPLATES
    cache_entries: int = 1024

    def __post_init__(self) -> None:
        if not self.templates:
            raise TextConfigError("at least one prompt template is needed")
        for template in self.templates:
            if template.count("{}") != 1:
                raise TextConfigError(f"template {template!r} must hold exactly one '{{}}'")
        if self.cache_entries < 0:
            raise TextConfigError(f"cache_entries must be >= 0, got {self.cache_entries}")


@dataclass(frozen=True)
class TextCacheStats:
    hits: int
    misses: int
    entries: int
    capacity: int


PromptEncoder = Callable[[list[str]], NDArray[np.float32]]
"""Prompts -> (len(prompts), dim) embeddings, one forward pass of a text tower."""


class TextEmbedder:
    """Applies the templates, calls the text tower once per batch of new queries, caches results.

    Thread-safe: the cache is locked, and the encoder runs outside the lock (two threads asking
    for the same new query at once may both compute it; the results are identical).
    """

    def __init__(self, encode_prompts: PromptEncoder, config: TextConfig | None = None) -> None:
        self._encode_prompts = encode_prompts
        self.config = config or TextConfig()
        self._cache: OrderedDict[str, NDArray[np.float32]] = OrderedDict()
        self._lock = threading.Lock()
        self._hits = 0
        self._misses = 0

    def embed(self, queries: list[str]) -> NDArray[np.float32]:
        """(len(queries), dim) unit embeddings in the order given."""
        if not queries:
            raise TextConfigError("no queries to embed")
        found: dict[str, NDArray[np.float32]] = {}
        with self._lock:
            for query in queries:
                if query in found:
                    continue
                cached = self._cache.get(query)
                if cached is not None:
                    self._cache.move_to_end(query)
                    found[query] = cached
                    self._hits += 1
            missing = list(dict.fromkeys(q for q in queries if q not in found))
            self._misses += len(missing)
        if missing:
            fresh = self._encode_queries(missing)
            with self._lock:
                for query, vector in zip(missing, fresh, strict=True):
                    found[query] = vector
                    self._remember(query, vector)
        return np.stack([found[q] for q in queries]).astype(np.float32, copy=False)

    def _encode_queries(self, queries: list[str]) -> NDArray[np.float32]:
        templates = self.config.templates
        prompts = [template.format(query) for query in queries for template in templates]
        vectors = np.asarray(self._encode_prompts(prompts), np.float32)
        vectors = vectors.reshape(len(queries), len(templates), -1).mean(axis=1)
        norms = np.linalg.norm(vectors, axis=1, keepdims=True)
        if np.any(norms == 0.0):
            raise TextConfigError("a query's template embeddings cancel out; use other templates")
        return vectors / norms

    def _remember(self, query: str, vector: NDArray[np.float32]) -> None:
        if self.config.cache_entries == 0:
            return
        vector.setflags(write=False)
        self._cache[query] = vector
        self._cache.move_to_end(query)
        while len(self._cache) > self.config.cache_entries:
            self._cache.popitem(last=False)

    def stats(self) -> TextCacheStats:
        with self._lock:
            return TextCacheStats(hits=self._hits, misses=self._misses, entries=len(self._cache),
                                  capacity=self.config.cache_entries)

    def clear(self) -> None:
        with self._lock:
            self._cache.clear()
