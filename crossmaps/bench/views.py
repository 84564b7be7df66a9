"""Benchmark of views (standing questions) while a fleet streams (figures, not tests).

The whole system runs as separate processes on 127.0.0.1: a router, an oracle encoder, the
mapper, the query service and `rovers` simulated rovers streaming in real time. First the
mapper's CPU is measured for `seconds` with no view; then `views` views are made over HTTP
(the scenario's texts in turn, each view one text, a few with a region), each followed by a
server-sent-event client, and the mapper's CPU is measured again for as long, while every
event is timed: from `changed_wall_s` (the wall time of the first change of the map the answer
reflects, which the mapper stamps right after fusing the frame) to its arrival at the SSE
client, both on this machine's clock. A Zenoh subscriber on every view's answer key gives those
stamps, and times each answer's arrival there too (`zenoh_push_ms_*`: the mapper's part of the
push, without the query service's relay to the SSE clients). The CPU share is per frame
fused, so that a phase that fused more frames is not charged for them.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import queue
import statistics
import tempfile
import threading
import time
from pathlib import Path

import httpx

from crossmaps.bench.query_http import _percentile, _Processes, _wait_ready
from crossmaps.tools.procs import free_port, sim_bridge_argv

DEFAULT_SCENARIO = "office-noisy"
"""75 s of frames per rover at real time: both phases and the start-up fit in it."""
FIRST_EVENT_PROBES = 5
"""Views made one at a time, each timed from its POST to its first event at a new client."""


def _first_event_ms(client: httpx.Client, url: str, text: str) -> float:
    """Milliseconds from a view's POST to its first server-sent event (the view then goes)."""
    began = time.perf_counter()
    response = client.post("/api/v1/views", json={"texts": [text], "memory": "fused"})
    response.raise_for_status()
    view_id = response.json()["id"]
    with httpx.Client(timeout=httpx.Timeout(10.0, read=10.0)) as sse, \
            sse.stream("GET", f"{url}/api/v1/views/{view_id}/events") as events:
        for line in events.iter_lines():
            if line.startswith("data:"):
                break
    elapsed = (time.perf_counter() - began) * 1e3
    client.delete(f"/api/v1/views/{view_id}")
    return elapsed


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (/proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _frames(client: httpx.Client) -> int:
    return sum(r["frames_fused"] for r in client.get("/api/v1/map").json()["rovers"])


class _SseClients:
    """`ids` event streams on one asyncio loop in a thread: (view, seq, receive wall s)."""

    def __init__(self, url: str, ids: list[str]) -> None:
        self.url, self.ids = url, ids
        self.received: queue.Queue[tuple[str, int, float]] = queue.Queue()
        self.first: dict[str, float] = {}
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._tasks: list[asyncio.Future] = []

    def __enter__(self) -> _SseClients:
        self._thread.start()
        self._client = httpx.AsyncClient(timeout=httpx.Timeout(10.0, read=None),
                                         limits=httpx.Limits(max_connections=len(self.ids) + 8))
        self._tasks = [asyncio.run_coroutine_threadsafe(self._follow(v), self._loop)
                       for v in self.ids]
        return self

    async def _follow(self, view_id: str) -> None:
        async with self._client.stream("GET", f"{self.url}/api/v1/views/{view_id}/events"
                                       ) as response:
            async for line in response.aiter_lines():
                if line.startswith("data:"):
                    data = json.loads(line[5:])
                    now = time.time()
                    self.first.setdefault(view_id, now)
                    self.received.put((view_id, data["seq"], now))

    def __exit__(self, *exc: object) -> None:
        for task in self._tasks:
            task.cancel()
        asyncio.run_coroutine_threadsafe(self._client.aclose(), self._loop).result(10)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(10)


def bench_views(views: int = 100, rovers: int = 4, seconds: float = 15.0,
                min_interval_s: float = 0.1, scenario: str = DEFAULT_SCENARIO) -> dict:
    """Push latency (fusion of a changing frame to the SSE event), events per second and the
    mapper's CPU with and without `views` views while `rovers` rovers stream."""
    import zenoh

    from crossmaps.bench.probe import machine_probe_ms
    from crossmaps.shared import wire
    from crossmaps.shared.sim.scenario import load_scenario
    from crossmaps.shared.transport import ZenohFlags, open_session

    logging.getLogger("httpx").setLevel(logging.WARNING)
    loaded = load_scenario(scenario)
    texts = [q.text for q in loaded.queries] or ["a chair"]
    probe_ms = machine_probe_ms()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    http_port = free_port()
    url = f"http://127.0.0.1:{http_port}"
    stamps: dict[tuple[str, int], float] = {}
    arrived: dict[tuple[str, int], float] = {}

    def on_answer(sample: zenoh.Sample) -> None:
        answer = wire.decode(sample.payload.to_bytes(), wire.ViewAnswer)
        stamps[(answer.view_id, answer.seq)] = answer.changed_wall_s
        arrived[(answer.view_id, answer.seq)] = time.time()

    with tempfile.TemporaryDirectory(prefix="crossmaps-bench-") as logs:
        procs = _Processes(Path(logs))
        try:
            procs.spawn("router", ["router", "--listen", endpoint])
            procs.spawn("encoder", ["encoder", "--connect", endpoint, "--encoder", "oracle"])
            procs.spawn("mapper", ["mapper", "--connect", endpoint])
            procs.spawn("query", ["--connect", endpoint, "--http", f"127.0.0.1:{http_port}"],
                        module="crossmaps.services.query.main")
            mapper_pid = procs.running["mapper"].pid
            with httpx.Client(base_url=url, timeout=30.0) as client, \
                    open_session(ZenohFlags(connect=(endpoint,))) as session:
                _wait_ready(client, procs, 120.0)
                for text in texts:  # the encoder's text queryable is up, the cache warm
                    _retry(lambda t=text: client.post("/api/v1/query", json={"text": t}))
                subscriber = session.declare_subscriber(wire.Keys().view_answer(wire.ANY),
                                                        on_answer)
                for i in range(rovers):
                    procs.spawn(f"bridge{i}", sim_bridge_argv(["--connect", endpoint],
                                                              scenario, i, rovers, "1.0"))
                _wait_frames(client, procs, rovers)
                without = _measure(client, mapper_pid, seconds)
                first_ms = [_first_event_ms(client, url, texts[i % len(texts)])
                            for i in range(FIRST_EVENT_PROBES)]
                ids = []
                width, height = loaded.world.size_m
                for i in range(views):
                    region = None if i % 4 else {"x_min_m": 0.0, "y_min_m": 0.0,
                                                 "x_max_m": width / 2, "y_max_m": height}
                    response = client.post("/api/v1/views", json={
                        "texts": [texts[i % len(texts)]], "memory": "fused", "top_k": 3,
                        "region": region, "min_interval_s": min_interval_s})
                    response.raise_for_status()
                    ids.append(response.json()["id"])
                with _SseClients(url, ids) as sse:
                    deadline = time.monotonic() + 30.0
                    while len(sse.first) < views and time.monotonic() < deadline:
                        time.sleep(0.05)
                    while not sse.received.empty():
                        sse.received.get()  # the first events: the answers at creation
                    counters_before = _mapper_counters(session)
                    with_views = _measure(client, mapper_pid, seconds)
                    events = []
                    while not sse.received.empty():
                        events.append(sse.received.get())
                    counters = _mapper_counters(session)
                subscriber.undeclare()
                for view_id in ids:
                    client.delete(f"/api/v1/views/{view_id}")
            if procs.failed():
                raise RuntimeError(f"processes failed during the run: {procs.failed()}")
        finally:
            procs.stop()
    # Every answer of the phase but the views' first (their creation, drained before it).
    pushes = [(at - stamps[(v, seq)]) * 1e3 for v, seq, at in events
              if (v, seq) in stamps and seq > 1]
    # The same answers at the Zenoh subscriber: what the mapper took, less the relay.
    zenoh_pushes = [(arrived[(v, seq)] - stamps[(v, seq)]) * 1e3 for v, seq, _ in events
                    if (v, seq) in arrived and seq > 1]
    in_phase = {k: counters.get(k, 0) - counters_before.get(k, 0)
                for k in ("views_passes", "views_pass_held_ms", "views_pass_cpu_ms",
                          "drop.queue_full")}
    share = {name: phase["cpu_s"] / phase["wall_s"] for name, phase in
             (("without", without), ("with", with_views))}
    per_frame = {name: phase["cpu_s"] / max(1, phase["frames"]) for name, phase in
                 (("without", without), ("with", with_views))}
    return {
        "push_ms_p50": round(statistics.median(pushes), 1) if pushes else None,
        "push_ms_p99": round(_percentile(pushes, 0.99), 1) if pushes else None,
        "push_ms_max": round(max(pushes), 1) if pushes else None,
        "pushes": len(pushes),
        "zenoh_push_ms_p50": round(statistics.median(zenoh_pushes), 1) if zenoh_pushes else None,
        "zenoh_push_ms_p99": round(_percentile(zenoh_pushes, 0.99), 1) if zenoh_pushes else None,
        "events": len(events),
        "mapper_views_passes": counters.get("views_passes"),
        "mapper_views_answered": counters.get("views_answered"),
        "mapper_views_published": counters.get("views_published"),
        "phase_views_passes": in_phase["views_passes"],
        "phase_pass_held_ms_mean": round(in_phase["views_pass_held_ms"]
                                         / max(1, in_phase["views_passes"]), 1),
        "phase_pass_cpu_ms_mean": round(in_phase["views_pass_cpu_ms"]
                                        / max(1, in_phase["views_passes"]), 1),
        "phase_frames_dropped_at_fusion": in_phase["drop.queue_full"],
        "events_per_s": round(len(events) / with_views["wall_s"], 1),
        "first_event_ms_max": round(max(first_ms), 1),
        "mapper_cpu_share_without_views": round(share["without"], 3),
        "mapper_cpu_share_with_views": round(share["with"], 3),
        "mapper_cpu_ms_per_frame_without_views": round(per_frame["without"] * 1e3, 2),
        "mapper_cpu_ms_per_frame_with_views": round(per_frame["with"] * 1e3, 2),
        "views_cpu_overhead": round(per_frame["with"] / per_frame["without"] - 1.0, 3)
        if per_frame["without"] > 0 else None,
        "frames_per_s_without_views": round(without["frames"] / without["wall_s"], 1),
        "frames_per_s_with_views": round(with_views["frames"] / with_views["wall_s"], 1),
        "views": views, "rovers": rovers, "seconds": seconds,
        "min_interval_s": min_interval_s, "scenario": scenario,
        "cpu_count": os.cpu_count(), "machine_probe_ms": probe_ms,
    }


def _mapper_counters(session) -> dict:
    """The mapper's health counters now (empty when it does not answer)."""
    from crossmaps.shared.client import MapClient

    return next((h.counters for h in MapClient(session).health("mapper")), {})


def _retry(call, attempts: int = 100) -> None:
    for _ in range(attempts):
        try:
            if call().status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise RuntimeError("the query service never answered")


def _wait_frames(client: httpx.Client, procs: _Processes, rovers: int) -> None:
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        if procs.failed():
            raise RuntimeError(f"processes failed while starting: {procs.failed()}")
        seen = client.get("/api/v1/map").json()["rovers"]
        if sum(r["frames_fused"] > 0 for r in seen) >= rovers:
            return
        time.sleep(0.2)
    raise RuntimeError("the rovers' frames did not reach the map")


def _measure(client: httpx.Client, pid: int, seconds: float) -> dict[str, float]:
    """The mapper's CPU seconds and frames fused over `seconds` of wall time."""
    frames, cpu, wall = _frames(client), _cpu_s(pid), time.monotonic()
    time.sleep(seconds)
    return {"cpu_s": _cpu_s(pid) - cpu, "wall_s": time.monotonic() - wall,
            "frames": _frames(client) - frames}
