"""`bridge --hold`: a bench starts a fleet together, once every rover's frames are rendered."""

from __future__ import annotations

import signal
import threading
import time

import pytest
import zenoh

from crossmaps.shared import wire
from crossmaps.shared.transport import ZenohFlags, open_session
from crossmaps.tools.procs import free_port, sim_bridge_argv
from crossmaps.tools.stack import Stack

pytestmark = pytest.mark.integration


def test_a_held_bridge_streams_only_after_sigusr1() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stack = Stack(endpoint)
    frames: list[int] = []
    arrived = threading.Event()

    def on_frame(sample: zenoh.Sample) -> None:
        frames.append(wire.decode(sample.payload.to_bytes(), wire.Frame).seq)
        arrived.set()

    try:
        stack.spawn("router", ["router", "--listen", endpoint])
        with open_session(ZenohFlags(connect=(endpoint,))) as session:
            session.declare_subscriber(wire.Keys().frame(wire.ANY), on_frame)
            bridge = stack.spawn("bridge", sim_bridge_argv(
                ["--connect", endpoint], "small-clean", 0, 1, "max", "--max-frames", "3",
                "--hold"))
            deadline = time.monotonic() + 60.0
            while "source ready" not in stack.last_lines("bridge"):
                assert time.monotonic() < deadline and bridge.poll() is None, \
                    stack.last_lines("bridge")
                time.sleep(0.1)
            assert not arrived.wait(2.0), "a held bridge streamed before it was told to"
            bridge.send_signal(signal.SIGUSR1)
            assert arrived.wait(30.0), stack.last_lines("bridge")
            assert frames[0] == 0
    finally:
        stack.stop()
