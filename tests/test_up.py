"""`crossmaps up` as a new user runs it: a service that cannot start ends the stack at once, with
its reason."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration
TUM_DIR = Path(__file__).parents[1] / "crossmaps" / "bench" / "data" / "tum-fr1-xyz-30"


def test_up_reports_a_service_that_fails_to_start(tmp_path: Path) -> None:
    # Before, `up` waited its whole start-up timeout (120 s) and then said only that the
    # encoder had not come up; the subprocess timeout here is shorter than that.
    done = subprocess.run(
        [sys.executable, "-m", "crossmaps.cli", "up", "--source", f"tum:{TUM_DIR}",
         "--encoder", "open_clip", "--embedder-option", "model=ViT-S-32",
         "--embedder-option", "pretrained=no-such-tag", "--http", "", "--exit-when-done"],
        capture_output=True, text=True, timeout=90, cwd=tmp_path)
    assert done.returncode == 1, done.stderr[-3000:]
    report = done.stderr[done.stderr.index("encoder exited with status 2; its last lines:"):]
    assert "pretrained='no-such-tag' is neither a tag of ViT-S-32" in report
    assert "stopping the stack" in report
    assert "did not come up" not in done.stderr
    assert "did not stop; killing it" not in done.stderr


def test_up_starts_ros2_out_beside_the_stack(tmp_path: Path) -> None:
    """`up --ros2-out TEXT`: a ROS 2 subscriber on the stack's router gets the view's targets
    (rmw_zenoh key, CDR), and ros2-out stops with the stack."""
    from crossmaps.services.bridge.ros2 import keys as ros_keys
    from crossmaps.shared.transport import ZenohFlags, open_session
    from crossmaps.tools.procs import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    msgtype = "geometry_msgs/msg/PoseArray"
    key = ros_keys.rmw_zenoh_key(0, "/crossmaps/a_chair/targets", msgtype,
                                 ros_keys.type_hash("jazzy", msgtype))
    got: list[bytes] = []
    up = subprocess.Popen(
        [sys.executable, "-m", "crossmaps.cli", "--log-level", "warning", "up", "--scenario",
         "small-clean", "--rovers", "1", "--speed", "max", "--router", endpoint,
         "--http", f"127.0.0.1:{free_port()}", "--exit-when-done", "--ros2-out", "a chair"],
        stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        with open_session(ZenohFlags(connect=(endpoint,))) as session:
            subscriber = session.declare_subscriber(key, lambda s: got.append(
                s.payload.to_bytes()))
            _, stderr = up.communicate(timeout=240)
            subscriber.undeclare()
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
    assert up.returncode == 0, stderr[-3000:]
    assert got, stderr[-3000:]
    poses = ros_keys.typestore_for("jazzy").deserialize_cdr(got[-1], msgtype)
    assert poses.header.frame_id == "map" and 1 <= len(poses.poses) <= 5
    assert "ros2-out did not stop" not in stderr


def test_up_splits_the_map_across_shards(tmp_path: Path) -> None:
    """`up --shards 2`: two mapper shards, each with a store of its own, between them every
    cell of the map; the scenario's questions answered through the query service."""
    from crossmaps.tools.procs import free_port

    done = subprocess.run(
        [sys.executable, "-m", "crossmaps.cli", "--log-level", "warning", "up", "--scenario",
         "small-clean", "--rovers", "1", "--speed", "max", "--shards", "2", "--store",
         str(tmp_path / "map.sqlite"), "--http", f"127.0.0.1:{free_port()}",
         "--exit-when-done"], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    shards = next(line for line in done.stdout.splitlines() if line.startswith("shards: "))
    counts = [int(part.split()[1]) for part in shards[len("shards: "):].split(", ")]
    assert len(counts) == 2 and all(c > 0 for c in counts), shards
    assert "0 unaccounted" in done.stdout
    assert "'a cabinet'" in done.stdout and "nothing scored" not in done.stdout
    assert (tmp_path / "map.shard0.sqlite").exists() and (tmp_path / "map.shard1.sqlite").exists()
    refused = subprocess.run(
        [sys.executable, "-m", "crossmaps.cli", "up", "--shards", "2", "--http", ""],
        capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert refused.returncode == 2 and "needs the query service" in refused.stderr
