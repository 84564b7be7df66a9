"""Prometheus metrics of the query service (prometheus_client), served on the API's /metrics.

Counters and histograms are counted where queries are answered (worker threads and Zenoh's);
the values kept elsewhere (liveliness seen, cache size, the map's cells, refused payloads) are
read at each scrape (`add_observed`). Label values come only from closed sets chosen by the code
(memories, status codes, service names) and rover ids, never from a request: user text must
not reach a label.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence

import prometheus_client
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.exposition import choose_encoder
from prometheus_client.registry import Collector

from crossmaps.shared.metrics import process_registry

LATENCY_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class _Observed(Collector):
    """Metric families whose values a function returns at each scrape."""

    def __init__(self) -> None:
        self._families: list[tuple[str, str, tuple[str, ...], Callable[[], dict], str]] = []

    def add(self, name: str, help_text: str, label_names: Sequence[str],
            read: Callable[[], dict[tuple[str, ...], float]], kind: str) -> None:
        if kind not in ("gauge", "counter"):
            raise ValueError(f"kind must be gauge or counter, got {kind!r}")
        self._families.append((name, help_text, tuple(label_names), read, kind))

    def collect(self) -> Iterator[Metric]:
        for name, help_text, label_names, read, kind in self._families:
            family_type = CounterMetricFamily if kind == "counter" else GaugeMetricFamily
            family = family_type(name, help_text, labels=label_names)
            for labels, value in sorted(read().items()):
                family.add_metric(list(labels), value)
            yield family


class QueryMetrics:
    """The query service's own metrics, in a registry of their own (one per app)."""

    def __init__(self) -> None:
        self.registry = registry = process_registry()
        self.queries = prometheus_client.Counter(
            "crossmaps_query_queries_total",
            "Queries answered, by memory, interface (http or zenoh) and status code.",
            ("memory", "interface", "status"), registry=registry)
        self.latency = prometheus_client.Histogram(
            "crossmaps_query_latency_seconds",
            "Time to answer a query (text embedding and scoring), by memory.",
            ("memory",), buckets=LATENCY_BUCKETS_S, registry=registry)
        self.upstream_errors = prometheus_client.Counter(
            "crossmaps_query_upstream_errors_total",
            "Failed requests to an upstream service, by service and kind "
            "(unavailable, timeout, error; partial: a sharded answer without a live shard's "
            "part; taken: one with a gone shard's regions answered by the shards that took "
            "them; handover: one with regions whose cells are moving between shards).",
            ("service", "kind"), registry=registry)
        self.cache = prometheus_client.Counter(
            "crossmaps_query_text_cache_total",
            "Text embedding cache lookups, by result (hit or miss).",
            ("result",), registry=registry)
        self.map_updates = prometheus_client.Counter(
            "crossmaps_map_updates_total",
            "Frames the mapper reported fused (map/update events seen), by rover.",
            ("rover_id",), registry=registry)
        self.fusion_latency = prometheus_client.Histogram(
            "crossmaps_map_fusion_latency_seconds",
            "Sensor stamp to fusion in the map, for rovers whose clock is wall time.",
            buckets=(0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0), registry=registry)
        self._observed = _Observed()
        registry.register(self._observed)

    def add_observed(self, name: str, help_text: str, label_names: Sequence[str],
                     read: Callable[[], dict[tuple[str, ...], float]], kind: str = "gauge") -> None:
        """A metric whose values `read` returns at each scrape (label values -> value)."""
        self._observed.add(name, help_text, label_names, read, kind)

    def render(self, accept: str | None = None) -> tuple[bytes, str]:
        """The exposition a scraper asked for by its Accept header (the Prometheus text format
        unless it asks for OpenMetrics), and its content type."""
        encode, content_type = choose_encoder(accept or "")
        return encode(self.registry), content_type
