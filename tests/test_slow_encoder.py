"""The real open_clip path with a slow encoder (`tests/slow_encoder.py`: each batch sleeps inside
the embedder, as a CPU CLIP does): it stops at once when told to, even mid-batch."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import pytest

from crossmaps.shared.client import MapClient
from crossmaps.shared.transport import ZenohFlags, open_session
from crossmaps.tools.procs import free_port
from crossmaps.tools.stack import Stack, _mapper_settings

pytestmark = pytest.mark.integration
TUM_DIR = Path(__file__).parent / "data" / "tum-fr1-xyz-4"
"""Real TUM fr1/xyz frames with colour (the benches' 30-frame copy has depth only)."""
CAMERA_ENCODER = ["--encoder", "open_clip", "--embedder-option", "model=ViT-S-32",
                  "--embedder-option", "pretrained=none", "--embedder-option", "device=cpu",
                  "--tile-grids", "2x1,4x2"]
"""A test-sized random-weight CLIP on a coarse tiling (the real code path, no download)."""


def slow_encoder(stack: Stack, delay_s: float) -> subprocess.Popen:
    return stack.spawn("encoder", [str(delay_s), "encoder", "--connect", stack.router_endpoint,
                                   *CAMERA_ENCODER], module="tests.slow_encoder")


def _wait_counter(client: MapClient, service: str, counter: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(h.counters.get(counter, 0) > 0 for h in client.health(service)):
            return
        time.sleep(0.2)
    raise AssertionError(f"{service} never reported {counter} > 0")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_encoder_stops_mid_batch(sig: signal.Signals) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stack = Stack(endpoint)
    try:
        stack.spawn("router", ["router", "--listen", endpoint])
        encoder = slow_encoder(stack, delay_s=300.0)
        with open_session(ZenohFlags(connect=(endpoint,))) as session:
            client = MapClient(session)
            stack.spawn("bridge", ["bridge", "--connect", endpoint, "--source", f"tum:{TUM_DIR}",
                                   "--rover-id", "rover0", "--speed", "max", "--max-frames", "3"])
            _wait_counter(client, "encoder", "running_frames", timeout_s=90.0)
            started = time.monotonic()
            encoder.send_signal(sig)
            # Its batch has 300 s to go: the encoder must not wait for it (nor be killed).
            assert encoder.wait(timeout=30) == 0, stack.last_lines("encoder")
            print(f"encoder stopped {time.monotonic() - started:.2f} s after {sig.name}")
    finally:
        stack.stop()


def test_a_max_speed_replay_through_a_slow_encoder_loses_no_frame(tmp_path: Path) -> None:
    # Each frame spends 6 s in the encoder, as in a CPU CLIP: longer than the bridge's looks at
    # the pipeline (1 s, 3 idle ones to give up) and than the mapper's default join (5 s), so
    # only the encoder's report of the frame in its model keeps the window open, and only the
    # join that `up` sets beside a model encoder keeps the frame waiting for its tiles.
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stack = Stack(endpoint)
    try:
        stack.spawn("router", ["router", "--listen", endpoint])
        config = tmp_path / "mapper.toml"  # as `crossmaps up` sets it beside a CLIP
        config.write_text(_mapper_settings("open_clip", recorded=False))
        stack.spawn("mapper", ["mapper", "--connect", endpoint, "--mapper-config", str(config)])
        slow_encoder(stack, delay_s=6.0)
        with open_session(ZenohFlags(connect=(endpoint,))) as session:
            client = MapClient(session, timeout_s=10.0)
            client.wait_until_alive(120.0)
            bridge = stack.spawn("bridge", ["bridge", "--connect", endpoint, "--source",
                                            f"tum:{TUM_DIR}", "--rover-id", "tum",
                                            "--speed", "max"])
            assert bridge.wait(timeout=180) == 0, stack.last_lines("bridge")
            fused = {r.rover_id: r.frames_fused for r in client.stats().rovers}
            assert fused == {"tum": 4}
            assert "4 frames sent = 4 fused + 0 given up" in stack.last_lines("bridge")
            (encoder,) = client.health("encoder")
            assert encoder.counters["frames_encoded"] == 4
            assert not any(v for k, v in encoder.counters.items() if k.startswith("drop."))
    finally:
        stack.stop()


def test_a_replay_gives_frames_up_only_when_a_service_is_gone_and_counts_them() -> None:
    # No encoder at all: the mapper holds each frame, nothing will ever encode it; after
    # `service_gone_s` (5 s) the bridge gives it up, counted, and goes on to the next.
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stack = Stack(endpoint)
    try:
        stack.spawn("router", ["router", "--listen", endpoint])
        stack.spawn("mapper", ["mapper", "--connect", endpoint])
        with open_session(ZenohFlags(connect=(endpoint,))) as session:
            client = MapClient(session, timeout_s=10.0)
            deadline = time.monotonic() + 90.0
            while not client.alive()["mapper"]:
                assert time.monotonic() < deadline, "no mapper"
                time.sleep(0.3)
            bridge = stack.spawn("bridge", ["bridge", "--connect", endpoint, "--source",
                                            f"tum:{TUM_DIR}", "--rover-id", "tum",
                                            "--speed", "max", "--max-frames", "2"])
            assert bridge.wait(timeout=120) == 0, stack.last_lines("bridge")
            assert ("2 frames sent = 0 fused + 2 given up (encoder_gone 2, mapper_gone 0, "
                    "pipeline_idle 0) + 0 unacknowledged") in stack.last_lines("bridge")
    finally:
        stack.stop()
