"""Benchmark of the query service over HTTP while the pipeline runs (figures, not tests).

The whole system runs as separate processes on 127.0.0.1: a router, an oracle encoder, the
query service, `rovers` simulated rovers streaming in real time, and a mapper pre-filled with a
synthetic map of `cells` cells in STM and as many in LTM (built in its own process with
`synthetic_layer`, since no CLI option makes one). `clients` threads then ask over HTTP, each
one question after another, for `seconds`; every answer is timed end to end (request to last
byte). Questions cycle through the scenario's texts, so after a warm-up every embedding comes
from the query service's cache and the figure is the service plus the mapper's scoring, as a
fleet of planners that refresh their targets sees it. With `unique_texts` every question is new
(the scenario's text with a number): each one is embedded by the encoder and multiplied with
every cell of the map, the figure of questions never asked before.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx

from crossmaps.tools.procs import child_options, free_port, sim_bridge_argv

DEFAULT_SCENARIO = "office-noisy"
"""75 s of frames per rover at real time: longer than a benchmark with its start-up."""


def _synthetic_mapper(endpoint: str, cells: int, ready: Any, stop: Any) -> None:
    """A mapper process whose map starts with `cells` synthetic cells in STM and in LTM, built
    for the oracle encoder's model so that the rovers' frames fuse into the same map."""
    import numpy as np

    from crossmaps.bench.mapping import synthetic_layer
    from crossmaps.services.encoder.oracle import TEXT_DIM, TEXT_MODEL_NAME
    from crossmaps.services.mapper.config import MapperConfig
    from crossmaps.services.mapper.fleet import FleetMap
    from crossmaps.services.mapper.node import MapperNode, tune_interpreter
    from crossmaps.shared.transport import ZenohFlags, open_session

    config = MapperConfig()
    rng = np.random.default_rng(1)
    fleet = FleetMap(config.mapping, TEXT_DIM)
    rover = fleet.rover("synthetic")
    rover.stm = synthetic_layer(cells, TEXT_DIM, config.mapping, rng)
    rover.ltm = synthetic_layer(cells, TEXT_DIM, config.mapping, rng)
    fleet.last_update_s = 0.0
    tune_interpreter()  # as `serve` does for the real mapper process
    with open_session(ZenohFlags(connect=(endpoint,))) as session:
        node = MapperNode(session, config)
        node.fleet, node.model_id = fleet, f"oracle:{TEXT_MODEL_NAME}"
        with node:
            ready.set()
            stop.wait()


class _Processes:
    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.running: dict[str, subprocess.Popen] = {}

    def spawn(self, name: str, argv: list[str], module: str = "crossmaps.cli") -> None:
        with (self.log_dir / f"{name}.log").open("wb") as log:
            self.running[name] = subprocess.Popen(
                [sys.executable, "-m", module, *argv], stdout=log, stderr=subprocess.STDOUT,
                env={**os.environ, "PYTHONUNBUFFERED": "1"}, **child_options())

    def failed(self) -> list[str]:
        return [name for name, p in self.running.items() if p.poll() not in (None, 0)]

    def stop(self) -> None:
        for proc in reversed(self.running.values()):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.running.values():
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, round(q * (len(ordered) - 1))))]


def bench_query_http(cells: int = 100_000, clients: int = 8, seconds: float = 10.0,
                     rovers: int = 4, memory: str = "ltm", include_heatmap: bool = False,
                     scenario: str = DEFAULT_SCENARIO, unique_texts: bool = False) -> dict:
    """End-to-end HTTP query latency (ms p50/p99) and throughput with `clients` concurrent
    clients, over a `cells`-cell map that `rovers` real-time rovers keep updating."""
    from crossmaps.bench.probe import machine_probe_ms
    from crossmaps.shared.sim.scenario import load_scenario

    texts = [q.text for q in load_scenario(scenario).queries] or ["a chair"]
    probe_ms = machine_probe_ms()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    http_port = free_port()
    url = f"http://127.0.0.1:{http_port}"
    context = multiprocessing.get_context("spawn")
    ready, stop = context.Event(), context.Event()
    with tempfile.TemporaryDirectory(prefix="crossmaps-bench-") as logs:
        procs = _Processes(Path(logs))
        mapper = context.Process(target=_synthetic_mapper, args=(endpoint, cells, ready, stop),
                                 daemon=True)
        try:
            procs.spawn("router", ["router", "--listen", endpoint])
            mapper.start()
            procs.spawn("encoder", ["encoder", "--connect", endpoint, "--encoder", "oracle"])
            procs.spawn("query", ["--connect", endpoint, "--http", f"127.0.0.1:{http_port}"],
                        module="crossmaps.services.query.main")
            if not ready.wait(120):
                raise RuntimeError("the synthetic mapper did not start")
            with httpx.Client(base_url=url, timeout=30.0) as client:
                _wait_ready(client, procs, 120.0)
                for i in range(rovers):
                    procs.spawn(f"bridge{i}", sim_bridge_argv(["--connect", endpoint],
                                                              scenario, i, rovers, "1.0"))
                _wait_streaming(client, procs, rovers, 60.0)
                body: dict[str, Any] = {"memory": memory, "top_k": 5,
                                        "include_heatmap": include_heatmap}
                for text in texts:  # warm the text cache
                    client.post("/api/v1/query", json={**body, "text": text}).raise_for_status()
                before = _frames_fused(client)
                latencies, errors, elapsed = _run_clients(url, body, texts, clients, seconds,
                                                          unique_texts)
                after = _frames_fused(client)
                stats = client.get("/api/v1/map").json()
            if procs.failed():
                raise RuntimeError(f"processes failed during the run: {procs.failed()}")
        finally:
            stop.set()
            mapper.join(15)
            if mapper.is_alive():
                mapper.kill()
            procs.stop()
    if not latencies:
        raise RuntimeError(f"no query succeeded ({errors} errors)")
    return {
        "query_ms_p50": round(statistics.median(latencies), 2),
        "query_ms_p99": round(_percentile(latencies, 0.99), 2),
        "query_ms_max": round(max(latencies), 2),
        "queries_per_s": round(len(latencies) / elapsed, 1),
        "queries": len(latencies),
        "errors": errors,
        "frames_fused_per_s": round((after - before) / elapsed, 1),
        "cells_stm": stats["cells"].get("stm", 0),
        "cells_ltm": stats["cells"].get("ltm", 0),
        "cells": cells, "clients": clients, "seconds": seconds, "rovers": rovers,
        "memory": memory, "include_heatmap": include_heatmap, "scenario": scenario,
        "unique_texts": unique_texts,
        "cpu_count": os.cpu_count(), "machine_probe_ms": probe_ms,
    }


def _wait_ready(client: httpx.Client, procs: _Processes, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if procs.failed():
            raise RuntimeError(f"processes failed while starting: {procs.failed()}")
        try:
            if client.get("/readyz").status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise RuntimeError("the query service did not become ready")


def _frames_fused(client: httpx.Client) -> int:
    rovers = client.get("/api/v1/map").json()["rovers"]
    return sum(r["frames_fused"] for r in rovers if r["rover_id"] != "synthetic")


def _wait_streaming(client: httpx.Client, procs: _Processes, rovers: int,
                    timeout_s: float) -> None:
    """Until every simulated rover has had a frame fused."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if procs.failed():
            raise RuntimeError(f"processes failed while starting: {procs.failed()}")
        seen = client.get("/api/v1/map").json()["rovers"]
        if sum(r["frames_fused"] > 0 for r in seen if r["rover_id"] != "synthetic") >= rovers:
            return
        time.sleep(0.2)
    raise RuntimeError("the rovers' frames did not reach the map")


