"""`crossmaps ros2-out`: a view published as rmw_zenoh topics, decoded here with rosbags as a
ROS 2 subscriber would, checked against the HTTP answer. The pipeline's router stands in for
the rover's rmw_zenohd."""

from __future__ import annotations

import queue
import time

import httpx
import numpy as np
import pytest
import zenoh.ext as zext

from crossmaps.services.bridge.ros2 import keys as ros_keys
from crossmaps.shared import wire
from crossmaps.shared.transport import ZenohFlags, open_session
from crossmaps.tools.ros2_out import Ros2Out, occupancy_values, topic_name
from tests.test_query_service import LiveServer, _settings

pytestmark = pytest.mark.integration
RELEASE = "jazzy"


def test_occupancy_values_scale_to_0_100() -> None:
    grid = np.array([[np.nan, 0.0], [0.5, 1.0]])
    assert occupancy_values(grid).tolist() == [-1, 0, 50, 100]
    assert occupancy_values(grid * 4 - 2).tolist() == [-1, 0, 50, 100]  # its own range
    assert occupancy_values(np.array([[0.333, 0.0]]), 0.0, 1.0).tolist() == [33, 0]
    assert occupancy_values(np.full((1, 2), 0.7)).tolist() == [50, 50]  # flat
    assert occupancy_values(np.full((2, 2), np.nan)).tolist() == [-1] * 4
    assert topic_name("a chair!") == "a_chair" and topic_name("3 cups") == "v3_cups"


def _key(topic: str, msgtype: str) -> str:
    return ros_keys.rmw_zenoh_key(0, topic, msgtype, ros_keys.type_hash(RELEASE, msgtype))


def test_a_view_on_ros2_topics_matches_the_http_answer(two_rover_map) -> None:
    endpoint = two_rover_map.endpoint
    store = ros_keys.typestore_for(RELEASE)
    received: queue.Queue[tuple[str, bytes]] = queue.Queue()
    spec = wire.ViewSpec(texts=("a chair",), memory="fused", top_k=3, region_m=None,
                         intent="inspect", min_interval_s=0.5, lease_s=60.0)
    with LiveServer(_settings(endpoint)) as live, \
            open_session(ZenohFlags(connect=(endpoint,))) as session:
        assert live.service.wait_open(20)
        deadline = time.monotonic() + 60
        while not all(live.service.readiness().values()):
            assert time.monotonic() < deadline
            time.sleep(0.2)
        live.service.embed("a chair")
        listener = session.declare_subscriber(
            "0/crossmaps/a_chair/**", lambda s: received.put((str(s.key_expr),
                                                              s.payload.to_bytes())))
        try:
            with Ros2Out(session, [endpoint], spec, "a chair", RELEASE) as out:
                deadline = time.monotonic() + 30
                while out.published < 1:
                    assert time.monotonic() < deadline, "nothing was published"
                    time.sleep(0.1)
                got: dict[str, bytes] = {}
                while len(got) < 4:
                    key, payload = received.get(timeout=10)
                    got[key] = payload
                # Late subscribers of the grids get them: transient local.
                late: queue.Queue[bytes] = queue.Queue()
                heat_key = _key("/crossmaps/a_chair/heatmap", "nav_msgs/msg/OccupancyGrid")
                late_sub = zext.declare_advanced_subscriber(
                    session, heat_key, lambda s: late.put(s.payload.to_bytes()),
                    history=zext.HistoryConfig(detect_late_publishers=True))
                late_heat = late.get(timeout=10)
                late_sub.undeclare()
                tokens = [ros_keys.parse_liveliness_key(str(r.ok.key_expr))
                          for r in session.liveliness().get("@ros2_lv/0/**", timeout=5)
                          if r.ok is not None]
        finally:
            listener.undeclare()
        with httpx.Client(base_url=live.url, timeout=30) as http:
            api = http.post("/api/v1/query", json={"text": "a chair", "memory": "fused",
                                                   "top_k": 3}).json()
            landmarks = http.get("/api/v1/landmarks").json()
    # Every topic on its rmw_zenoh key, the release's type hash in it.
    topics = {"heatmap": "nav_msgs/msg/OccupancyGrid",
              "confidence": "nav_msgs/msg/OccupancyGrid",
              "targets": "geometry_msgs/msg/PoseArray", "goal": "geometry_msgs/msg/PoseStamped"}
    for name, msgtype in topics.items():
        assert _key(f"/crossmaps/a_chair/{name}", msgtype) in got, sorted(got)
        assert store.hash_rihs01(msgtype) in _key(f"/crossmaps/a_chair/{name}", msgtype)
    decoded = {name: store.deserialize_cdr(got[_key(f"/crossmaps/a_chair/{name}", msgtype)],
                                           msgtype) for name, msgtype in topics.items()}
    assert {m.header.frame_id for m in decoded.values()} == {"map"}
    targets = [(p.position.x, p.position.y) for p in decoded["targets"].poses]
    assert api["targets"] and targets == [(t["x_m"], t["y_m"]) for t in api["targets"]]
    assert (decoded["goal"].pose.position.x, decoded["goal"].pose.position.y) == targets[0]
    heat = decoded["heatmap"]
    values = np.array([[np.nan if v is None else v for v in row]
                       for row in api["heatmap"]["values"]])
    assert (heat.info.width, heat.info.height) == (api["heatmap"]["width"],
                                                   api["heatmap"]["height"])
    assert (heat.info.origin.position.x, heat.info.origin.position.y) == \
        tuple(api["heatmap"]["origin_m"])
    assert heat.info.resolution == pytest.approx(api["heatmap"]["resolution_m"])
    # The API rounds to 6 decimals: a level may differ by one where it rounds across .5.
    assert np.abs(heat.data.astype(int) - occupancy_values(values).astype(int)).max() <= 1
    assert np.array_equal(heat.data == -1, np.isnan(values).reshape(-1))
    confidence = decoded["confidence"]
    assert confidence.info.width == landmarks["confidence"]["width"]
    assert confidence.data.max() <= 100 and (confidence.data >= 0).sum() == landmarks["cells"]
    assert store.deserialize_cdr(late_heat, "nav_msgs/msg/OccupancyGrid").info.width == \
        heat.info.width
    # Liveliness tokens as rmw_zenoh's: one publisher token per topic, grids transient local.
    ours = {t.topic: t for t in tokens if t is not None and t.kind == "MP"
            and t.topic.startswith("/crossmaps/a_chair/")}
    assert sorted(ours) == sorted(f"/crossmaps/a_chair/{n}" for n in topics)
    assert ours["/crossmaps/a_chair/heatmap"].qos == ros_keys.TRANSIENT_LOCAL_QOS
    assert ours["/crossmaps/a_chair/heatmap"].node == "crossmaps"
