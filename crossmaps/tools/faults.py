"""Fault injection: router restarts under a live stream, power losses of the map file, hostile
payloads and unauthorised writers, and `bench_faults`, which runs them all and counts.

Each scenario is a plain function returning a report dataclass, so the tests assert on the same
measurements the benchmark prints:

- `run_router_restarts`: a real stack (router, mapper, oracle encoder, one simulated bridge at
  real-time speed), the router SIGKILLed and restarted on its port mid-stream. Every frame is
  accounted for: fused (its map-update event seen), counted by a service (join orphans, late
  parts, drops), or lost in an outage (sent while the router was down; Zenoh's RELIABLE is per
  hop and drops a put with no route silently). Corrections are published during and just after
  outages through the bridge's advanced publisher and must each be applied once.
- `run_start_order`: services started before their router converge once it comes up.
- `run_power_losses` (crossmaps/tools/crashvfs.py): the map store through a crash VFS.
- `run_fuzz`: every wire message type against random, mutated and lying payloads.
- `run_access_control` (deploy/secure): mutual TLS plus ACL rules, unauthorised puts counted.
"""

from __future__ import annotations

import contextlib
import logging
import random
import threading
import time
import tracemalloc
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from crossmaps.shared import wire
from crossmaps.tools.accounting import MAPPER_FRAME_LOSSES
from crossmaps.tools.procs import Services, free_port, services, wait_port

logger = logging.getLogger(__name__)

SCENARIO = "small-clean"
STARTUP_TIMEOUT_S = 120.0


class FaultScenarioError(RuntimeError):
    """A fault scenario could not run (a service did not start, a router did not come back)."""


# --------------------------------------------------------------------------------------------
# Processes


def alive_client(session: object, procs: Services) -> object:
    """A MapClient on `session` once the mapper and an encoder answer (or FaultScenarioError,
    with the services' logs)."""
    from crossmaps.shared.client import MapClient, ServiceError

    client = MapClient(session, timeout_s=2.0)
    try:
        client.wait_until_alive(STARTUP_TIMEOUT_S)
    except ServiceError as exc:
        raise FaultScenarioError(f"{exc}\n{procs.logs()}") from exc
    return client


# --------------------------------------------------------------------------------------------
# Router restarts under a live stream


@dataclass
class RouterRestartReport:
    """What `run_router_restarts` measured (wall times in seconds, counts in frames)."""

    router_restarts: int
    resume_s: list[float]
    """Per restart: router accepting connections -> first frame fused after it."""
    stats_answer_s: list[float]
    """Per restart: router accepting connections -> the mapper's stats query answered."""
    score_answered: int
    """Restarts after which the mapper's score queryable answered too."""
    frames_sent: int
    frames_fused: int
    frames_counted: int
    """Frames the services counted as lost (join orphans and late parts, drops)."""
    frames_lost_in_outages: int
    """Frames never fused whose send time fell in an outage (router down until traffic
    resumed)."""
    frames_unexplained: int
    """Frames never fused, sent outside every outage window."""
    updates_received: int
    updates_distinct: int
    """Frames of the rover whose map-update event the test saw (once each)."""
    updates_missed: int
    """Map-update events the test's advanced subscriber reported missed (beyond recovery)."""
    corrections_published: int
    corrections_applied: int
    corrections_missed: int
    service_exits: dict[str, int]
    """Services (not the router, not the finished bridge) that exited during the run."""

    @property
    def max_resume_s(self) -> float:
        return max(self.resume_s) if self.resume_s else float("nan")


