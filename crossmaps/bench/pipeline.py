"""`crossmaps bench pipeline`: the whole stack under a fleet's load, as separate processes.

N simulated rovers stream 320 x 240 frames in real time (frames pre-rendered, and all rovers
held until every one is ready, so the simulator does not compete for the CPU) through a
router, one label-oracle encoder and the mapper. A probe session on the router records when
each frame is published and when its map update arrives: latency is frame published -> map
updated, both seen on the probe's clock. Every frame sent is
either fused or counted once, by reason, from the mapper's own counters once it has settled
(`tools/accounting.py`: the encoders' drops are the causes, not extra losses), and
`frames_unaccounted` says how far that is off. Where the time goes: each service's CPU seconds
while the fleet streams (from /proc; the bridges' rendering apart), per frame sent, the
encoder's queue waits, and `machine_probe_ms`.
"""

from __future__ import annotations

import resource
import signal
import statistics
import threading
import time

import numpy as np
import zenoh

from crossmaps.bench.probe import machine_probe_ms
from crossmaps.shared import wire
from crossmaps.shared.client import MapClient
from crossmaps.shared.transport import ZenohFlags, open_session
from crossmaps.tools.accounting import account_frames, settle
from crossmaps.tools.procs import cpu_seconds, free_port, sim_bridge_argv
from crossmaps.tools.stack import Stack

SCENARIO = "fleet-bench"
ENCODER_MAX_QUEUE_WAIT_MS = 2500.0
"""Half the mapper's join timeout (5 s): an overloaded encoder gives up the frames whose
geometry the join will have let go, instead of making every frame late."""


def _wait_sources_ready(stack: Stack, names: list[str], timeout_s: float) -> None:
    """Wait until each held bridge has said 'source ready' (its frames rendered)."""
    deadline = time.monotonic() + timeout_s
    waiting = list(names)
    while waiting:
        for name in list(waiting):
            if stack.processes[name].poll() is not None:
                raise RuntimeError(stack.failure_report(name))
            if "source ready" in stack.last_lines(name):
                waiting.remove(name)
        if waiting and time.monotonic() > deadline:
            raise RuntimeError(f"{len(waiting)} bridges not ready after {timeout_s:.0f} s")
        time.sleep(0.2)


