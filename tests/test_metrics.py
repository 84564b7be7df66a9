"""Prometheus metrics of the mapper, the encoder and the bridge (shared/metrics.py): health
counters named by their declarations, served on `--metrics HOST:PORT`, scraped from the real
services as processes. The query service's /metrics is tested in tests/test_query_service.py.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import httpx
import pytest
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families

from crossmaps.services.bridge.node import METRICS as BRIDGE_METRICS
from crossmaps.services.encoder.node import METRICS as ENCODER_METRICS
from crossmaps.services.mapper.node import METRICS as MAPPER_METRICS
from crossmaps.shared.config import ConfigError
from crossmaps.shared.metrics import HealthCollector, MetricsServer, Series, service_registry
from crossmaps.tools.procs import free_port

if TYPE_CHECKING:
    from tests.conftest import Processes

Samples = dict[tuple[str, tuple[tuple[str, str], ...]], float]


def _samples(text: str) -> Samples:
    """(sample name, sorted labels) -> value of a Prometheus text exposition."""
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(text) for s in family.samples}


def _exposition(collector: HealthCollector) -> str:
    registry = CollectorRegistry()
    registry.register(collector)
    return generate_latest(registry).decode()


def test_health_counters_become_named_metrics() -> None:
    counters = {"frames_fused": 3, "drop.msgpack": 2, "drop.range": 1, "commit_ms_total": 1500,
                "cells_stm": 10, "cells_ltm": 4, "restored_stamp_ms.rover0": 2500,
                "mystery": 7}
    text = _exposition(HealthCollector("mapper", lambda: counters, MAPPER_METRICS))
    samples = _samples(text)
    assert samples["crossmaps_mapper_frames_fused_total", ()] == 3
    assert samples["crossmaps_mapper_dropped_total", (("reason", "msgpack"),)] == 2
    assert samples["crossmaps_mapper_dropped_total", (("reason", "range"),)] == 1
    assert samples["crossmaps_mapper_commit_seconds_total", ()] == 1.5
    assert samples["crossmaps_mapper_cells", (("memory", "stm"),)] == 10
    assert samples["crossmaps_mapper_cells", (("memory", "ltm"),)] == 4
    assert samples["crossmaps_mapper_restored_stamp_seconds", (("rover_id", "rover0"),)] == 2.5
    # A counter nobody declared is still there, under its own name.
    assert samples["crossmaps_mapper_undeclared", (("name", "mystery"),)] == 7
    assert "# TYPE crossmaps_mapper_frames_fused_total counter" in text
    assert "# TYPE crossmaps_mapper_cells gauge" in text
    # Declared families with nothing counted yet are announced, without samples.
    assert "# TYPE crossmaps_mapper_missed_total counter" in text
    assert not any(name == "crossmaps_mapper_missed_total" for name, _ in samples)


def test_a_failing_read_leaves_the_scrape_working() -> None:
    def broken() -> dict[str, int]:
        raise RuntimeError("the node is gone")

    registry = service_registry("encoder", "enc-0", broken, ENCODER_METRICS)
    samples = _samples(generate_latest(registry).decode())
    assert samples["crossmaps_service_info", (("instance_id", "enc-0"),
                                              ("service", "encoder"))] == 1
    assert not any(name.startswith("crossmaps_encoder_") for name, _ in samples)


def test_series_declarations_are_checked() -> None:
    with pytest.raises(ValueError):
        Series("frames", "crossmaps_x_frames", "a counter without _total")
    with pytest.raises(ValueError):
        Series("drop.", "crossmaps_x_dropped_total", "a family without a label", prefix=True)
    with pytest.raises(ValueError):
        Series("frames", "crossmaps_x_frames_total", "a label without a family", label="x")
    for series in (MAPPER_METRICS, ENCODER_METRICS, BRIDGE_METRICS):
        names = [s.name for s in series]
        assert len(set(names)) == len(names)


def test_metrics_server_serves_and_stops() -> None:
    registry = service_registry("bridge", "rover0", lambda: {"frames_sent": 5}, BRIDGE_METRICS)
    with MetricsServer("127.0.0.1:0", registry) as server:
        url = f"http://127.0.0.1:{server.port}/metrics"
        plain = httpx.get(url, timeout=10)
        assert plain.status_code == 200
        assert plain.headers["content-type"].startswith("text/plain; version=0.0.4")
        samples = _samples(plain.text)
        assert samples["crossmaps_bridge_frames_sent_total", ()] == 5
        assert samples["process_resident_memory_bytes", ()] > 0
        open_metrics = httpx.get(url, timeout=10, headers={
            "Accept": "application/openmetrics-text; version=1.0.0"})
        assert open_metrics.headers["content-type"].startswith("application/openmetrics-text")
        with pytest.raises(ConfigError), MetricsServer(f"127.0.0.1:{server.port}", registry):
            pass  # the port is taken
    with pytest.raises(httpx.TransportError):
        httpx.get(url, timeout=2)


# ------------------------------------------------------------------------------- processes


def _wait_for_port(port: int, processes: Processes, timeout_s: float = 90.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        processes.check_running()
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise RuntimeError(f"nothing listens on {port}\n{processes.logs()}") from None
            time.sleep(0.2)


def _scrape(port: int) -> tuple[str, Samples]:
    response = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=10)
    assert response.status_code == 200
    return response.text, _samples(response.text)


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[tuple[str, dict[str, int], Processes]]:
    """A router, a mapper and an oracle encoder, each with its metrics port, as processes."""
    from tests.conftest import Processes

    processes = Processes(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ports = {"mapper": free_port(), "encoder": free_port(), "bridge": free_port()}
    try:
        processes.spawn("router", "router", "--listen", endpoint)
        processes.spawn("mapper", "mapper", "--connect", endpoint,
                        "--metrics", f"127.0.0.1:{ports['mapper']}")
        processes.spawn("encoder", "encoder", "--connect", endpoint, "--encoder", "oracle",
                        "--metrics", f"127.0.0.1:{ports['encoder']}")
        yield endpoint, ports, processes
    finally:
        processes.stop()


@pytest.mark.integration
def test_every_service_serves_its_health_counters_as_metrics(
        stack: tuple[str, dict[str, int], Processes]) -> None:
    from crossmaps.shared.client import MapClient
    from crossmaps.shared.transport import ZenohFlags, open_session

    endpoint, ports, processes = stack
    for service in ("mapper", "encoder"):
        _wait_for_port(ports[service], processes)
    marker = "a very particular lamp"
    with open_session(ZenohFlags(connect=(endpoint,))) as session:
        client = MapClient(session, timeout_s=10.0)
        client.wait_until_alive(90.0)
        client.embed_text([marker])  # a user's text: it must not reach a label
        processes.spawn("bridge", "bridge", "--connect", endpoint, "--source", "sim:small-clean",
                        "--rover-id", "rover7", "--speed", "4",
                        "--metrics", f"127.0.0.1:{ports['bridge']}")
        _wait_for_port(ports["bridge"], processes)
        deadline = time.monotonic() + 60
        while client.stats().rovers == () or client.stats().rovers[0].frames_fused < 5:
            assert time.monotonic() < deadline, processes.logs()
            time.sleep(0.2)
        # While the bridge streams: its counts as metrics bracket its counts on Zenoh.
        _, before = _scrape(ports["bridge"])
        (bridge_health,) = client.health("bridge")
        text, after = _scrape(ports["bridge"])
        sent = ("crossmaps_bridge_frames_sent_total", ())
        assert before[sent] <= bridge_health.counters["frames_sent"] <= after[sent]
        assert after["crossmaps_bridge_source_events_total", (("event", "frames"),)] >= 5
        assert after["crossmaps_service_info", (("instance_id", "rover7"),
                                                ("service", "bridge"))] == 1
        assert "crossmaps_bridge_undeclared" not in text
        processes.stop("bridge")
        # Once the stream has stopped, the mapper's and the encoder's metrics equal their
        # health counters, every one of them named by a declaration.
        previous, deadline = -1, time.monotonic() + 30
        while (fused := client.stats().rovers[0].frames_fused) != previous:
            assert time.monotonic() < deadline
            previous = fused
            time.sleep(1.0)
        for service, series in (("mapper", MAPPER_METRICS), ("encoder", ENCODER_METRICS)):
            (health,) = client.health(service)
            text, samples = _scrape(ports[service])
            assert f"crossmaps_{service}_undeclared" not in text, text
            assert marker not in text and "particular" not in text
            assert samples["process_resident_memory_bytes", ()] > 0
            collector = HealthCollector(service, lambda h=health: h.counters, series)
            assert collector.undeclared(health.counters) == []
            expected = _samples(_exposition(collector))
            volatile = ("tiles_per_second", "batch_fill", "queue_wait", "join_pending",
                        "queue_frames")
            for key, value in expected.items():
                if not any(word in key[0] for word in volatile):
                    assert samples[key] == value, key
        mapper = _samples(_scrape(ports["mapper"])[0])
        assert mapper["crossmaps_mapper_frames_fused_total", ()] == previous >= 5
        encoder = _samples(_scrape(ports["encoder"])[0])
        assert encoder["crossmaps_encoder_frames_encoded_total", ()] >= previous
        assert encoder["crossmaps_encoder_texts_embedded_total", ()] == 1
