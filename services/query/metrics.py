"""Prometheus metrics of the query service, in the text exposition format (version 0.0.4).

Hand-rolled because `prometheus_client` is not a dependency: counters, gauges and histograms
with fixed label names, thread-safe (queries are answered on worker threads and on Zenoh's).
Label values come only from closed sets chosen by the code (memories, status codes, service
names), never from a request: user text must not reach a label.
"""

from __future__ import annotations

import abc
import bisect
import math
import threading
from collections.abc import Callable, Iterable, Sequence

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"

LATENCY_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _labels(names: Sequence[str], values: Sequence[str], extra: str = "") -> str:
    parts = [f'{n}="{_escape(v)}"' for n, v in zip(names, values, strict=True)]
    if extra:
        parts.append(extra)
    return "{" + ",".join(parts) + "}" if parts else ""


def _number(value: float) -> str:
    if math.isinf(value):
        return "+Inf" if value > 0 else "-Inf"
    if math.isnan(value):
        return "NaN"
    return repr(float(value)) if not float(value).is_integer() else str(int(value))


class _Metric(abc.ABC):
    kind = ""

    def __init__(self, name: str, help_text: str, label_names: Sequence[str] = ()) -> None:
        self.name, self.help_text, self.label_names = name, help_text, tuple(label_names)
        self._lock = threading.Lock()

    def _key(self, labels: Sequence[str]) -> tuple[str, ...]:
        if len(labels) != len(self.label_names):
            raise ValueError(f"{self.name} takes labels {self.label_names}, got {labels}")
        return tuple(str(v) for v in labels)

    def header(self) -> list[str]:
        return [f"# HELP {self.name} {self.help_text}", f"# TYPE {self.name} {self.kind}"]

    @abc.abstractmethod
    def samples(self) -> list[str]:
        """The metric's sample lines, sorted by label values."""


class Counter(_Metric):
    kind = "counter"

    def __init__(self, name: str, help_text: str, label_names: Sequence[str] = ()) -> None:
        super().__init__(name, help_text, label_names)
        self._values: dict[tuple[str, ...], float] = {}

    def inc(self, *labels: str, amount: float = 1.0) -> None:
        key = self._key(labels)
        with self._lock:
            self._values[key] = self._values.get(key, 0.0) + amount

    def value(self, *labels: str) -> float:
        with self._lock:
            return self._values.get(self._key(labels), 0.0)

    def snapshot(self) -> dict[tuple[str, ...], float]:
        with self._lock:
            return dict(self._values)

    def samples(self) -> list[str]:
        with self._lock:
            items = sorted(self._values.items())
        return [f"{self.name}{_labels(self.label_names, k)} {_number(v)}" for k, v in items]


class Observed(_Metric):
    """Values read when the metrics are scraped (`read` returns label tuple -> value): a gauge,
    or a counter kept elsewhere (`kind="counter"`)."""

    def __init__(self, name: str, help_text: str, label_names: Sequence[str],
                 read: Callable[[], dict[tuple[str, ...], float]], kind: str = "gauge") -> None:
        super().__init__(name, help_text, label_names)
        if kind not in ("gauge", "counter"):
            raise ValueError(f"kind must be gauge or counter, got {kind!r}")
        self.kind = kind
        self._read = read

    def samples(self) -> list[str]:
        return [f"{self.name}{_labels(self.label_names, self._key(k))} {_number(v)}"
                for k, v in sorted(self._read().items())]


class Histogram(_Metric):
    kind = "histogram"

    def __init__(self, name: str, help_text: str, label_names: Sequence[str] = (),
                 buckets: Iterable[float] = LATENCY_BUCKETS_S) -> None:
        super().__init__(name, help_text, label_names)
        self.buckets = tuple(sorted(buckets))
        self._series: dict[tuple[str, ...], tuple[list[int], list[float]]] = {}

    def observe(self, value: float, *labels: str) -> None:
        key = self._key(labels)
        index = bisect.bisect_left(self.buckets, value)
        with self._lock:
            counts, total = self._series.setdefault(key, ([0] * (len(self.buckets) + 1), [0.0]))
            counts[index] += 1
            total[0] += value

    def count(self, *labels: str) -> int:
        with self._lock:
            series = self._series.get(self._key(labels))
            return sum(series[0]) if series else 0

    def samples(self) -> list[str]:
        with self._lock:
            items = sorted((k, (list(c), t[0])) for k, (c, t) in self._series.items())
        lines = []
        for key, (counts, total) in items:
            cumulative = 0
            for bound, count in zip((*self.buckets, math.inf), counts, strict=True):
                cumulative += count
                le = f'le="{_number(bound)}"'
                lines.append(f"{self.name}_bucket{_labels(self.label_names, key, le)} "
                             f"{cumulative}")
            lines.append(f"{self.name}_sum{_labels(self.label_names, key)} {_number(total)}")
            lines.append(f"{self.name}_count{_labels(self.label_names, key)} {cumulative}")
        return lines


class Registry:
    """The metrics of one process (one app), rendered in registration order."""

    def __init__(self) -> None:
        self._metrics: list[_Metric] = []

    def add(self, metric: _Metric) -> _Metric:
        if any(m.name == metric.name for m in self._metrics):
            raise ValueError(f"metric {metric.name} registered twice")
        self._metrics.append(metric)
        return metric

    def render(self) -> str:
        lines: list[str] = []
        for metric in self._metrics:
            lines += metric.header()
            lines += metric.samples()
        return "\n".join(lines) + "\n"


class QueryMetrics:
    """The query service's own metrics."""

    def __init__(self) -> None:
        self.registry = Registry()
        add = self.registry.add
        self.queries: Counter = add(Counter(  # type: ignore[assignment]
            "crossmaps_query_queries_total",
            "Queries answered, by memory, interface (http or zenoh) and status code.",
            ("memory", "interface", "status")))
        self.latency: Histogram = add(Histogram(  # type: ignore[assignment]
            "crossmaps_query_latency_seconds",
            "Time to answer a query (text embedding and scoring), by memory.",
            ("memory",)))
        self.upstream_errors: Counter = add(Counter(  # type: ignore[assignment]
            "crossmaps_query_upstream_errors_total",
            "Failed requests to an upstream service, by service and kind "
            "(unavailable, timeout, error).",
            ("service", "kind")))
        self.cache: Counter = add(Counter(  # type: ignore[assignment]
            "crossmaps_query_text_cache_total",
            "Text embedding cache lookups, by result (hit or miss).",
            ("result",)))
        self.map_updates: Counter = add(Counter(  # type: ignore[assignment]
            "crossmaps_map_updates_total",
            "Frames the mapper reported fused (map/update events seen), by rover.",
            ("rover_id",)))
        self.fusion_latency: Histogram = add(Histogram(  # type: ignore[assignment]
            "crossmaps_map_fusion_latency_seconds",
            "Sensor stamp to fusion in the map, for rovers whose clock is wall time.",
            buckets=(0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)))

    def add_observed(self, name: str, help_text: str, label_names: Sequence[str],
                     read: Callable[[], dict[tuple[str, ...], float]], kind: str = "gauge") -> None:
        """A metric whose values `read` returns at each scrape."""
        self.registry.add(Observed(name, help_text, label_names, read, kind))

    def render(self) -> str:
        return self.registry.render()