def bench_pipeline(rovers: int = 4, fps: float = 10.0, seconds: float = 30.0,
                   shared_memory: bool = True) -> dict:
    probe_ms = machine_probe_ms()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    shm = [] if shared_memory else ["--no-shm"]
    stack = Stack(endpoint)
    published: dict[tuple[str, int], float] = {}
    fused: dict[tuple[str, int], float] = {}
    lock = threading.Lock()

    def on_frame(sample: zenoh.Sample) -> None:
        now = time.monotonic()
        frame = wire.decode(sample.payload.to_bytes(), wire.Frame)  # headers only: ~0.1 ms
        with lock:
            published[(frame.rover_id, frame.seq)] = now

    def on_update(sample: zenoh.Sample) -> None:
        now = time.monotonic()
        update = wire.decode(sample.payload.to_bytes(), wire.MapUpdate)
        with lock:
            fused[(update.rover_id, update.seq)] = now

    try:
        stack.spawn("router", ["router", "--listen", endpoint, *shm])
        stack.spawn("mapper", ["mapper", "--connect", endpoint, *shm])
        stack.spawn("encoder", ["encoder", "--connect", endpoint, *shm, "--encoder", "oracle",
                                "--embedder-option", "label_noise=0.3",
                                "--max-queue-wait-ms", str(ENCODER_MAX_QUEUE_WAIT_MS)])
        with open_session(ZenohFlags(connect=(endpoint,), shared_memory=shared_memory)) as s:
            client = MapClient(s, timeout_s=10.0)
            client.wait_until_alive(120.0)
            keys = client.keys
            subscribers = [s.declare_subscriber(keys.frame(wire.ANY), on_frame),
                           s.declare_subscriber(keys.map_update(), on_update)]
            frames_per_rover = int(seconds * fps)
            bridges = [stack.spawn(f"bridge{i}", sim_bridge_argv(
                ["--connect", endpoint, *shm], SCENARIO, i, rovers, str(fps / 10.0),
                "--source-option", "preload=true", "--source-option", f"frames={frames_per_rover}",
                "--max-frames", str(frames_per_rover), "--hold")) for i in range(rovers)]
            # Each bridge renders its frames first (16 of them on 2 cores take minutes), and
            # all stream together once all are ready: the clock measures the map host, not the
            # simulator of every rover sharing its cores.
            _wait_sources_ready(stack, [f"bridge{i}" for i in range(rovers)],
                                timeout_s=240.0 * max(1.0, rovers / 4))
            services = ("router", "mapper", "encoder")
            cpu_at_start = {name: cpu_seconds(stack.processes[name].pid) or 0.0
                            for name in services}
            bridges_render_cpu_s = sum(cpu_seconds(b.pid) or 0.0 for b in bridges)
            for bridge in bridges:
                bridge.send_signal(signal.SIGUSR1)
            deadline = time.monotonic() + (seconds * 4 + 60) * max(1.0, rovers / 4)
            for bridge in bridges:
                bridge.wait(max(1.0, deadline - time.monotonic()))
            # The bridges are the only children reaped so far: theirs is all of RUSAGE_CHILDREN.
            children = resource.getrusage(resource.RUSAGE_CHILDREN)
            bridges_cpu_s = children.ru_utime + children.ru_stime - bridges_render_cpu_s
            # The encoder may still hold each rover's queued frames: a big fleet settles late.
            mapper = settle(lambda: next((h.counters for h in client.health("mapper")), {}),
                            timeout_s=30.0 * max(1.0, rovers / 4))
            replies = client.health("encoder") + client.health("mapper")
            encoders = [h.counters for h in replies if h.service == "encoder"]
            rss_mb = {h.service: round(h.rss_mb, 1) for h in replies}
            cpu_s = {name: (cpu_seconds(stack.processes[name].pid) or 0.0) - cpu_at_start[name]
                     for name in services}
            for sub in subscribers:
                sub.undeclare()
    finally:
        stack.stop()

    from crossmaps.shared.sim.world import SimWorld

    per_rover = min(frames_per_rover, SimWorld(SCENARIO).frame_count)
    sent = sum(per_rover for bridge in bridges if bridge.returncode == 0)
    with lock:
        latencies = [(fused[k] - published[k]) * 1e3 for k in fused if k in published]
        frames_fused = len(fused)
        frames_seen = len(published)
    # The account is one snapshot of the mapper's counters: frames fused after it (had it not
    # settled) would otherwise be counted both as fused and as not yet received.
    account = account_frames(sent, mapper.get("frames_fused", 0), mapper, encoders)
    encoder = encoders[0] if encoders else {}
    return {
        "rovers": rovers,
        "fps": fps,
        "seconds": seconds,
        "frames_in": sent,
        "frames_seen_by_probe": frames_seen,
        "frames_fused": account.fused,
        "frames_fused_seen_by_probe": frames_fused,
        "settled": not mapper.get("join_pending", 0) and not mapper.get("queue", 0),
        "frames_dropped": account.dropped,
        "drop_causes": account.causes,
        "frames_unaccounted": account.unaccounted,
        "latency_ms_p50": round(statistics.median(latencies), 1) if latencies else None,
        "latency_ms_p99": round(float(np.percentile(latencies, 99)), 1) if latencies else None,
        "cpu_s": {**{k: round(v, 2) for k, v in cpu_s.items()},
                  "bridges": round(bridges_cpu_s, 2)},
        "cpu_ms_per_frame_sent": {k: round(v * 1e3 / max(1, sent), 2)
                                  for k, v in {**cpu_s, "bridges": bridges_cpu_s}.items()},
        "bridges_render_cpu_s": round(bridges_render_cpu_s, 2),
        "mapper_join": {k: v for k, v in sorted(mapper.items()) if k.startswith("join.")},
        "encoder_frames": {k: v for k, v in sorted(encoder.items())
                           if k.startswith(("frames", "drop.", "tiles"))},
        "encoder_queue_wait_ms_p50": encoder.get("queue_wait_p50_us", 0) / 1e3,
        "encoder_queue_wait_ms_p99": encoder.get("queue_wait_p99_us", 0) / 1e3,
        "rss_mb": rss_mb,
        "machine_probe_ms": probe_ms,
        "transport": "zenoh tcp loopback" + (" + shared memory" if shared_memory else
                                             ", shared memory off"),
        "width": 320,
        "height": 240,
    }
