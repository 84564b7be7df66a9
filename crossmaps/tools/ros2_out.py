"""`crossmaps ros2-out`: a view of the map as ROS 2 topics over rmw_zenoh, for RViz and Nav2.

It makes a view (over the query service's `crossmaps/views` queryable), follows its answers
(`crossmaps/view/<id>/answer`) and, on each, publishes as one ROS 2 node (`/crossmaps`) would
under rmw_zenoh: rmw_zenoh's data keys, CDR through rosbags, attachments and liveliness tokens
(`crossmaps.tools.ros2_emulator`, the same code that plays ROS 2 rovers to the bridge), so that
`ros2 topic list`, RViz and Nav2 on an rmw_zenoh system see them (and a DDS system through
zenoh-bridge-ros2dds). Per view, under `/crossmaps/<name>/`:

- `confidence`: nav_msgs/OccupancyGrid, the composed confidence x 100 of the view's memory
  (``fused``: both memories composed, as the explorer's view has it; transient local);

and per text of the view, under `/crossmaps/<name>/` for a view of one text, under
`/crossmaps/<name>/<text>/` for each text of a view of several (`topic_name` of the text):

- `heatmap`: nav_msgs/OccupancyGrid, the text's heatmap scaled to 0..100 from its lowest
  to its highest observed score, -1 where unobserved (transient local: a late RViz gets it);
- `targets`: geometry_msgs/PoseArray, the text's targets best first;
- `goal`: geometry_msgs/PoseStamped, its best target (what Nav2's NavigateToPose takes).

Everything is in frame `map`, stamped with the map's sensor time. The grids follow nav2's
map_server layout: row 0 is the lowest y, origin the lower-left corner of cell (0, 0).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import queue
import re
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import zenoh
import zenoh.ext as zext
from numpy.typing import NDArray

from crossmaps.shared import wire
from crossmaps.shared.transport import ZenohFlags, open_session
from crossmaps.tools.ros2_emulator import EmulatedPublisher, EmulatedRover

logger = logging.getLogger(__name__)

FRAME_ID = "map"
NODE_NAME = "crossmaps"
VIEW_TOPICS = {"confidence": "nav_msgs/msg/OccupancyGrid"}
"""One per view."""
TEXT_TOPICS = {"heatmap": "nav_msgs/msg/OccupancyGrid", "targets": "geometry_msgs/msg/PoseArray",
               "goal": "geometry_msgs/msg/PoseStamped"}
"""One set per text of the view."""
TRANSIENT_LOCAL = frozenset({"heatmap", "confidence"})
UPSTREAM_TIMEOUT_S = 10.0
START_WAIT_S = 120.0
"""How long `run` waits for the query service to make its view (`crossmaps up` starts it
beside the services, which may still be coming up)."""


class Ros2OutError(RuntimeError):
    """The view could not be made or answered."""


def topic_name(name: str) -> str:
    """A view's name as a ROS name chunk: letters, digits and '_' ("a chair" -> "a_chair")."""
    chunk = re.sub(r"[^A-Za-z0-9_]+", "_", name).strip("_").lower()
    if not chunk:
        raise Ros2OutError(f"no ROS name in {name!r}")
    return chunk if not chunk[0].isdigit() else f"v{chunk}"


def text_namespaces(name: str, texts: Sequence[str]) -> list[str]:
    """Where each text's topics go: `/crossmaps/<name>` for a view of one text, else
    `/crossmaps/<name>/<text>` (texts whose ROS names clash are refused)."""
    if len(texts) == 1:
        return [f"/crossmaps/{name}"]
    chunks = [topic_name(text) for text in texts]
    if len(set(chunks)) != len(chunks):
        raise Ros2OutError(f"texts {list(texts)} give clashing ROS names {chunks}")
    return [f"/crossmaps/{name}/{chunk}" for chunk in chunks]


def occupancy_values(grid: NDArray[np.floating], lo: float | None = None,
                     hi: float | None = None) -> NDArray[np.int8]:
    """A float grid (NaN: unobserved) as OccupancyGrid data: 0..100 linearly from `lo` to `hi`
    (default the grid's lowest and highest value), rounded; -1 where NaN. A flat grid is 50."""
    values = np.asarray(grid, np.float64)
    observed = ~np.isnan(values)
    if not observed.any():
        return np.full(values.size, -1, np.int8)
    lo = float(values[observed].min()) if lo is None else lo
    hi = float(values[observed].max()) if hi is None else hi
    span = hi - lo
    scaled = np.where(observed, (values - lo) / span * 100.0 if span > 0 else 50.0, -1.0)
    out = np.where(observed, np.clip(np.rint(scaled), 0, 100), -1)
    return out.astype(np.int8).reshape(-1)


