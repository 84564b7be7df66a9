"""How fast the `ros2` source turns a live RGB-D stream into SourceFrames, and at what CPU cost.

An emulated rover (`python -m crossmaps.tools.ros2_emulator`, in a process of its own
that also runs the Zenoh router) sends 640x480 rgb8 colour, 16UC1 depth, CameraInfo, /tf and
/tf_static as rmw_zenoh does; this process runs only the source. Two passes: as fast as the
rover can send (throughput of the source, which keeps the newest frames when it falls behind),
then at a camera's 30 Hz (the CPU share a real camera costs). CPU is this process's CPU time
(all threads: Zenoh's receive threads and the decoding) over wall time, one core = 100.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import time
from typing import Any

from crossmaps.services.bridge.sources.ros2 import Ros2Source, Ros2SourceConfig
from crossmaps.tools.procs import child_options, free_port

logger = logging.getLogger(__name__)

_CAMERA_RATE_HZ = 30.0


def _one_pass(frames: int, width: int, height: int, rate_hz: float, release: str,
              shared_memory: bool) -> dict[str, Any]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # the rover sends more than we read, so every measured frame comes while the stream flows
    # (a stream's last colour image would otherwise wait for the idle timeout to be settled)
    sent = 2 * frames if rate_hz <= 0 else frames + 3
    argv = [sys.executable, "-m", "crossmaps.tools.ros2_emulator", "--listen", endpoint,
            "--connect", endpoint, "--frames", str(sent), "--width", str(width), "--height",
            str(height), "--rate-hz", str(rate_hz), "--release", release, "--linger-s", "3"]
    if shared_memory:
        argv.append("--shm")
    rover = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"}, **child_options())
    try:
        config = Ros2SourceConfig(connect=(endpoint,), release=release, max_frames=frames,
                                  idle_timeout_s=1.0, duration_s=120.0, connect_timeout_s=60.0,
                                  shared_memory=shared_memory)
        stamps: list[tuple[float, float]] = []
        kept = []
        with Ros2Source("-", config) as source:
            for frame in source:
                stamps.append((time.perf_counter(), time.process_time()))
                if len(kept) < 10:
                    kept.append(frame)
            stats = source.stats()
    finally:
        try:
            rover.wait(timeout=30)
        except subprocess.TimeoutExpired:
            rover.kill()
            rover.wait()
    if len(stamps) < 2:
        tail = rover.stderr.read().decode(errors="replace")[-2000:] if rover.stderr else ""
        raise RuntimeError(f"ros2 bench: {len(stamps)} frames came through; rover said:\n{tail}")
    if rover.stderr:
        rover.stderr.close()
    wall_s = stamps[-1][0] - stamps[0][0]
    cpu_s = stamps[-1][1] - stamps[0][1]
    spans = len(stamps) - 1
    return {"frames": len(stamps), "stats": stats, "frames_per_s": spans / wall_s,
            "ms_per_frame": wall_s / spans * 1e3, "cpu_ms_per_frame": cpu_s / spans * 1e3,
            "cpu_percent": cpu_s / wall_s * 100.0, "kept": kept}


def bench_ros2_ingest(frames: int = 150, width: int = 640, height: int = 480,
                      release: str = "jazzy", shared_memory: bool = False) -> dict[str, Any]:
    """Frames per second and CPU of the ros2 source at `width` x `height` RGB + depth.

    `frames_per_s`, `ms_per_frame` (wall) and `cpu_ms_per_frame` come from the pass at the rover's
    full speed (where the rover or the router may be the limit: then `cpu_percent_full_speed` is
    under 100 and `one_core_capacity_frames_per_s`, 1000 / cpu_ms_per_frame, is what one core of
    this process could take); `cpu_percent` is the CPU share at 30 Hz, `frames_per_s_at_30hz`
    what came through then. `to_wire_ms_per_frame` is the bridge's next step (JPEG + PNG),
    measured apart.
    """
    if frames < 2 or width < 1 or height < 1:
        raise ValueError("frames >= 2 and a positive image size")
    full = _one_pass(frames, width, height, 0.0, release, shared_memory)
    camera = _one_pass(frames, width, height, _CAMERA_RATE_HZ, release, shared_memory)
    start = time.perf_counter()
    for frame in full["kept"]:
        frame.to_wire("bench")
    to_wire_ms = (time.perf_counter() - start) / len(full["kept"]) * 1e3
    def dropped(stats: dict[str, int]) -> dict[str, int]:
        return {k: v for k, v in stats.items()
                if k in ("dropped_queue_full", "lost_samples", "no_depth", "no_pose") and v}

    result = {
        "frames": frames, "width": width, "height": height, "release": release,
        "frames_per_s": round(full["frames_per_s"], 1),
        "ms_per_frame": round(full["ms_per_frame"], 2),
        "cpu_ms_per_frame": round(full["cpu_ms_per_frame"], 2),
        "one_core_capacity_frames_per_s": round(1e3 / full["cpu_ms_per_frame"], 1),
        "cpu_percent_full_speed": round(full["cpu_percent"], 1),
        "frames_received_full_speed": full["frames"],
        "dropped_full_speed": dropped(full["stats"]),
        "cpu_percent": round(camera["cpu_percent"], 1),
        "frames_per_s_at_30hz": round(camera["frames_per_s"], 1),
        "frames_received_at_30hz": camera["frames"],
        "dropped_at_30hz": dropped(camera["stats"]),
        "to_wire_ms_per_frame": round(to_wire_ms, 2),
        "shared_memory": shared_memory,
        "target_frames_per_s": _CAMERA_RATE_HZ,
    }
    logger.info("ros2 ingest bench: %s", result)
    return result
