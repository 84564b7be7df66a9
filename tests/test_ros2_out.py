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
from crossmaps.tools.ros2_out import (
    Ros2Out,
    Ros2OutError,
    occupancy_values,
    text_namespaces,
    topic_name,
)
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


def test_text_namespaces() -> None:
    assert text_namespaces("a_chair", ["a chair"]) == ["/crossmaps/a_chair"]
    assert text_namespaces("both", ["a chair", "a table"]) == [
        "/crossmaps/both/a_chair", "/crossmaps/both/a_table"]
    with pytest.raises(Ros2OutError, match="clashing"):
        text_namespaces("both", ["a chair", "a chair!"])


TEXT_TOPICS = {"heatmap": "nav_msgs/msg/OccupancyGrid",
               "targets": "geometry_msgs/msg/PoseArray", "goal": "geometry_msgs/msg/PoseStamped"}
CONFIDENCE = "nav_msgs/msg/OccupancyGrid"


def test_a_view_on_ros2_topics_matches_the_http_answer(two_rover_map) -> None:
    """A view of two texts about the fused memory: per text its heatmap, targets and goal
    (compared with the HTTP answer), and one confidence grid of the fused memory (compared
    with the mapper's; its LTM grid is the landmarks' confidence)."""
    endpoint = two_rover_map.endpoint
    store = ros_keys.typestore_for(RELEASE)
    received: queue.Queue[tuple[str, bytes]] = queue.Queue()
    texts = ("a chair", "a table")
    spec = wire.ViewSpec(texts=texts, memory="fused", top_k=3, region_m=None,
                         intent="inspect", min_interval_s=0.5, lease_s=60.0)
    want = {_key("/crossmaps/view/confidence", CONFIDENCE)} | {
        _key(f"/crossmaps/view/{topic_name(text)}/{kind}", msgtype)
        for text in texts for kind, msgtype in TEXT_TOPICS.items()}
    with LiveServer(_settings(endpoint)) as live, \
            open_session(ZenohFlags(connect=(endpoint,))) as session:
        assert live.service.wait_open(20)
        deadline = time.monotonic() + 60
        while not all(live.service.readiness().values()):
            assert time.monotonic() < deadline
            time.sleep(0.2)
        for text in texts:
            live.service.embed(text)
        listener = session.declare_subscriber(
            "0/crossmaps/view/**", lambda s: received.put((str(s.key_expr),
                                                           s.payload.to_bytes())))
        try:
            with Ros2Out(session, [endpoint], spec, "view", RELEASE) as out:
                deadline = time.monotonic() + 30
                while out.published < 1:
                    assert time.monotonic() < deadline, "nothing was published"
                    time.sleep(0.1)
                got: dict[str, bytes] = {}
                while not want <= set(got):
                    key, payload = received.get(timeout=10)
                    got[key] = payload
                # Late subscribers of the grids get them: transient local.
                late: queue.Queue[bytes] = queue.Queue()
                heat_key = _key("/crossmaps/view/a_chair/heatmap", "nav_msgs/msg/OccupancyGrid")
                late_sub = zext.declare_advanced_subscriber(
                    session, heat_key, lambda s: late.put(s.payload.to_bytes()),
                    history=zext.HistoryConfig(detect_late_publishers=True))
                late_heat = late.get(timeout=10)
                late_sub.undeclare()
                tokens = [ros_keys.parse_liveliness_key(str(r.ok.key_expr))
                          for r in session.liveliness().get("@ros2_lv/0/**", timeout=5)
                          if r.ok is not None]
            grids = {memory: _ask(session, wire.ConfidenceRequest(memory=memory))
                     for memory in ("fused", "ltm")}
        finally:
            listener.undeclare()
        with httpx.Client(base_url=live.url, timeout=30) as http:
            api = {text: http.post("/api/v1/query", json={"text": text, "memory": "fused",
                                                          "top_k": 3}).json()
                   for text in texts}
            landmarks = http.get("/api/v1/landmarks").json()
    # Every topic on its rmw_zenoh key, the release's type hash in it.
    for key in want:
        assert key in got, sorted(got)
    for msgtype in (*TEXT_TOPICS.values(), CONFIDENCE):
        assert store.hash_rihs01(msgtype) in _key("/x", msgtype)
    for text in texts:
        name = topic_name(text)
        decoded = {kind: store.deserialize_cdr(got[_key(f"/crossmaps/view/{name}/{kind}",
                                                        msgtype)], msgtype)
                   for kind, msgtype in TEXT_TOPICS.items()}
        assert {m.header.frame_id for m in decoded.values()} == {"map"}
        targets = [(p.position.x, p.position.y) for p in decoded["targets"].poses]
        answer = api[text]
        assert answer["targets"] and targets == [(t["x_m"], t["y_m"])
                                                 for t in answer["targets"]]
        assert (decoded["goal"].pose.position.x, decoded["goal"].pose.position.y) == \
            targets[0]
        heat = decoded["heatmap"]
        values = np.array([[np.nan if v is None else v for v in row]
                           for row in answer["heatmap"]["values"]])
        assert (heat.info.width, heat.info.height) == (answer["heatmap"]["width"],
                                                       answer["heatmap"]["height"])
        assert (heat.info.origin.position.x, heat.info.origin.position.y) == \
            tuple(answer["heatmap"]["origin_m"])
        assert heat.info.resolution == pytest.approx(answer["heatmap"]["resolution_m"])
        # The API rounds to 6 decimals: a level may differ by one where it rounds across .5.
        assert np.abs(heat.data.astype(int) - occupancy_values(values).astype(int)).max() <= 1
        assert np.array_equal(heat.data == -1, np.isnan(values).reshape(-1))
    # The confidence grid is the view's memory's: the fused one, which covers more than the
    # LTM; the mapper's LTM grid is the landmarks'.
    confidence = store.deserialize_cdr(got[_key("/crossmaps/view/confidence", CONFIDENCE)],
                                       CONFIDENCE)
    fused = grids["fused"].confidence
    assert (confidence.info.width, confidence.info.height) == (fused.width, fused.height)
    assert np.array_equal(confidence.data, occupancy_values(fused.array(), 0.0, 1.0))
    assert grids["fused"].cells > grids["ltm"].cells == landmarks["cells"]
    ltm = grids["ltm"].confidence.array()
    assert ltm.shape == (landmarks["confidence"]["height"], landmarks["confidence"]["width"])
    from_api = np.array([[np.nan if v is None else v for v in row]
                         for row in landmarks["confidence"]["values"]])
    assert np.allclose(ltm, from_api, atol=2e-6, equal_nan=True)
    assert store.deserialize_cdr(late_heat, "nav_msgs/msg/OccupancyGrid").info.width == \
        store.deserialize_cdr(got[heat_key], "nav_msgs/msg/OccupancyGrid").info.width
    # Liveliness tokens as rmw_zenoh's: one publisher token per topic, grids transient local.
    ours = {t.topic: t for t in tokens if t is not None and t.kind == "MP"
            and t.topic.startswith("/crossmaps/view/")}
    assert sorted(ours) == sorted(["/crossmaps/view/confidence"] + [
        f"/crossmaps/view/{topic_name(text)}/{kind}" for text in texts for kind in TEXT_TOPICS])
    assert ours["/crossmaps/view/a_chair/heatmap"].qos == ros_keys.TRANSIENT_LOCAL_QOS
    assert ours["/crossmaps/view/confidence"].qos == ros_keys.TRANSIENT_LOCAL_QOS
    assert ours["/crossmaps/view/a_chair/heatmap"].node == "crossmaps"


def _ask(session, request: wire.ConfidenceRequest) -> wire.ConfidenceGrid:
    for reply in session.get(wire.Keys().map_confidence(), payload=wire.encode(request),
                             timeout=10):
        assert reply.ok is not None, reply.err.payload.to_string()
        return wire.decode(reply.ok.payload.to_bytes(), wire.ConfidenceGrid)
    raise AssertionError("the mapper did not answer")
