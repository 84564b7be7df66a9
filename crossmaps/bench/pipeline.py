"""`crossmaps bench pipeline`: the whole stack under a fleet's load, as separate processes.

N simulated rovers stream 320 x 240 frames in real time (frames pre-rendered, so the simulator
does not compete for the CPU) through a router, one label-oracle encoder and the mapper. A probe
session on the router records when each frame is published and when its map update arrives:
latency is frame published -> map updated, both seen on the probe's clock. Every frame sent is
either fused or counted by reason from the services' own counters.
"""

from __future__ import annotations

import statistics
import threading
import time
from collections import Counter

import numpy as np
import zenoh

from crossmaps.shared import wire
from crossmaps.shared.client import MapClient
from crossmaps.shared.transport import ZenohFlags, open_session
from crossmaps.tools.procs import free_port
from crossmaps.tools.stack import Stack

SCENARIO = "fleet-bench"


def bench_pipeline(rovers: int = 4, fps: float = 10.0, seconds: float = 30.0,
                   shared_memory: bool = True) -> dict:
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
                                "--embedder-option", "label_noise=0.3"])
        with open_session(ZenohFlags(connect=(endpoint,), shared_memory=shared_memory)) as s:
            client = MapClient(s, timeout_s=10.0)
            client.wait_until_alive(120.0)
            keys = client.keys
            subscribers = [s.declare_subscriber(keys.frame(wire.ANY), on_frame),
                           s.declare_subscriber(keys.map_update(), on_update)]
            frames_per_rover = int(seconds * fps)
            bridges = [stack.spawn(f"bridge{i}", [
                "bridge", "--connect", endpoint, *shm, "--source", f"sim:{SCENARIO}",
                "--rover-id", f"rover{i}", "--speed", str(fps / 10.0),
                "--source-option", f"rover_index={i}", "--source-option", f"rover_count={rovers}",
                "--source-option", "preload=true",
                "--max-frames", str(frames_per_rover)]) for i in range(rovers)]
            for bridge in bridges:
                bridge.wait(seconds * 4 + 180)
            time.sleep(2.0)
            health = {h.service + ":" + h.instance_id: h.counters for h in client.health()}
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
    dropped: Counter[str] = Counter()
    for name, counters in health.items():
        for key, value in counters.items():
            if value and (key.startswith(("drop.", "join.orphan", "join.late",
                                          "join.evicted", "join.duplicate"))):
                dropped[f"{name.split(':')[0]}.{key}"] += value
    never_arrived = max(0, sent - len(published))
    if never_arrived:
        dropped["transport.not_received"] = never_arrived
    return {
        "rovers": rovers,
        "fps": fps,
        "seconds": seconds,
        "frames_in": sent,
        "frames_fused": frames_fused,
        "frames_dropped": dict(dropped),
        "frames_unaccounted": sent - frames_fused - _counted_frames(dropped),
        "latency_ms_p50": round(statistics.median(latencies), 1) if latencies else None,
        "latency_ms_p99": round(float(np.percentile(latencies, 99)), 1) if latencies else None,
        "transport": "zenoh tcp loopback" + (" + shared memory" if shared_memory else
                                             ", shared memory off"),
        "width": 320,
        "height": 240,
    }


def _counted_frames(dropped: Counter[str]) -> int:
    """Frames lost on the way (a duplicate is extra work, not a lost frame)."""
    frame_losses = ("encoder.drop.superseded", "encoder.drop.overloaded",
                    "encoder.drop.encode_error", "mapper.join.orphan_frame",
                    "mapper.join.evicted_frame", "mapper.drop.queue_full",
                    "mapper.drop.fusion_error", "mapper.drop.frame_invalid",
                    "mapper.drop.model_mismatch", "transport.not_received")
    return sum(v for k, v in dropped.items() if k in frame_losses)
