"""The services as real processes over real Zenoh on 127.0.0.1: rovers into one map, two encoders
sharing a stream, recorded sources, and garbage on every subscribed key."""

from __future__ import annotations

import json
import logging
import math
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from crossmaps.shared import wire
from crossmaps.shared.client import MapClient
from crossmaps.shared.config import TileScale
from crossmaps.shared.sim.world import SimWorld
from crossmaps.shared.tiles import TileLayout
from crossmaps.shared.transport import ZenohFlags, open_session
from crossmaps.tools.procs import free_port
from crossmaps.tools.stack import Stack
from tests.bags import BagSpec, write_bag

pytestmark = pytest.mark.integration
SCENARIO = "small-clean"
TUM_DIR = Path(__file__).parent / "data" / "tum-fr1-xyz-4"


def _bridge(stack: Stack, rover: str, source: str, *options: str) -> subprocess.Popen:
    argv = ["bridge", "--connect", stack.router_endpoint, "--source", source,
            "--rover-id", rover, "--speed", "max"]
    for option in options:
        argv += ["--source-option", option]
    return stack.spawn(f"bridge-{rover}", argv)


def _wait_fused(client: MapClient, rover: str, at_least: int, timeout_s: float = 60.0) -> int:
    deadline = time.monotonic() + timeout_s
    fused = 0
    while time.monotonic() < deadline:
        fused = next((r.frames_fused for r in client.stats().rovers if r.rover_id == rover), 0)
        if fused >= at_least:
            return fused
        time.sleep(0.3)
    return fused


@pytest.fixture(scope="module")
def stack():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stack = Stack(endpoint)
    stack.spawn("router", ["router", "--listen", endpoint])
    stack.spawn("mapper", ["mapper", "--connect", endpoint])
    for i in range(2):
        stack.spawn(f"encoder{i}", ["encoder", "--connect", endpoint, "--encoder", "oracle",
                                    "--encoder-id", f"enc{i}"])
    session = open_session(ZenohFlags(connect=(endpoint,)))
    stack.session = session
    stack.client = MapClient(session, timeout_s=15.0)
    stack.client.wait_until_alive(120.0)
    deadline = time.monotonic() + 30
    while len(stack.client.health("encoder")) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)  # both encoders see each other before the first frame
    yield stack
    session.close()
    stack.stop()


@pytest.fixture(scope="module")
def two_rovers(stack):
    """Two simulated rovers driven through the stack, with every tiles message recorded."""
    seen: list[tuple[str, int, str]] = []
    lock = threading.Lock()

    def on_tiles(sample: zenoh.Sample) -> None:
        tiles = wire.decode(sample.payload.to_bytes(), wire.TileEmbeddings)
        with lock:
            seen.append((tiles.rover_id, tiles.seq, tiles.encoder_id))

    subscriber = stack.session.declare_subscriber(stack.client.keys.tiles(wire.ANY), on_tiles)
    bridges = [_bridge(stack, f"rover{i}", f"sim:{SCENARIO}", f"rover_index={i}",
                       "rover_count=2") for i in range(2)]
    for bridge in bridges:
        assert bridge.wait(180) == 0
    frames = SimWorld(SCENARIO).frame_count
    for i in range(2):
        _wait_fused(stack.client, f"rover{i}", frames - 2, timeout_s=30)
    time.sleep(0.5)
    subscriber.undeclare()
    return seen


def _distance_to_class(world, class_name, x, y):
    best = math.inf
    for obj in world.objects_at(1e9):
        if obj.class_name == class_name and obj.present:
            x0, y0, x1, y1 = obj.footprint_bounds()
            best = min(best, math.hypot(max(x0 - x, 0, x - x1), max(y0 - y, 0, y - y1)))
    return best


def test_two_rovers_build_one_map(stack, two_rovers):
    stats = stack.client.stats()
    frames = SimWorld(SCENARIO).frame_count
    fused = {r.rover_id: r.frames_fused for r in stats.rovers}
    assert set(fused) == {"rover0", "rover1"}
    # every frame is fused, or accounted for by the mapper's counters
    mapper = stack.client.health("mapper")[0].counters
    lost = sum(v for k, v in mapper.items() if k.startswith(("join.orphan", "join.evicted",
                                                             "drop.")))
    assert sum(fused.values()) + lost >= 2 * frames - 2
    assert min(fused.values()) >= 0.9 * frames
    assert stats.cells["stm"] > 0 and stats.cells["ltm"] > 0
    world = SimWorld(SCENARIO)
    for spec in world.scenario.queries:
        _, vectors = stack.client.embed_text([spec.text])
        reply = stack.client.score(vectors[0], memory="fused", top_k=3, include_heatmap=True)
        top = reply.targets[0]
        assert _distance_to_class(world, spec.class_name, top.x_m, top.y_m) < 0.5, spec.text
        assert reply.heatmap is not None and reply.heatmap.array().shape == (
            reply.heatmap.height, reply.heatmap.width)