class _UpdateLog:
    """Map-update events of one rover as the test's advanced subscriber sees them."""

    def __init__(self, rover_id: str) -> None:
        self.rover_id = rover_id
        self.fused: dict[int, tuple[float, float]] = {}
        """seq -> (sensor stamp, mapper wall time at fusion)."""
        self.missed = 0
        self.received = 0
        self._lock = threading.Lock()

    def on_sample(self, sample: object) -> None:
        try:
            update = wire.decode(sample.payload.to_bytes(), wire.MapUpdate)  # type: ignore[attr-defined]
        except wire.WireError:
            return
        with self._lock:
            self.received += 1
            if update.rover_id == self.rover_id:
                self.fused[update.seq] = (update.stamp_s, update.fused_wall_s)

    def on_miss(self, miss: object) -> None:
        with self._lock:
            self.missed += int(miss.nb)  # type: ignore[attr-defined]

    def first_fused_after(self, wall_s: float) -> float | None:
        with self._lock:
            later = [w for _, w in self.fused.values() if w > wall_s]
        return min(later) if later else None


def wait_until(predicate: Callable[[], object], timeout_s: float, period_s: float = 0.05,
                what: str = "condition") -> object:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(period_s)
    raise FaultScenarioError(f"{what} not reached within {timeout_s} s")


# Mapper counters that each stand for one frame that reached it and was not fused: one list,
# tools/accounting.py's. Late tiles and duplicate parts belong to frames already counted, tile
# orphans to frames it never got, and an encoder's drop shows up as the frame's orphan:
# counting those too would count twice.


def mapper_frame_losses(counters: dict[str, int]) -> int:
    return sum(counters.get(k, 0) for k in MAPPER_FRAME_LOSSES)


def health_counters(client: object, service: str) -> dict[str, int]:
    for _ in range(10):
        replies = client.health(service)  # type: ignore[attr-defined]
        if replies:
            return replies[0].counters
        time.sleep(0.3)
    raise FaultScenarioError(f"{service} does not answer health queries")


