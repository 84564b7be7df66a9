"""Prometheus metrics of every service, with prometheus_client.

The mapper, the encoder and the bridge keep their counts where the work happens: the counters
they answer on `crossmaps/health/<service>/<id>`. `HealthCollector` reads those counters when
Prometheus scrapes and names them by a declaration per service (`Series`): counters end in
`_total`, durations are in seconds, and a family of counters that differ by one part of their
name (a drop's reason, a memory) carries that part as a label. So the health reply and the
metrics are one set of counts, read at two doors. `service_registry` adds the process's own
metrics (resident memory, CPU time, start time) and `MetricsServer` serves a registry on a port
of its own (`--metrics HOST:PORT`). The query service declares its metrics with
prometheus_client directly and serves them on its HTTP API's /metrics.

Label values come only from closed sets chosen by the code (reasons, outcomes, memories) and
from rover ids (one key chunk each, checked by the wire), never from a request: user text must
not reach a label.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING, Literal

from crossmaps.shared.config import ConfigError, parse_http_address

if TYPE_CHECKING:
    import prometheus_client
    from prometheus_client.core import Metric
    from prometheus_client.registry import CollectorRegistry

logger = logging.getLogger(__name__)

MAPPER_METRICS_PORT = 9101
ENCODER_METRICS_PORT = 9102
BRIDGE_METRICS_PORT = 9103
"""The ports deploy/ gives each service's `--metrics` (the query service's are on its API)."""



def _client() -> ModuleType:
    """prometheus_client, imported when a process first serves metrics: its import costs about
    0.1 s, which a process that serves none (a bridge without --metrics) need not pay at start."""
    import prometheus_client

    # The `_created` series (each counter's creation time, as a second sample) double what is
    # scraped and say nothing the start time does not: off for every registry of the process.
    prometheus_client.disable_created_metrics()
    return prometheus_client


@dataclass(frozen=True)
class Series:
    """How a health counter, or a family of them, becomes a metric.

    `key` is the counter's name, or with `prefix` the start of the names of a family
    ("drop." for "drop.msgpack", ...), whose rest becomes the value of the label `label`. The
    value is multiplied by `scale` (milliseconds to seconds: 1e-3)."""

    key: str
    name: str
    help: str
    kind: Literal["counter", "gauge"] = "counter"
    prefix: bool = False
    label: str = ""
    scale: float = 1.0

    def __post_init__(self) -> None:
        if self.prefix != bool(self.label):
            raise ValueError(f"{self.name}: a family (prefix) needs a label, and only it")
        if self.kind == "counter" and not self.name.endswith("_total"):
            raise ValueError(f"counter {self.name} must end in _total")

    def family(self) -> Metric:
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

        kind = CounterMetricFamily if self.kind == "counter" else GaugeMetricFamily
        return kind(self.name, self.help, labels=[self.label] if self.label else None)


class HealthCollector:
    """A service's health counters as the metric families its `series` declare, read at each
    scrape. A counter that no series names is still exposed, in
    `crossmaps_<service>_undeclared{name=...}`, so nothing counted is hidden; every counter of
    ours is declared (tests/test_metrics.py)."""

    def __init__(self, service: str, read: Callable[[], dict[str, int | float]],
                 series: Sequence[Series]) -> None:
        self.service = service
        self._read = read
        self._exact = {s.key: s for s in series if not s.prefix}
        self._prefixes = sorted((s for s in series if s.prefix), key=lambda s: -len(s.key))
        self._series = tuple(series)

    def _series_of(self, key: str) -> Series | None:
        found = self._exact.get(key)
        if found is None:
            found = next((s for s in self._prefixes if key.startswith(s.key)), None)
        return found

    def undeclared(self, counters: dict[str, int | float]) -> list[str]:
        """The counters that no series names."""
        return sorted(k for k in counters if self._series_of(k) is None)

    def collect(self) -> Iterator[Metric]:
        """The metric families (prometheus_client's collector protocol)."""
        from prometheus_client.core import GaugeMetricFamily

        try:
            counters = self._read()
        except Exception:  # a scrape must never take a service down
            logger.exception("cannot read the %s counters", self.service)
            return
        families = {s.name: s.family() for s in self._series}
        undeclared = GaugeMetricFamily(f"crossmaps_{self.service}_undeclared",
                                       "Health counters without a declared metric, by name.",
                                       labels=["name"])
        for key, value in sorted(counters.items()):
            series = self._series_of(key)
            if series is None:
                undeclared.add_metric([key], float(value))
                continue
            labels = [key[len(series.key):]] if series.prefix else []
            families[series.name].add_metric(labels, float(value) * series.scale)
        yield from families.values()
        if undeclared.samples:
            yield undeclared


def process_registry() -> CollectorRegistry:
    """A registry of one service's metrics, with the process's own: resident memory, CPU time,
    open files, start time (`process_*`)."""
    client = _client()
    registry = client.CollectorRegistry()
    client.ProcessCollector(registry=registry)
    return registry


def service_registry(service: str, instance_id: str,
                     counters: Callable[[], dict[str, int | float]],
                     series: Sequence[Series]) -> CollectorRegistry:
    """The registry of one service process: its health counters (`series`), which instance it is
    (`crossmaps_service_info`), and the process's own metrics."""
    registry = process_registry()
    _client().Info("crossmaps_service", "Which CrossMaps service this process is.",
                           registry=registry).info({"service": service,
                                                    "instance_id": instance_id})
    registry.register(HealthCollector(service, counters, series))
    return registry


def label_totals(counter: prometheus_client.Counter) -> dict[tuple[str, ...], float]:
    """A labelled counter's values, label values (in its label order) -> count."""
    out: dict[tuple[str, ...], float] = {}
    for metric in counter.collect():
        for sample in metric.samples:
            if sample.name.endswith("_total"):
                out[tuple(sample.labels.values())] = sample.value
    return out


class MetricsServer:
    """A registry served for Prometheus on HOST:PORT (prometheus_client's HTTP server, on a
    thread of its own), until closed. Port 0 takes a free port (`port` says which)."""

    def __init__(self, address: str, registry: CollectorRegistry) -> None:
        host, port = parse_http_address(address)
        try:
            self._server, self._thread = _client().start_http_server(
                port, addr=host, registry=registry)
        except OSError as exc:
            raise ConfigError(f"cannot serve metrics on {address}: {exc}") from exc
        self.port: int = self._server.server_port
        logger.info("metrics on http://%s:%d/metrics", host, self.port)

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)

    def __enter__(self) -> MetricsServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def metrics_server(address: str | None,
                   registry: Callable[[], CollectorRegistry]) -> contextlib.AbstractContextManager:
    """`MetricsServer(address, registry())`, or nothing to serve when `address` is None."""
    return contextlib.nullcontext() if address is None else MetricsServer(address, registry())


def add_metrics_argument(parser: argparse.ArgumentParser, default_port: int) -> None:
    """`--metrics HOST:PORT`: serve this service's Prometheus metrics there (off by default)."""
    parser.add_argument("--metrics", default=None, metavar="HOST:PORT",
                        help=f"serve Prometheus metrics on HOST:PORT/metrics, e.g. "
                             f"0.0.0.0:{default_port} (default: not served)")