def _run_clients(url: str, body: dict[str, Any], texts: list[str], clients: int,
                 seconds: float, unique_texts: bool) -> tuple[list[float], int, float]:
    """(latencies in ms, failed requests, wall seconds) of `clients` threads asking in turn."""
    latencies: list[list[float]] = [[] for _ in range(clients)]
    errors = [0] * clients
    start = threading.Barrier(clients + 1)
    done = threading.Event()

    def client_loop(index: int) -> None:
        with httpx.Client(base_url=url, timeout=30.0) as client:
            start.wait()
            i = index
            while not done.is_set():
                began = time.perf_counter()
                text = texts[i % len(texts)]
                if unique_texts:
                    text = f"{text} number {index}.{i}"
                response = client.post("/api/v1/query", json={**body, "text": text})
                _ = response.content
                if response.status_code == 200:
                    latencies[index].append((time.perf_counter() - began) * 1e3)
                else:
                    errors[index] += 1
                i += 1

    threads = [threading.Thread(target=client_loop, args=(i,), daemon=True)
               for i in range(clients)]
    for thread in threads:
        thread.start()
    start.wait()
    began = time.perf_counter()
    time.sleep(seconds)
    done.set()
    for thread in threads:
        thread.join(60)
    elapsed = time.perf_counter() - began
    return [ms for per_client in latencies for ms in per_client], sum(errors), elapsed