def _correction(rover_id: str) -> wire.MapCorrection:
    pose = (1.0, 0.0, 0.0, 0.25, 0.0, 1.0, 0.0, -0.5, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    return wire.MapCorrection(rover_id=rover_id, stamp_s=time.time(), map_T_odom=pose)


def run_router_restarts(restarts: int = 5, interval_s: float = 2.5, down_s: float = 0.5,
                        speed: float = 1.0, scenario: str = SCENARIO,
                        log_dir: str | Path | None = None) -> RouterRestartReport:
    """Stream one simulated rover at `speed` and SIGKILL the router `restarts` times,
    `interval_s` apart, restarting it on the same port after `down_s`. No service restarts.

    During the second outage a correction for rover "fault-a" is published (while the router is
    down); right after the third restart one for "fault-b" (before the sessions are back): both
    go through the bridge's advanced correction publisher and must be applied by the mapper.
    """
    from crossmaps.services.bridge.node import (
        declare_correction_publisher,
        declare_update_subscriber,
    )
    from crossmaps.shared.client import ServiceError
    from crossmaps.shared.sim.world import SimWorld
    from crossmaps.shared.transport import ZenohFlags, open_session

    world = SimWorld(scenario)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rover = "rover0"
    log = _UpdateLog(rover)
    kills: list[float] = []
    ups: list[float] = []
    resume: list[float] = []
    stats_answer: list[float] = []
    score_answered = 0
    with services(log_dir) as procs:
        procs.spawn("router", "router", "--listen", endpoint)
        procs.spawn("mapper", "mapper", "--connect", endpoint)
        procs.spawn("encoder", "encoder", "--connect", endpoint, "--encoder", "oracle")
        session = open_session(ZenohFlags(connect=(endpoint,)))
        try:
            client = alive_client(session, procs)
            keys = client.keys
            updates = declare_update_subscriber(session, keys, log.on_sample, log.on_miss)
            publishers = {r: declare_correction_publisher(session, keys, r)
                          for r in ("fault-a", "fault-b")}
            time.sleep(0.5)  # the update subscriber is known to the mapper
            procs.spawn("bridge", "bridge", "--connect", endpoint, "--source", f"sim:{scenario}",
                        "--rover-id", rover, "--speed", str(speed))
            wait_until(lambda: log.fused, 60.0, what="first fused frame")
            corrections_before = health_counters(client, "mapper").get("corrections", 0)
            published = 0
            for i in range(restarts):
                time.sleep(interval_s)
                procs.kill("router")
                kills.append(time.time())
                time.sleep(down_s)
                if i == 1:
                    publishers["fault-a"].put(wire.encode(_correction("fault-a")))
                    published += 1
                procs.spawn("router", "router", "--listen", endpoint)
                up = wait_port(port)
                ups.append(up)
                if i == 2:
                    publishers["fault-b"].put(wire.encode(_correction("fault-b")))
                    published += 1
                first = wait_until(lambda up=up: log.first_fused_after(up), 30.0,
                                    period_s=0.01, what=f"traffic after restart {i + 1}")
                resume.append(float(first) - up)
                answered = _answered_after(client, up)
                stats_answer.append(answered)
                try:
                    client.score(_probe_embedding(client), top_k=1)
                    score_answered += 1
                except ServiceError:
                    logger.warning("score query unanswered after restart %d", i + 1)
            bridge_code = procs.running["bridge"].wait(world.frame_count / speed + 60.0)
            if bridge_code != 0:
                raise FaultScenarioError(f"bridge exited with {bridge_code}\n{procs.logs()}")
            # Let the last parts join or expire as orphans (join timeout 5 s), then read counts.
            _settle(client, rover)
            wait_until(lambda: health_counters(client, "mapper").get("corrections", 0)
                        - corrections_before >= published, 10.0, what="corrections applied")
            mapper = health_counters(client, "mapper")
            frames_fused = next((r.frames_fused for r in client.stats().rovers
                                 if r.rover_id == rover), 0)
            exits = procs.exited("mapper", "encoder")
            for entity in (*reversed(updates), *publishers.values()):
                entity.undeclare()
        finally:
            session.close()
    sent = world.frame_count
    missing = sorted(set(range(sent)) - set(log.fused))
    offset = min(wall - stamp for stamp, wall in log.fused.values())
    windows = [(k - 0.2, u + r + 0.2) for k, u, r in zip(kills, ups, resume, strict=True)]
    in_outage = [s for s in missing
                 if any(lo <= offset + world.stamp_of(s) <= hi for lo, hi in windows)]
    return RouterRestartReport(
        router_restarts=len(ups), resume_s=resume, stats_answer_s=stats_answer,
        score_answered=score_answered, frames_sent=sent, frames_fused=frames_fused,
        frames_counted=mapper_frame_losses(mapper), frames_lost_in_outages=len(in_outage),
        frames_unexplained=len(missing) - len(in_outage), updates_received=log.received,
        updates_distinct=len(log.fused),
        updates_missed=log.missed, corrections_published=published,
        corrections_applied=mapper.get("corrections", 0) - corrections_before,
        corrections_missed=mapper.get("missed.correction", 0), service_exits=exits)


def _probe_embedding(client: object) -> object:
    import numpy as np

    stats = client.stats()  # type: ignore[attr-defined]
    vector = np.zeros(stats.dim or 1, np.float32)
    vector[0] = 1.0
    return vector


def _answered_after(client: object, since_wall_s: float) -> float:
    """Seconds from `since_wall_s` until the mapper's stats queryable answers."""
    from crossmaps.shared.client import ServiceError

    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        try:
            client.stats()  # type: ignore[attr-defined]
            return time.time() - since_wall_s
        except ServiceError:
            time.sleep(0.02)
    raise FaultScenarioError("the mapper's stats queryable did not answer after a restart")


def _settle(client: object, rover: str, quiet_s: float = 6.0) -> None:
    """Wait until the rover's fused count has not moved for `quiet_s` (past the join timeout)."""
    previous, since = -1, time.monotonic()
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        fused = next((r.frames_fused for r in client.stats().rovers  # type: ignore[attr-defined]
                      if r.rover_id == rover), 0)
        if fused != previous:
            previous, since = fused, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return
        time.sleep(0.3)


@dataclass
class StartOrderReport:
    frames_sent: int
    frames_fused: int
    alive_after_router_s: float
    """Router accepting connections -> mapper and encoder alive to a fresh client."""


def run_start_order(speed: float = 4.0, scenario: str = SCENARIO,
                    log_dir: str | Path | None = None) -> StartOrderReport:
    """Start the mapper, the encoder and a bridge (paced at `speed`), wait until the encoder
    has loaded its model (so every service is waiting in `open()`), then start their router:
    all must converge without a restart.

    The bridge is paced by sensor time, not `--speed max`: a max-speed bridge whose first frame
    is lost (sent before the encoder subscribed) stalls at one frame per `in_flight_timeout_s`
    (Bridge._wait_for_window keeps one frame outstanding after a timeout; see the report).
    """
    from crossmaps.shared.sim.world import SimWorld
    from crossmaps.shared.transport import ZenohFlags, open_session

    world = SimWorld(scenario)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with services(log_dir) as procs:
        procs.spawn("mapper", "mapper", "--connect", endpoint)
        procs.spawn("encoder", "encoder", "--connect", endpoint, "--encoder", "oracle")
        procs.spawn("bridge", "bridge", "--connect", endpoint, "--source", f"sim:{scenario}",
                    "--rover-id", "rover0", "--speed", str(speed))
        procs.wait_log("encoder", "loaded", STARTUP_TIMEOUT_S)
        if procs.exited():
            raise FaultScenarioError(f"a service exited before its router\n{procs.logs()}")
        procs.spawn("router", "router", "--listen", endpoint)
        up = wait_port(port)
        with open_session(ZenohFlags(connect=(endpoint,))) as session:
            client = alive_client(session, procs)
            alive_s = time.time() - up
            stream_s = world.frame_count / world.scenario.camera.fps / speed
            code = procs.running["bridge"].wait(stream_s + 60.0)
            if code != 0:
                raise FaultScenarioError(f"bridge exited with {code}\n{procs.logs()}")
            _settle(client, "rover0", quiet_s=2.0)
            fused = next((r.frames_fused for r in client.stats().rovers
                          if r.rover_id == "rover0"), 0)
    return StartOrderReport(frames_sent=world.frame_count, frames_fused=fused,
                            alive_after_router_s=alive_s)


# --------------------------------------------------------------------------------------------
# Hostile payloads

HOSTILE_KINDS = ("random", "other_type", "length_bomb", "deep_nesting", "amplification",
                 "splice_bomb", "flip_header", "truncate", "trailing")
"""How `hostile_payload` makes a payload from a valid one (tests/test_wire.py already covers
random bytes, truncation, field mutations and flipped bytes on a few types; these cover lying
headers and cross-type payloads, for every type, with a memory bound)."""
_BOMB_HEADERS = (b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff",
                 b"\xdb\xff\xff\xff\xff", b"\xdc\xff\xff", b"\xde\xff\xff", b"\xc5\xff\xff",
                 b"\xc9\xff\xff\xff\xff\x01")


def sample_messages() -> list[wire.Message]:
    """One small valid message of every wire type (the fuzzer's seeds)."""
    import numpy as np

    from crossmaps.shared.config import TileScale
    from crossmaps.shared.geometry import Intrinsics
    from crossmaps.shared.tiles import TileLayout

    rng = np.random.default_rng(1)
    images = wire.encode_frame_images(np.full((12, 16, 3), 80, np.uint8),
                                      rng.uniform(0.5, 3.0, (12, 16)), 1000.0,
                                      rng.integers(0, 3, (12, 16)))
    pose = tuple(float(v) for v in np.eye(4).reshape(-1))
    layout = TileLayout(16, 12, (TileScale("coarse", 1, 1, 0.6), TileScale("fine", 2, 2, 1.0)))
    view_spec = wire.ViewSpec(texts=("a chair", "a desk"), memory="ltm", top_k=3,
                               region_m=(0.0, 0.0, 2.0, 1.0), intent="inspect",
                               min_interval_s=0.5, lease_s=60.0)
    messages = [
        wire.Frame(rover_id="r1", seq=1, stamp_s=1.0, intrinsics=Intrinsics.from_fov(16, 12, 70),
                   depth_units_per_m=1000.0, odom_T_camera=pose, rgb_jpeg=images.rgb_jpeg,
                   depth_png=images.depth_png, class_png=images.class_png,
                   class_names=("a", "b", "c"), stream_id=2**62 + 7),
        wire.TileEmbeddings.build(rover_id="r1", seq=1, stamp_s=1.0, model_id="m", layout=layout,
                                  embeddings=rng.normal(size=(5, 8)), encoder_id="e",
                                  encode_ms=1.0, stream_id=2**62 + 7),
        wire.MapCorrection(rover_id="r1", stamp_s=1.0, map_T_odom=pose, applies_from_s=0.5),
        wire.TrajectoryCorrection.build(rover_id="r1", stamp_s=1.0, stamps_s=[0.5, 1.0],
                                        map_T_odom=[np.eye(4), np.eye(4)]),
        wire.MapUpdate(rover_id="r1", seq=1, stamp_s=1.0, cells_updated=1, cells_stm=2,
                       cells_ltm=3, fused_wall_s=2.0, latency_ms=1.0),
        wire.TextEmbeddingRequest(texts=("a chair", "une table")),
        wire.TextQueryRequest(text="a red chair", memory="ltm", top_k=2),
        wire.TextEmbeddingReply.build("m", rng.normal(size=(2, 8))),
        wire.ScoreRequest.build(rng.normal(size=8), top_k=3, region_m=(0.0, 0.0, 1.0, 1.0),
                                include_heatmap=True, heatmap_grid=wire.HeatmapGrid(
                                    origin_m=(0.0, 0.0), cell_m=0.25, width=4, height=4)),
        wire.ScoreReply(memory="fused", targets=(wire.Target(1.0, 2.0, 0.5, 0.5, "ltm", 0.9),),
                        heatmap=wire.Heatmap.build((0.0, 0.0), 0.1, rng.normal(size=(3, 4))),
                        cells_scored=12, map_stamp_s=1.0, found=True),
        wire.ScoreReply(memory="ltm", targets=(wire.Target(1.0, 2.0, 0.5, 0.5, "ltm", 0.9),),
                        heatmap=None, cells_scored=12, map_stamp_s=1.0, found=True,
                        directions=wire.TargetDirections.build(rng.normal(size=(1, 8)))),
        wire.MapStatsRequest(),
        wire.MapStats(extent_m=(0.0, 0.0, 1.0, 1.0), cells={"stm": 1, "ltm": 2},
                      rovers=(wire.RoverStats("r1", 1, 1.0),), last_update_s=1.0,
                      model_id="m", dim=8),
        wire.HealthRequest(),
        wire.ServiceHealth(service="mapper", instance_id="mapper", uptime_s=1.0, rss_mb=10.0,
                           counters={"frames_fused": 1}),
        wire.RoverPosesRequest(max_points=3),
        wire.RoverPoses(rovers=(wire.RoverTrack.build(
            rover_id="r1", stamp_s=1.0, x_m=1.0, y_m=2.0, yaw_rad=0.5,
            points_m=rng.normal(size=(3, 2))),)),
        wire.LandmarksRequest(),
        wire.Landmarks(cells=12, confidence=wire.Heatmap.build((0.0, 0.0), 0.1,
                                                               rng.uniform(size=(3, 4)))),
        wire.ConfidenceRequest(memory="stm"),
        wire.ConfidenceGrid(memory="stm", cells=12, confidence=wire.Heatmap.build(
            (0.0, 0.0), 0.1, rng.uniform(size=(3, 4)))),
        wire.ViewRequest(op="create", view_id="v1", spec=view_spec,
                         text_embeddings=rng.normal(size=(2, 8)).astype("<f4").tobytes(), dim=8),
        wire.ViewReply(views=(wire.ViewInfo(view_id="v1", spec=view_spec, expires_in_s=30.0,
                                            seq=2),)),
        wire.ViewAnswer(view_id="v1", seq=2, stamp_s=1.0, answers=(
            wire.TextAnswer(text="a chair",
                            targets=(wire.Target(1.0, 2.0, 0.5, 0.5, "ltm", 0.9),)),),
            explore=(wire.ExploreTarget(x_m=1.0, y_m=1.0, reason="frontier", priority=4.0,
                                        cells=4),), changed_wall_s=1.0, answered_wall_s=1.1),
        wire.ShardScoreRequest(request_id="q1", phase="answer",
                               text_embedding=rng.normal(size=8).astype("<f4").tobytes(), dim=8,
                               memory="fused", top_k=3, region_m=None, include_heatmap=True,
                               backgrounds=(0.1, 0.2)),
        wire.ShardBackground(shard_id="a", request_id="q1", cells=(3,), sample_counts=(2,),
                             cosines=np.array([0.1, 0.5], "<f4").tobytes(), quantile=0.5,
                             contrast_cells=100000, extent_m=(0.0, 0.0, 1.0, 1.0),
                             map_stamp_s=1.0),
        wire.ShardCandidates(shard_id="a", request_id="q1", count=1,
                             cells=np.array([[1, -2]], "<i8").tobytes(),
                             rank=np.array([0.2], "<f4").tobytes(),
                             heat=np.array([0.4], "<f4").tobytes(),
                             confidence=np.array([0.6], "<f4").tobytes(),
                             heatmap=wire.Heatmap.build((0.0, 0.0), 0.1, rng.normal(size=(2, 2))),
                             cells_scored=4, resolution_m=0.1, target_separation_m=0.5,
                             map_stamp_s=1.0),
        wire.ShardScoreRequest(request_id="q1", phase="directions",
                               text_embedding=rng.normal(size=8).astype("<f4").tobytes(), dim=8,
                               memory="ltm", top_k=3, region_m=None, include_heatmap=False,
                               backgrounds=(),
                               target_cells=np.array([[1, -2], [3, 4]], "<i8").tobytes()),
        wire.ShardDirections(shard_id="a", request_id="q1",
                             cells=np.array([[1, -2]], "<i8").tobytes(),
                             directions=wire.TargetDirections.build(rng.normal(size=(1, 8)))),
        wire.CellMigration.build(  # a settled layer's cells, float32 rows
            migration_id="s0-1", sender="s0", receiver="s1", rover_id="r2", memory="ltm",
            settled=True, piece_start_s=None, map_T_layer=np.eye(4), cells=np.array([[5, 5]]),
            arrays={"direction": rng.normal(size=(1, 8)).astype(np.float32),
                    **{name: np.ones(1, kind) for name, kind in wire.MIGRATED_STATE}}),
        wire.MigrationAck(migration_id="s0-1", receiver="s1", status="duplicate", cells=1),
    ]
    missing = set(wire.MESSAGE_TYPES.values()) - {type(m) for m in messages}
    if missing:  # a new message type needs a seed here
        raise FaultScenarioError(f"no fuzz seed for {sorted(t.TYPE for t in missing)}")
    return messages


def hostile_payload(rng: random.Random, kind: str, valid: bytes, other: bytes) -> bytes:
    """A payload of `kind` (one of HOSTILE_KINDS) made from a valid payload of the target
    type and a valid payload of another type."""
    if kind == "random":
        return rng.randbytes(rng.randint(0, 512))
    if kind == "other_type":
        return other
    if kind == "length_bomb":
        return rng.choice(_BOMB_HEADERS) + rng.randbytes(rng.randint(0, 64))
    if kind == "deep_nesting":
        depth = rng.randint(100, 20_000)
        return rng.choice((b"\x91", b"\x81\xa1k")) * depth + b"\xc0"
    if kind == "amplification":  # many empty containers: tiny bytes, many objects
        count = rng.randint(1_000, 60_000)
        return b"\xdc" + count.to_bytes(2, "big") + rng.choice((b"\x80", b"\x90")) * count
    if kind == "splice_bomb":  # a valid prefix, then a header that lies about what follows
        cut = rng.randint(1, max(1, len(valid) - 1))
        return valid[:cut] + rng.choice(_BOMB_HEADERS) + valid[cut:cut + rng.randint(0, 32)]
    if kind == "flip_header":  # rewrite one byte that msgpack reads as a type or a length
        data = bytearray(valid)
        for _ in range(rng.randint(1, 3)):
            data[rng.randrange(len(data))] = rng.choice(
                (0xC4, 0xC5, 0xC6, 0xD9, 0xDA, 0xDB, 0xDC, 0xDD, 0xDE, 0xDF, 0xC7, 0xC8, 0xC9,
                 0xD4, 0xFF, 0x9F, 0x8F, 0xBF))
        return bytes(data)
    if kind == "truncate":
        return valid[:rng.randrange(len(valid))]
    if kind == "trailing":
        return valid + rng.randbytes(rng.randint(1, 8))
    raise ValueError(f"unknown hostile payload kind {kind!r}")


@dataclass
class FuzzReport:
    payloads_fuzzed: int
    crashes: int
    """Payloads that raised anything but WireError (or WireError("internal"))."""
    accepted: int
    """Payloads that decoded to a valid message (which must then round-trip)."""
    refused: dict[str, int]
    peak_over_bound: int
    """Payloads whose decode allocated more than the memory bound (tracemalloc peak)."""
    peak_kib_max: float
    decode_us_p50: float
    decode_us_p99: float
    decode_us_max: float


def memory_bound_bytes(payload_len: int) -> int:
    """The most a decode of `payload_len` bytes may allocate (peak): a small multiple of the
    payload plus a constant for the decoder's own state."""
    return 8 * payload_len + 512 * 1024


def check_hostile(payload: bytes, expected: type[wire.Message]) -> str:
    """'accepted' or the WireError reason; raises AssertionError on a broken contract (another
    exception, an 'internal' refusal, or an accepted message that does not round-trip)."""
    try:
        message = wire.decode(payload, expected)
    except wire.WireError as exc:
        if exc.reason == "internal" or exc.reason not in wire.REASONS:
            raise AssertionError(f"refused as {exc.reason}: {exc}") from exc
        return exc.reason
    if type(message) is not expected or wire.decode(wire.encode(message), expected) != message:
        raise AssertionError(f"{expected.TYPE}: accepted but does not round-trip")
    return "accepted"


def run_fuzz(count: int = 100_000, seed: int = 0, timing_samples: int = 2_000) -> FuzzReport:
    """`count` hostile payloads spread over every message type and every kind, each decoded
    under tracemalloc; then `timing_samples` of them timed without it."""
    rng = random.Random(seed)
    seeds = sample_messages()
    payloads = [(type(m), wire.encode(m)) for m in seeds]
    refused: dict[str, int] = {}
    crashes = accepted = over = 0
    peak_max = 0
    timing: list[tuple[bytes, type[wire.Message]]] = []
    tracemalloc.start()
    try:
        for i in range(count):
            expected, valid = payloads[i % len(payloads)]
            other = rng.choice([p for t, p in payloads if t is not expected])
            payload = hostile_payload(rng, HOSTILE_KINDS[(i // len(payloads))
                                                        % len(HOSTILE_KINDS)], valid, other)
            tracemalloc.reset_peak()
            base = tracemalloc.get_traced_memory()[0]
            try:
                outcome = check_hostile(payload, expected)
            except Exception:  # the count is the point
                logger.exception("hostile payload escaped the decoder")
                crashes += 1
                continue
            peak = tracemalloc.get_traced_memory()[1] - base
            peak_max = max(peak_max, peak)
            over += peak > memory_bound_bytes(len(payload))
            if outcome == "accepted":
                accepted += 1
            else:
                refused[outcome] = refused.get(outcome, 0) + 1
            if len(timing) < timing_samples and rng.random() < timing_samples / count * 2:
                timing.append((payload, expected))
    finally:
        tracemalloc.stop()
    times_us = []
    for payload, expected in timing:
        start = time.perf_counter()
        with contextlib.suppress(wire.WireError):
            wire.decode(payload, expected)
        times_us.append((time.perf_counter() - start) * 1e6)
    times_us.sort()

    def pct(q: float) -> float:
        return times_us[min(len(times_us) - 1, int(q * len(times_us)))] if times_us else 0.0

    return FuzzReport(payloads_fuzzed=count, crashes=crashes, accepted=accepted,
                      refused=refused, peak_over_bound=over, peak_kib_max=peak_max / 1024,
                      decode_us_p50=pct(0.5), decode_us_p99=pct(0.99),
                      decode_us_max=times_us[-1] if times_us else 0.0)


# --------------------------------------------------------------------------------------------
# The benchmark


def bench_faults(fuzz_payloads: int = 100_000, power_losses: int = 30,
                 router_restarts: int = 5) -> dict:
    """Every fault scenario once; the figures `crossmaps bench faults --json` prints.

    Targets: crashes = 0 and corrupt = 0 over >= 100,000 payloads and >= 30 power losses,
    max_resume_s <= 1.5, unauthorised_writes_accepted = 0 (mutual TLS + access control).
    """
    from crossmaps.tools.acl import count_unauthorised_writes
    from crossmaps.tools.crashvfs import run_power_losses

    started = time.perf_counter()
    fuzz = run_fuzz(count=fuzz_payloads)
    fuzz_s = time.perf_counter() - started
    started = time.perf_counter()
    power = run_power_losses(power_losses)
    power_s = time.perf_counter() - started
    restarts = run_router_restarts(restarts=router_restarts)
    return {
        "router_restarts": restarts.router_restarts,
        "max_resume_s": round(restarts.max_resume_s, 3),
        "resume_s": [round(r, 3) for r in restarts.resume_s],
        "max_stats_answer_s": round(max(restarts.stats_answer_s), 3),
        "frames_sent": restarts.frames_sent,
        "frames_fused": restarts.frames_fused,
        "frames_lost_in_outages": restarts.frames_lost_in_outages,
        "frames_counted_lost": restarts.frames_counted,
        "frames_unexplained": restarts.frames_unexplained,
        "updates_missed": restarts.updates_missed,
        "corrections_published": restarts.corrections_published,
        "corrections_applied": restarts.corrections_applied,
        "power_loss_trials": power.trials,
        "corrupt": power.corrupt,
        "lost_acknowledged_commits": power.lost_acknowledged,
        "partial_commits": power.partial,
        "power_cuts_mid_commit": power.cuts_mid_commit,
        "max_commits_lost": power.max_rounds_lost,
        "power_loss_s": round(power_s, 2),
        "payloads_fuzzed": fuzz.payloads_fuzzed,
        "crashes": fuzz.crashes,
        "payloads_accepted": fuzz.accepted,
        "payloads_over_memory_bound": fuzz.peak_over_bound,
        "decode_peak_kib_max": round(fuzz.peak_kib_max, 1),
        "decode_us_p50": round(fuzz.decode_us_p50, 1),
        "decode_us_p99": round(fuzz.decode_us_p99, 1),
        "decode_us_max": round(fuzz.decode_us_max, 1),
        "fuzz_s": round(fuzz_s, 2),
        "unauthorised_writes_accepted": count_unauthorised_writes(),
    }
