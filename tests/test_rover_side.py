"""The rover side stays light: the bridge's whole import chain, CLI included, loads no torch."""

import subprocess
import sys

PROBE = """
import sys
from crossmaps.cli import build_parser
build_parser().parse_args(["bridge", "--source", "sim:small-clean"])
import crossmaps.services.bridge.node
from crossmaps.services.bridge.sources import open_source
for uri in ("sim:small-clean", "tum:tests/data/tum-fr1-xyz-4"):
    with open_source(uri) as source:
        next(iter(source))
import crossmaps.services.bridge.sources.ros2, crossmaps.services.bridge.sources.rosbag
heavy = sorted(m for m in ("torch", "open_clip", "fastapi", "sentence_transformers")
               if m in sys.modules)
print(",".join(heavy) or "light")
"""


def test_bridge_imports_no_torch():
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                         timeout=120, check=True)
    assert out.stdout.strip() == "light", out.stdout + out.stderr


def test_bridge_offers_no_shared_memory_unless_asked():
    """Receivers keep every SHM segment they ever mapped (eclipse-zenoh/zenoh#2787): a bridge,
    which reboots with its rover, must not hand the mapper a new segment each time."""
    from crossmaps.cli import build_parser
    from crossmaps.shared.transport import flags_from_args

    parser = build_parser()

    def shm(*argv: str) -> bool:
        return flags_from_args(parser.parse_args(list(argv))).shared_memory

    assert not shm("bridge", "--source", "sim:small-clean")
    assert shm("bridge", "--source", "sim:small-clean", "--shm")
    assert shm("mapper")
    assert not shm("mapper", "--no-shm")


def test_corrections_sent_during_an_outage_arrive_after_it_and_never_wait(tmp_path):
    """The bridge's corrections go through a sender thread: `send` returns at once whatever the
    link does, and what is sent while the router is down (map <- odom and trajectories) reaches
    the mapper's advanced subscribers once it is back, each once, in order."""
    import threading
    import time

    import numpy as np

    from crossmaps.services.bridge.node import CorrectionSender
    from crossmaps.services.mapper.node import (
        TRAJECTORY_HISTORY,
        declare_correction_subscriber,
    )
    from crossmaps.shared import wire
    from crossmaps.shared.transport import ZenohFlags, open_session
    from crossmaps.tools.procs import free_port, services, wait_port

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    keys = wire.Keys()
    got: list[tuple[str, float]] = []
    lock = threading.Lock()

    def on(kind):
        def receive(sample):
            message = wire.decode(sample.payload.to_bytes(), kind)
            with lock:
                got.append((kind.TYPE, message.stamp_s))
        return receive

    with services(tmp_path) as procs:
        procs.spawn("router", "router", "--listen", endpoint)
        wait_port(port)
        with open_session(ZenohFlags(connect=(endpoint,))) as mapper, \
                open_session(ZenohFlags(connect=(endpoint,))) as rover:
            misses: list[int] = []
            held = [*declare_correction_subscriber(mapper, keys, on(wire.MapCorrection),
                                                   lambda miss: misses.append(miss.nb)),
                    *declare_correction_subscriber(mapper, keys, on(wire.TrajectoryCorrection),
                                                   lambda miss: misses.append(miss.nb),
                                                   key_expr=keys.trajectory(wire.ANY),
                                                   history=TRAJECTORY_HISTORY)]
            sender = CorrectionSender(rover, keys, "r1")
            time.sleep(1.0)  # the subscribers are known to the publishers
            sender.send(wire.MapCorrection(rover_id="r1", stamp_s=1.0,
                                           map_T_odom=np.eye(4).reshape(-1)))
            procs.kill("router")
            started = time.perf_counter()
            for stamp in (2.0, 3.0):
                sender.send(wire.MapCorrection(rover_id="r1", stamp_s=stamp,
                                               map_T_odom=np.eye(4).reshape(-1),
                                               applies_from_s=stamp))
            sender.send(wire.TrajectoryCorrection.build(
                rover_id="r1", stamp_s=4.0, stamps_s=[3.0, 4.0],
                map_T_odom=[np.eye(4), np.eye(4)]))
            assert time.perf_counter() - started < 0.05, "send must never wait for the link"
            time.sleep(0.5)
            procs.spawn("router", "router", "--listen", endpoint)
            wait_port(port)
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline:
                with lock:
                    if len(got) >= 4:
                        break
                time.sleep(0.1)
            sender.close(drain_s=5.0)
            for entity in held:
                entity.undeclare()
    assert misses == []
    assert sorted(got, key=lambda item: item[1]) == [
        ("map_correction", 1.0), ("map_correction", 2.0), ("map_correction", 3.0),
        ("trajectory_correction", 4.0)], got
    assert sender.dropped == 0 and sender.sent == 4 and sender.trajectories_sent == 1
