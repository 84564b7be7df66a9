"""The mapper survives SIGKILL: killed at random moments during a stream and restarted, it
restores its map from the SQLite file, losing at most the last commit interval of fusion."""

from __future__ import annotations

import os
import random
import signal
import time

import numpy as np
import pytest

from crossmaps.shared.client import MapClient, ServiceError
from crossmaps.shared.transport import ZenohFlags, open_session
from crossmaps.tools.procs import free_port
from crossmaps.tools.stack import Stack

pytestmark = pytest.mark.integration
LOSS_BUDGET_S = 2.0


def _rover_stamp(client: MapClient) -> dict[str, float]:
    return {r.rover_id: r.last_stamp_s or 0.0 for r in client.stats().rovers}


def _wait_mapper(client: MapClient, timeout_s: float = 60.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            return client.stats()
        except ServiceError:
            time.sleep(0.2)
    raise AssertionError("mapper did not come back")


def _mapper_counters(client: MapClient, timeout_s: float = 60.0) -> dict:
    """The mapper's counters, asked again until it answers (a restored mapper replaying its
    inbox on a loaded machine can let one 2 s health query pass)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        replies = client.health("mapper")
        if replies:
            return replies[0].counters
        time.sleep(0.2)
    raise AssertionError("the mapper answered no health query")


def test_sigkill_at_random_moments_loses_at_most_the_budget(tmp_path):
    store = tmp_path / "map.sqlite"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stack = Stack(endpoint)
    mapper_argv = ["mapper", "--connect", endpoint, "--store", str(store)]
    rng = random.Random(7)
    try:
        stack.spawn("router", ["router", "--listen", endpoint])
        stack.spawn("mapper", mapper_argv)
        stack.spawn("encoder", ["encoder", "--connect", endpoint, "--encoder", "oracle"])
        with open_session(ZenohFlags(connect=(endpoint,))) as session:
            client = MapClient(session, timeout_s=5.0)
            client.wait_until_alive(120.0)
            # sensor time runs at wall speed, so lost sensor time is lost wall time
            bridge = stack.spawn("bridge", ["bridge", "--connect", endpoint, "--source",
                                            "sim:small-clean", "--rover-id", "r0",
                                            "--speed", "1.0"])
            # The first kill comes after the first commit: a mapper killed before it has
            # fused and committed anything restores nothing (on a loaded machine the encoder
            # and the mapper may take seconds over the first frames).
            deadline = time.monotonic() + 60.0
            while _rover_stamp(client).get("r0", 0.0) <= 0.0:
                assert time.monotonic() < deadline, "no frame of r0 fused"
                time.sleep(0.2)
            time.sleep(1.0)  # one commit interval (0.5 s) and a commit
            losses = []
            for _ in range(3):
                time.sleep(rng.uniform(1.5, 3.0))
                before = _rover_stamp(client).get("r0", 0.0)
                os.kill(stack.processes["mapper"].pid, signal.SIGKILL)
                stack.processes["mapper"].wait()
                stack.spawn("mapper", mapper_argv)
                _wait_mapper(client)
                counters = _mapper_counters(client)
                losses.append(before - counters["restored_stamp_ms.r0"] / 1e3)
            assert bridge.wait(60) == 0
            time.sleep(1.5)  # the last frames fused and committed
            final = client.stats()
            probe = client.embed_text(["a chair"])[1][0]
            answer = client.score(probe, memory="fused", top_k=5)
            track = client.poses(max_points=100).rovers[0].points_array()
            os.kill(stack.processes["mapper"].pid, signal.SIGKILL)
            stack.processes["mapper"].wait()
            stack.spawn("mapper", mapper_argv)
            restored = _wait_mapper(client)
            # A kill after the stream: the restored map is the map that was killed, exactly.
            assert restored.cells == final.cells
            assert restored.rovers == final.rovers
            assert client.score(probe, memory="fused", top_k=5).targets == answer.targets
            # The rover's track comes back too, up to its last kept point (the newest pose,
            # within a step or a turn of it, is not kept in the file).
            back = client.poses(max_points=100).rovers[0].points_array()
            assert len(back) > 10
            assert np.array_equal(back, track) or np.array_equal(back, track[:-1])
    finally:
        stack.stop()
    assert all(loss <= LOSS_BUDGET_S for loss in losses), losses