def test_two_encoders_share_the_stream_without_duplicates(two_rovers):
    counts = Counter((rover, seq) for rover, seq, _ in two_rovers)
    assert counts and max(counts.values()) == 1, "a frame was encoded twice"
    per_encoder = Counter(encoder for _, _, encoder in two_rovers)
    assert set(per_encoder) == {"enc0", "enc1"}
    assert min(per_encoder.values()) > 0.3 * len(two_rovers)  # both did a fair share


def _garbage(keys: wire.Keys) -> list[tuple[str, bytes]]:
    world = SimWorld(SCENARIO)
    frame = world.frame(0)
    images = wire.encode_frame_images(frame.rgb, frame.depth_m, 1000.0)
    good = wire.Frame(rover_id="junk", seq=1, stamp_s=1.0, intrinsics=frame.intrinsics,
                      depth_units_per_m=1000.0, odom_T_camera=frame.odom_T_camera.reshape(-1),
                      rgb_jpeg=images.rgb_jpeg, depth_png=images.depth_png)
    payload = wire.encode(good)
    doc = msgpack.unpackb(payload, raw=False)
    wrong_version = msgpack.packb({**doc, "v": 99}, use_bin_type=True)
    wrong_shape = msgpack.packb({**doc, "odom_T_camera": [1.0] * 15}, use_bin_type=True)
    nan_pose = msgpack.packb({**doc, "odom_T_camera": [math.nan] * 16}, use_bin_type=True)
    bad_id = msgpack.packb({**doc, "rover_id": "a/b"}, use_bin_type=True)
    all_missing = wire.encode_frame_images(frame.rgb, np.full_like(frame.depth_m, np.nan), 1000.0)
    nan_depth = wire.encode(wire.Frame(
        rover_id="junk", seq=2, stamp_s=2.0, intrinsics=frame.intrinsics,
        depth_units_per_m=1000.0, odom_T_camera=frame.odom_T_camera.reshape(-1),
        rgb_jpeg=all_missing.rgb_jpeg, depth_png=all_missing.depth_png))
    tiles_nan = bytearray(wire.encode(wire.TileEmbeddings.build(
        rover_id="junk", seq=1, stamp_s=1.0, model_id="oracle:all-MiniLM-L6-v2",
        layout=TileLayout(160, 120, (TileScale("coarse", 1, 1, 1.0), TileScale("fine", 1, 1, 1.0))),
        embeddings=np.ones((2, 384)), encoder_id="x", encode_ms=1.0)))
    tiles_nan[-400:-398] = b"\x00\x7e"  # a float16 NaN inside the embeddings
    out = []
    for key in (keys.frame("junk"), keys.tiles("junk"), keys.correction("junk")):
        out += [(key, payload[: len(payload) // 2]), (key, b"\xc1\xc1\xc1"), (key, b""),
                (key, wrong_version), (key, wrong_shape), (key, nan_pose), (key, bad_id),
                (key, b"\x92" * 10_000)]
    out += [(keys.frame("junk"), nan_depth), (keys.tiles("junk"), bytes(tiles_nan)),
            (keys.frame("other"), payload)]  # a rover id that differs from its key
    return out


def test_garbage_on_every_key_is_counted_and_harmless(stack, two_rovers):
    before = stack.client.stats()
    counted_before = _dropped(stack.client)
    for key, payload in _garbage(stack.client.keys):
        stack.session.put(key, payload)
    time.sleep(2.0)
    after = stack.client.stats()
    assert after.cells == before.cells  # the map is intact
    assert {r.rover_id: r.frames_fused for r in after.rovers} == {
        r.rover_id: r.frames_fused for r in before.rovers}
    for name, proc in stack.processes.items():
        if not name.startswith("bridge"):
            assert proc.poll() is None, f"{name} died"
    assert all(stack.client.alive().values())
    deadline = time.monotonic() + 20.0  # a loaded machine counts the last ones late
    while _dropped(stack.client) - counted_before < 20 and time.monotonic() < deadline:
        time.sleep(0.5)
    assert _dropped(stack.client) - counted_before >= 20


def _dropped(client: MapClient) -> int:
    return sum(v for h in client.health() for k, v in h.counters.items() if k.startswith("drop."))


@pytest.fixture(scope="module")
def camera_stack():
    """A stack for real camera frames: a random-weight CLIP (the local-weights route needs no
    download) on a coarse tiling so that CPU encoding stays quick."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stack = Stack(endpoint)
    stack.spawn("router", ["router", "--listen", endpoint])
    stack.spawn("mapper", ["mapper", "--connect", endpoint])
    stack.spawn("encoder", ["encoder", "--connect", endpoint, "--encoder", "open_clip",
                            "--embedder-option", "model=ViT-S-32",
                            "--embedder-option", "pretrained=null",
                            "--embedder-option", "device=cpu", "--tile-grids", "2x1,4x2"])
    session = open_session(ZenohFlags(connect=(endpoint,)))
    stack.session = session
    stack.client = MapClient(session, timeout_s=15.0)
    stack.client.wait_until_alive(120.0)
    yield stack
    session.close()
    stack.stop()


def test_tum_source_over_real_frames(camera_stack):
    proc = _bridge(camera_stack, "tum", f"tum:{TUM_DIR}")
    assert proc.wait(60) == 0
    fused = _wait_fused(camera_stack.client, "tum", 4, timeout_s=60)
    # A string, which pytest prints whole (a dict's repr is cut short): which part was lost?
    assert fused == 4, json.dumps({h.service: h.counters for h in camera_stack.client.health()})
    # Nothing places this rover (no configuration, no correction): its evidence is kept, it is
    # listed as not placed, and it answers no query ...
    stats = camera_stack.client.stats()
    (rover,) = [r for r in stats.rovers if r.rover_id == "tum"]
    assert not rover.placed and stats.extent_m is None and stats.cells["stm"] > 0
    probe = np.ones(stats.dim, np.float32)
    assert camera_stack.client.score(probe, memory="stm").cells_scored == 0
    # ... until a correction places it, at once and with all of its evidence.
    camera_stack.session.put(camera_stack.client.keys.correction("tum"), wire.encode(
        wire.MapCorrection(rover_id="tum", stamp_s=1.0, map_T_odom=np.eye(4).reshape(-1))))
    deadline = time.monotonic() + 10.0
    while not stats.rovers or not next(r for r in stats.rovers if r.rover_id == "tum").placed:
        assert time.monotonic() < deadline, "the correction did not place the rover"
        time.sleep(0.1)
        stats = camera_stack.client.stats()
    assert camera_stack.client.score(probe, memory="stm").cells_scored > 0
    # fr1/xyz looks at a desk about 1 m in front of a camera 1.6 m up, near (1.3, 0.6) m
    x0, y0, x1, y1 = stats.extent_m
    assert 0.0 < x1 - x0 < 5.0 and 0.0 < y1 - y0 < 5.0
    assert x0 < 1.5 < x1 + 1.0


def test_rosbag_source_written_with_rosbags(camera_stack, tmp_path):
    spec = write_bag(tmp_path / "bag", BagSpec(frames=4))
    proc = _bridge(camera_stack, "bag", f"rosbag:{tmp_path / 'bag'}")
    assert proc.wait(60) == 0
    assert _wait_fused(camera_stack.client, "bag", spec.frames, timeout_s=60) == spec.frames


def test_stop_reports_a_service_that_ended_badly(caplog: pytest.LogCaptureFixture) -> None:
    # `crossmaps up` once hid a query service that aborted at exit: its status is now said.
    stack = Stack("tcp/127.0.0.1:1")
    stack.processes["crashed"] = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    stack.processes["clean"] = subprocess.Popen([sys.executable, "-c", "pass"])
    for proc in stack.processes.values():  # both ended before the stop, as a bridge does
        proc.wait(30)
    with caplog.at_level(logging.WARNING, logger="crossmaps.tools.stack"):
        stack.stop()
    assert [r.getMessage() for r in caplog.records] == ["crashed stopped with exit status 3"]