def _time(types: Any, stamp_s: float) -> Any:
    sec, nanosec = divmod(round(stamp_s * 1e9), 10**9)
    return types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def _pose(types: Any, x: float, y: float) -> Any:
    return types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
        orientation=types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))


def occupancy_grid(types: Any, heat: wire.Heatmap, stamp_s: float,
                   data: NDArray[np.int8]) -> Any:
    header = types["std_msgs/msg/Header"](stamp=_time(types, stamp_s), frame_id=FRAME_ID)
    info = types["nav_msgs/msg/MapMetaData"](
        map_load_time=_time(types, stamp_s), resolution=heat.resolution_m, width=heat.width,
        height=heat.height, origin=_pose(types, heat.origin_m[0], heat.origin_m[1]))
    return types["nav_msgs/msg/OccupancyGrid"](header=header, info=info, data=data)


class Ros2Out:
    """One view published as ROS 2 topics; a context manager. `session` is on CrossMaps'
    Zenoh network; `ros_connect` names the ROS side's router (an rmw_zenohd)."""

    def __init__(self, session: zenoh.Session, ros_connect: Sequence[str],
                 spec: wire.ViewSpec, name: str, release: str = "jazzy",
                 domain_id: int = 0, keys: wire.Keys | None = None) -> None:
        if not spec.texts:
            raise Ros2OutError("ros2-out needs a view with a text")
        self.session, self.spec, self.keys = session, spec, keys or wire.Keys()
        self.name = topic_name(name)
        self.namespaces = text_namespaces(self.name, spec.texts)
        """Per text of the view, where its topics go."""
        self.rover = EmulatedRover(ros_connect, release=release, domain_id=domain_id,
                                   node_name=NODE_NAME)
        self.types = self.rover.typestore.types
        self.publishers: dict[str, EmulatedPublisher] = {
            kind: self._advertise(f"/crossmaps/{self.name}", kind, msgtype)
            for kind, msgtype in VIEW_TOPICS.items()}
        self.text_publishers: list[dict[str, EmulatedPublisher]] = [
            {kind: self._advertise(namespace, kind, msgtype)
             for kind, msgtype in TEXT_TOPICS.items()} for namespace in self.namespaces]
        self.published = 0
        self.view_id: str | None = None
        self._answers: queue.Queue[wire.ViewAnswer | None] = queue.Queue(maxsize=1)
        self._offering = threading.Lock()
        self._worker = threading.Thread(target=self._run, name="ros2-out", daemon=True)
        self._subscriber: zext.AdvancedSubscriber | None = None

    def __enter__(self) -> Ros2Out:
        reply = self._ask(self.keys.views(), wire.ViewRequest(op="create", spec=self.spec),
                          wire.ViewReply)
        self.view_id = reply.views[0].view_id
        self._worker.start()
        self._subscriber = zext.declare_advanced_subscriber(
            self.session, self.keys.view_answer(self.view_id), self._on_answer,
            history=zext.HistoryConfig(detect_late_publishers=True, max_samples=1))
        logger.info("view %s on %s", self.view_id, ", ".join(
            [f"/crossmaps/{self.name}/{{{','.join(VIEW_TOPICS)}}}"]
            + [f"{namespace}/{{{','.join(TEXT_TOPICS)}}}" for namespace in self.namespaces]))
        return self

    def _advertise(self, namespace: str, kind: str, msgtype: str) -> EmulatedPublisher:
        return self.rover.advertise(f"{namespace}/{kind}", msgtype,
                                    transient_local=kind in TRANSIENT_LOCAL)

    def __exit__(self, *exc: object) -> None:
        if self._subscriber is not None:
            self._subscriber.undeclare()
        self._offer(None)
        self._worker.join(10)
        if self.view_id is not None:
            try:
                self._ask(self.keys.views(), wire.ViewRequest(op="delete", view_id=self.view_id),
                          wire.ViewReply)
            except Ros2OutError as error:
                logger.warning("the view was not deleted: %s", error)
        self.rover.close()

    def _ask(self, key: str, request: wire.Message, kind: type[wire.M]) -> wire.M:
        errors = []
        for reply in self.session.get(key, payload=wire.encode(request),
                                      timeout=UPSTREAM_TIMEOUT_S):
            if reply.ok is not None:
                return wire.decode(reply.ok.payload.to_bytes(), kind)
            errors.append(reply.err.payload.to_string()[:300])
        raise Ros2OutError(f"{key}: {'; '.join(errors) or 'no answer'}")

    def _offer(self, answer: wire.ViewAnswer | None) -> None:
        """The newest answer replaces one still waiting (an answer is a state)."""
        with self._offering, contextlib.suppress(queue.Empty):
            self._answers.get_nowait()
        with self._offering:
            self._answers.put_nowait(answer)

    def _on_answer(self, sample: zenoh.Sample) -> None:
        try:
            self._offer(wire.decode(sample.payload.to_bytes(), wire.ViewAnswer))
        except wire.WireError as exc:
            logger.warning("refused a view answer: %s", exc)

    def _run(self) -> None:
        """Publish each answer; renew the view's lease while none comes."""
        renew_s = self.spec.lease_s / 3
        while True:
            try:
                answer = self._answers.get(timeout=renew_s)
            except queue.Empty:
                try:
                    self._ask(self.keys.views(), wire.ViewRequest(op="get",
                                                                  view_id=self.view_id),
                              wire.ViewReply)
                except Ros2OutError as exc:
                    logger.warning("the view's lease was not renewed: %s", exc)
                continue
            if answer is None:
                return
            try:
                self.publish(answer)
            except (Ros2OutError, wire.WireError) as exc:
                logger.warning("answer %d not published: %s", answer.seq, exc)

    def publish(self, answer: wire.ViewAnswer) -> None:
        """One answer's messages: per text its targets and goal from the answer itself, then
        per text its heatmap from the query service, then the view memory's confidence from
        the mapper."""
        types, stamp = self.types, answer.stamp_s or 0.0
        header = types["std_msgs/msg/Header"](stamp=_time(types, stamp), frame_id=FRAME_ID)
        spec = self.spec
        by_text = {a.text: a.targets for a in answer.answers}
        for text, publishers in zip(spec.texts, self.text_publishers, strict=True):
            targets = by_text.get(text, ())
            publishers["targets"].publish(types["geometry_msgs/msg/PoseArray"](
                header=header, poses=[_pose(types, t.x_m, t.y_m) for t in targets]))
            if targets:
                publishers["goal"].publish(types["geometry_msgs/msg/PoseStamped"](
                    header=header, pose=_pose(types, targets[0].x_m, targets[0].y_m)))
        # The grids after every target: a map too large for one grid still has its goals out.
        for text, publishers in zip(spec.texts, self.text_publishers, strict=True):
            reply = self._ask(self.keys.query(), wire.TextQueryRequest(
                text=text, memory=spec.memory, top_k=spec.top_k, region_m=spec.region_m,
                include_heatmap=True), wire.ScoreReply)
            if reply.heatmap is not None:
                publishers["heatmap"].publish(occupancy_grid(
                    types, reply.heatmap, stamp, occupancy_values(reply.heatmap.array())))
        grid = self._ask(self.keys.map_confidence(), wire.ConfidenceRequest(memory=spec.memory),
                         wire.ConfidenceGrid)
        if grid.confidence is not None:
            self.publishers["confidence"].publish(occupancy_grid(
                types, grid.confidence, stamp,
                occupancy_values(grid.confidence.array(), 0.0, 1.0)))
        self.published += 1


def run(args: argparse.Namespace, flags: ZenohFlags, stop: threading.Event,
        start_wait_s: float = START_WAIT_S) -> int:
    """`crossmaps ros2-out` until `stop` is set. The view is made as soon as the query
    service answers (within `start_wait_s`: a stack may still be starting)."""
    spec = wire.ViewSpec(texts=tuple(args.text), memory=args.memory, top_k=args.top_k,
                         region_m=None, intent="inspect", min_interval_s=args.min_interval_s,
                         lease_s=600.0)
    with open_session(flags, stop) as session:
        deadline = time.monotonic() + start_wait_s
        while not stop.is_set():
            out = Ros2Out(session, args.ros_connect or list(flags.connect), spec,
                          args.name or args.text[0], args.release, args.domain_id)
            try:
                out.__enter__()
            except Ros2OutError as exc:
                out.rover.close()
                if time.monotonic() >= deadline:
                    raise
                logger.info("waiting for the query service: %s", exc)
                stop.wait(1.0)
                continue
            try:
                stop.wait()
            finally:
                out.__exit__(None, None, None)
    return 0
