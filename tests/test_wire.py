"""The wire format: round trips of every message, images, keys; a total decoder under fuzzing."""

from __future__ import annotations

import math
import struct
import subprocess
import sys
import threading
from typing import Any

import cv2
import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from crossmaps.shared import wire
from crossmaps.shared.config import TileScale
from crossmaps.shared.geometry import Intrinsics, pose_matrix
from crossmaps.shared.tiles import TileLayout

FUZZ = settings(max_examples=150, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _pose() -> tuple[float, ...]:
    pose = pose_matrix((0.5, -1.25, 0.3), (0.1, -0.2, 0.3, 0.9))
    return tuple(float(v) for v in pose.reshape(-1))


def _frame(with_classes: bool = True) -> wire.Frame:
    rng = np.random.default_rng(3)
    height, width = 24, 32
    rgb = np.zeros((height, width, 3), np.uint8)
    rgb[..., 0] = np.linspace(0, 255, width, dtype=np.uint8)[None, :]
    rgb[..., 1] = np.linspace(0, 255, height, dtype=np.uint8)[:, None]
    rgb[..., 2] = 90
    depth = rng.uniform(0.3, 5.0, (height, width)).astype(np.float32)
    depth[0, :5] = np.nan
    classes = rng.integers(0, 5, (height, width)).astype(np.int32) if with_classes else None
    images = wire.encode_frame_images(rgb, depth, 5000.0, classes)
    return wire.Frame(
        rover_id="rover-1", seq=7, stamp_s=1305031102.175304,
        intrinsics=Intrinsics(30.0, 31.0, 15.5, 11.5, width, height, (0.1, -0.2, 0.0, 0.0, 0.01)),
        depth_units_per_m=5000.0, odom_T_camera=_pose(), rgb_jpeg=images.rgb_jpeg,
        depth_png=images.depth_png, class_png=images.class_png,
        class_names=("floor", "wall", "chair", "table", "plant") if with_classes else (),
    )


def _layout() -> TileLayout:
    return TileLayout(width=32, height=24, scales=(TileScale("coarse", 2, 1, 0.6),
                                                   TileScale("fine", 4, 2, 1.0)))


def samples() -> list[wire.Message]:
    """At least one valid message of every type, with optional parts both present and absent."""
    rng = np.random.default_rng(5)
    layout = _layout()
    heat = rng.uniform(-1, 1, (3, 4)).astype(np.float32)
    heat[1, 2] = np.nan
    return [
        _frame(), _frame(with_classes=False),
        wire.TileEmbeddings.build(rover_id="r_2", seq=7, stamp_s=12.5, model_id="ViT-B-32/openai",
                                  layout=layout, embeddings=rng.normal(size=(10, 8)),
                                  encoder_id="enc-0", encode_ms=12.5),
        wire.MapCorrection(rover_id="r1", stamp_s=3.0, map_T_odom=_pose(), applies_from_s=2.5),
        wire.MapCorrection(rover_id="r1", stamp_s=3.0, map_T_odom=np.eye(4)),
        wire.MapUpdate(rover_id="r1", seq=3, stamp_s=3.0, cells_updated=10, cells_stm=100,
                       cells_ltm=4, fused_wall_s=1.7e9, latency_ms=85.5),
        wire.MapUpdate(rover_id="r1", seq=3, stamp_s=3.0, cells_updated=0, cells_stm=0,
                       cells_ltm=0, fused_wall_s=1.7e9),
        wire.TextEmbeddingRequest(texts=("a chair", "une chaise rouge ✓", "x" * 1000)),
        wire.TextEmbeddingReply.build("minilm", rng.normal(size=(3, 16)), dtype="float16"),
        wire.TextEmbeddingReply.build("minilm", rng.normal(size=(1, 16))),
        wire.ScoreRequest.build(rng.normal(size=16), memory="ltm", top_k=3,
                                region_m=(-1.0, -2.0, 3.0, 4.0), include_heatmap=True),
        wire.ScoreRequest.build(rng.normal(size=16)),
        wire.ScoreReply(memory="fused",
                        targets=(wire.Target(1.0, 2.0, 0.31, 0.8, "ltm", 0.7),
                                 wire.Target(-1.0, 0.5, 0.2, 0.4, "stm", 0.1)),
                        heatmap=wire.Heatmap.build((-0.5, -0.5), 0.1, heat), cells_scored=12,
                        map_stamp_s=99.0, found=True),
        wire.ScoreReply(memory="stm", targets=(), heatmap=None, cells_scored=0,
                        map_stamp_s=None, found=False),
        wire.MapStatsRequest(),
        wire.MapStats(extent_m=(-1.0, -1.0, 4.0, 3.0), cells={"stm": 120, "ltm": 7},
                      rovers=(wire.RoverStats("r1", 10, 5.0),
                              wire.RoverStats("r2", 0, None, placed=False, submaps=3)),
                      last_update_s=1.7e9, model_id="minilm", dim=384),
        wire.MapStats(extent_m=None, cells={}, rovers=(), last_update_s=None, model_id=None,
                      dim=None),
        wire.TextQueryRequest("a chair"),
        wire.TextQueryRequest("une chaise \u2713", memory="ltm", top_k=3,
                              region_m=(-1.0, -2.0, 3.0, 4.0), include_heatmap=True),
        wire.HealthRequest(),
        wire.ServiceHealth(service="mapper", instance_id="mapper", uptime_s=12.5, rss_mb=310.2,
                           counters={"frames_fused": 40, "drop.msgpack": 2}),
        wire.RoverPosesRequest(max_points=20),
        wire.RoverPoses(rovers=(
            wire.RoverTrack.build(rover_id="r1", stamp_s=5.0, x_m=1.0, y_m=2.0, yaw_rad=0.5,
                                  points_m=np.array([[0.0, 0.0], [1.0, 2.0]])),
            wire.RoverTrack.build(rover_id="r2", stamp_s=3.0, x_m=-1.0, y_m=0.0,
                                  yaw_rad=-3.0, points_m=np.array([[-1.0, 0.0]])))),
        wire.RoverPoses(rovers=()),
        wire.LandmarksRequest(),
        wire.Landmarks(cells=3, confidence=wire.Heatmap.build((-0.5, -0.5), 0.1, heat)),
        wire.Landmarks(cells=0, confidence=None),
        wire.ConfidenceRequest(),
        wire.ConfidenceRequest(memory="fused"),
        wire.ConfidenceGrid(memory="stm", cells=3,
                            confidence=wire.Heatmap.build((-0.5, -0.5), 0.1, heat)),
        wire.ConfidenceGrid(memory="ltm", cells=0, confidence=None),
        wire.TrajectoryCorrection.build(
            rover_id="r1", stamp_s=3.0, stamps_s=[1.0, 2.0, 2.5],
            map_T_odom=[np.eye(4), np.asarray(_pose()).reshape(4, 4), np.eye(4)]),
        wire.ViewRequest(op="create", view_id=None, spec=_view_spec(),
                         text_embeddings=rng.normal(size=(2, 16)).astype("<f4").tobytes(),
                         dim=16),
        wire.ViewRequest(op="create", spec=_view_spec(texts=(), intent="explore")),
        wire.ViewRequest(op="get", view_id="v-1"),
        wire.ViewRequest(op="list"),
        wire.ViewReply(views=(wire.ViewInfo(view_id="v-1", spec=_view_spec(),
                                            expires_in_s=12.5, seq=0),)),
        wire.ViewReply(views=()),
        wire.ViewAnswer(view_id="v-1", seq=3, stamp_s=9.5, answers=(
            wire.TextAnswer(text="a chair",
                            targets=(wire.Target(1.0, 2.0, 0.31, 0.8, "ltm", 0.7),)),
            wire.TextAnswer(text="une chaise \u2713", targets=())), explore=(),
            changed_wall_s=1.7e9, answered_wall_s=1.7e9 + 0.1),
        wire.ViewAnswer(view_id="v-1", seq=1, stamp_s=None, answers=(), explore=(
            wire.ExploreTarget(x_m=-1.0, y_m=0.5, reason="single_view", priority=2.5,
                               cells=5),), changed_wall_s=1.0, answered_wall_s=1.0),
        wire.ScoreRequest.build(rng.normal(size=16), include_heatmap=True,
                                heatmap_grid=wire.HeatmapGrid(origin_m=(-3.0, 2.0), cell_m=0.4,
                                                              width=256, height=256)),
        wire.ShardScoreRequest(request_id="q-1", phase="background",
                               text_embedding=rng.normal(size=16).astype("<f4").tobytes(),
                               dim=16, memory="stm", top_k=5, region_m=(-1.0, -2.0, 3.0, 4.0),
                               include_heatmap=False, backgrounds=()),
        wire.ShardBackground(shard_id="b", request_id="q-1", cells=(10, 0), sample_counts=(3, 0),
                             cosines=rng.uniform(-1, 1, 3).astype("<f4").tobytes(),
                             quantile=None, contrast_cells=None, extent_m=None,
                             map_stamp_s=None),
        wire.ShardCandidates(shard_id="b", request_id="q-1", count=2,
                             cells=np.array([[1, -2], [-7, 3]], "<i8").tobytes(),
                             rank=np.array([0.2, 0.1], "<f4").tobytes(),
                             heat=np.array([0.4, 0.3], "<f4").tobytes(),
                             confidence=np.array([0.6, 0.5], "<f4").tobytes(), heatmap=None,
                             cells_scored=10, resolution_m=0.1, target_separation_m=0.5,
                             map_stamp_s=2.5),
        wire.ScoreReply(memory="ltm", targets=(wire.Target(1.0, 2.0, 0.5, 0.5, "ltm", 0.9),
                                               wire.Target(0.0, 1.0, 0.4, 0.7, "ltm", 0.2)),
                        heatmap=None, cells_scored=12, map_stamp_s=1.0, found=True,
                        directions=wire.TargetDirections.build(rng.normal(size=(2, 16)))),
        wire.ShardScoreRequest(request_id="q-1", phase="directions",
                               text_embedding=rng.normal(size=16).astype("<f4").tobytes(),
                               dim=16, memory="fused", top_k=2, region_m=None,
                               include_heatmap=False, backgrounds=(),
                               target_cells=np.array([[1, -2], [-7, 3]], "<i8").tobytes()),
        wire.ShardDirections(shard_id="b", request_id="q-1",
                             cells=np.array([[-7, 3]], "<i8").tobytes(),
                             directions=wire.TargetDirections.build(rng.normal(size=(1, 16)))),
        wire.ShardDirections(shard_id="c", request_id="q-1", cells=b"", directions=None),
        wire.ShardCandidates(shard_id="c", request_id="q-1", count=0, cells=b"", rank=b"",
                             heat=b"", confidence=b"", heatmap=None, cells_scored=0,
                             resolution_m=0.1, target_separation_m=0.5, map_stamp_s=None,
                             region_cells=128),
        wire.CellMigration.build(  # int8 codes with their scales
            migration_id="b-7", sender="b", receiver="c", rover_id="r1", memory="stm",
            settled=False, piece_start_s=None, map_T_layer=np.eye(4),
            cells=np.array([[-1, 2], [0, 0], [9, -9]]),
            arrays={"direction": rng.integers(-127, 128, (3, 16)).astype(np.int8),
                    "code_scale": np.full(3, 0.01, np.float32),
                    **{name: np.arange(3).astype(kind) for name, kind in wire.MIGRATED_STATE}}),
        wire.MigrationAck(migration_id="b-7", receiver="c", status="refused", cells=3,
                          reason="layer"),
        wire.ShardCandidates(shard_id="b", request_id="q-1", count=0, cells=b"", rank=b"",
                             heat=b"", confidence=b"", heatmap=None, cells_scored=0,
                             resolution_m=0.1, target_separation_m=0.5, map_stamp_s=None,
                             region_cells=32,
                             handover_regions=np.array([[0, -1]], "<i8").tobytes()),
    ]


def _view_spec(texts=("a chair", "une chaise \u2713"), intent="inspect") -> wire.ViewSpec:
    return wire.ViewSpec(texts=texts, memory="fused", top_k=3, region_m=(-1.0, -2.0, 3.0, 4.0),
                         intent=intent, min_interval_s=1.0, lease_s=600.0)


SAMPLES = samples()
PAYLOADS = [(type(m), wire.encode(m)) for m in SAMPLES]


def _refused(payload: Any, expected: type[wire.Message]) -> wire.WireError:
    with pytest.raises(wire.WireError) as info:
        wire.decode(payload, expected)
    assert info.value.reason in wire.REASONS
    assert info.value.reason != "internal"
    return info.value


def _raw(message: wire.Message) -> dict[str, Any]:
    return msgpack.unpackb(wire.encode(message), raw=False)


def _pack(data: Any) -> bytes:
    return msgpack.packb(data, use_bin_type=True)


def _decodes_or_refuses(payload: bytes, expected: type[wire.Message]) -> None:
    """The decoder's contract: a valid message of the type (which re-encodes to itself) or a
    WireError with a known reason, never another exception."""
    try:
        message = wire.decode(payload, expected)
    except wire.WireError as exc:
        assert exc.reason in wire.REASONS and exc.reason != "internal", exc
        return
    assert type(message) is expected
    assert wire.decode(wire.encode(message), expected) == message


# ---------------------------------------------------------------------------------- round trips


def test_every_message_type_has_a_sample() -> None:
    assert {type(m) for m in SAMPLES} == set(wire.MESSAGE_TYPES.values())
    assert len(wire.MESSAGE_TYPES) == 29


@pytest.mark.parametrize("message", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(message: wire.Message) -> None:
    payload = wire.encode(message)
    decoded = wire.decode(payload, type(message))
    assert decoded == message
    assert wire.decode(bytearray(payload), type(message)) == message
    assert wire.decode(memoryview(payload), type(message)) == message
    raw = msgpack.unpackb(payload, raw=False)
    assert raw["v"] == wire.SCHEMA_VERSION and raw["type"] == message.TYPE


def test_lists_at_their_limits_round_trip() -> None:
    """A message holding as many records as its limits allow decodes: the element budget
    follows the records' fields (adding a field to RoverStats once broke the largest MapStats)."""
    rovers = tuple(wire.RoverStats(f"r{i}", i, 1.0, placed=False, submaps=3)
                   for i in range(wire.MAX_ROVERS))
    stats = wire.MapStats(extent_m=(0.0, 0.0, 1.0, 1.0), cells={"stm": 1, "ltm": 2},
                          rovers=rovers, last_update_s=1.0, model_id="m", dim=8)
    assert wire.decode(wire.encode(stats), wire.MapStats) == stats
    tracks = tuple(wire.RoverTrack.build(rover_id=f"r{i}", stamp_s=1.0, x_m=0.0, y_m=0.0,
                                         yaw_rad=0.0, points_m=np.zeros((1, 2)))
                   for i in range(wire.MAX_ROVERS))
    poses = wire.RoverPoses(rovers=tracks)
    assert wire.decode(wire.encode(poses), wire.RoverPoses) == poses


def test_arrays_round_trip() -> None:
    rng = np.random.default_rng(0)
    vectors = rng.normal(size=(10, 8)).astype(np.float32)
    tiles = wire.TileEmbeddings.build(rover_id="r", seq=0, stamp_s=0.0, model_id="m",
                                      layout=_layout(), embeddings=vectors, encoder_id="e",
                                      encode_ms=0.0)
    back = wire.decode(wire.encode(tiles), wire.TileEmbeddings)
    np.testing.assert_allclose(back.embeddings_array(), vectors, rtol=1e-3, atol=1e-3)
    assert back.embeddings_array().dtype == np.float32 and back.layout == _layout()
    texts = wire.TextEmbeddingReply.build("m", vectors[:3])
    np.testing.assert_array_equal(
        wire.decode(wire.encode(texts), wire.TextEmbeddingReply).embeddings_array(), vectors[:3])
    request = wire.ScoreRequest.build(vectors[0], top_k=2)
    np.testing.assert_array_equal(
        wire.decode(wire.encode(request), wire.ScoreRequest).embedding_array(), vectors[0])
    heat = rng.normal(size=(5, 7)).astype(np.float32)
    heat[2, 3] = np.nan
    grid = wire.Heatmap.build((1.0, 2.0), 0.25, heat).array()
    np.testing.assert_array_equal(grid, heat)


def test_frame_images_round_trip() -> None:
    frame = _frame()
    rgb = frame.decode_rgb()
    assert rgb.shape == (24, 32, 3) and rgb.dtype == np.uint8
    # a smooth image survives JPEG closely; channel order is RGB (red ramps along x)
    assert rgb[12, 31, 0] > 200 and rgb[12, 0, 0] < 40 and abs(int(rgb[12, 16, 2]) - 90) < 12
    depth = frame.decode_depth_m()
    assert depth.dtype == np.float32 and np.isnan(depth[0, :5]).all()
    assert np.nanmin(depth) >= 0.3 - 1e-4 and np.nanmax(depth) <= 5.0 + 1e-4
    classes = frame.decode_class_image()
    assert classes is not None and classes.dtype == np.int32 and classes.max() <= 4
    assert _frame(with_classes=False).decode_class_image() is None


def test_depth_quantisation_and_saturation() -> None:
    depth = np.array([[0.0, np.nan, -1.0, 1.23456, 13.107, 20.0, np.inf, 0.0001]], np.float32)
    images = wire.encode_frame_images(np.zeros((1, 8, 3), np.uint8), depth, 5000.0)
    frame = wire.Frame(rover_id="r", seq=0, stamp_s=0.0,
                       intrinsics=Intrinsics(5.0, 5.0, 4.0, 0.5, 8, 1), depth_units_per_m=5000.0,
                       odom_T_camera=np.eye(4), rgb_jpeg=images.rgb_jpeg,
                       depth_png=images.depth_png)
    out = frame.decode_depth_m()[0]
    assert np.isnan(out[:3]).all()
    assert out[3] == pytest.approx(round(1.23456 * 5000) / 5000)
    assert out[4] == pytest.approx(65535 / 5000) and out[5] == out[4] and out[6] == out[4]
    assert np.isnan(out[7])  # 0.5 units rounds to 0: no reading


def test_frame_images_must_match_intrinsics() -> None:
    frame = _frame()
    wider = Intrinsics(30.0, 31.0, 15.5, 11.5, 33, 24)
    with pytest.raises(wire.WireError) as info:
        wire.Frame(**{**_fields(frame), "intrinsics": wider})
    assert info.value.reason == "image"
    with pytest.raises(wire.WireError) as info:  # a JPEG where the depth PNG belongs
        wire.Frame(**{**_fields(frame), "depth_png": frame.rgb_jpeg})
    assert info.value.reason == "image"
    eight_bit = cv2.imencode(".png", np.zeros((24, 32), np.uint8))[1].tobytes()
    with pytest.raises(wire.WireError) as info:
        wire.Frame(**{**_fields(frame), "depth_png": eight_bit})
    assert info.value.reason == "image"


def test_png_with_true_header_but_broken_body_is_refused_on_decode() -> None:
    frame = _frame()
    broken = frame.depth_png[:40] + bytes(len(frame.depth_png) - 40)
    bad = wire.decode(wire.encode(wire.Frame(**{**_fields(frame), "depth_png": broken})),
                      wire.Frame)  # the header is right, so the message itself is accepted
    with pytest.raises(wire.WireError) as info:
        bad.decode_depth_m()
    assert info.value.reason == "image"
    jpeg = frame.rgb_jpeg
    truncated = wire.Frame(**{**_fields(frame), "rgb_jpeg": jpeg[:200]})
    with pytest.raises(wire.WireError) as info:
        truncated.decode_rgb()
    assert info.value.reason == "image"


def _fields(message: wire.Message) -> dict[str, Any]:
    return {name: getattr(message, name) for name in message.SPEC}


def test_local_construction_is_checked_too() -> None:
    with pytest.raises(wire.WireError) as info:
        wire.MapCorrection(rover_id="r", stamp_s=1.0, map_T_odom=np.diag([2.0, 1, 1, 1]))
    assert info.value.reason == "range"
    with pytest.raises(wire.WireError) as info:
        wire.MapUpdate(rover_id="r", seq=True, stamp_s=1.0, cells_updated=0, cells_stm=0,
                       cells_ltm=0, fused_wall_s=0.0)
    assert info.value.reason == "type"
    with pytest.raises(wire.WireError) as info:
        wire.Frame(**{**_fields(_frame(with_classes=False)), "class_names": ("a",)})
    assert info.value.reason == "fields"
    with pytest.raises(wire.WireError) as info:
        wire.TileEmbeddings.build(rover_id="r", seq=0, stamp_s=0.0, model_id="m",
                                  layout=_layout(), embeddings=np.ones((9, 8)), encoder_id="e",
                                  encode_ms=0.0)
    assert info.value.reason == "shape"
    with pytest.raises(wire.WireError) as info:
        wire.ScoreRequest.build(np.ones(4), region_m=(1.0, 0.0, 0.0, 1.0))
    assert info.value.reason == "range"


def test_encode_refuses_oversized(monkeypatch: pytest.MonkeyPatch) -> None:
    message = SAMPLES[5]
    assert isinstance(message, wire.MapUpdate)
    monkeypatch.setattr(wire.MapUpdate, "MAX_BYTES", 10)
    with pytest.raises(wire.WireError) as info:
        wire.encode(message)
    assert info.value.reason == "too_large"


def test_floats_accept_integers_from_other_writers() -> None:
    raw = _raw(SAMPLES[5])
    raw["stamp_s"] = 3
    assert wire.decode(_pack(raw), wire.MapUpdate).stamp_s == 3.0


# --------------------------------------------------------------------------- refusals by reason


def test_wrong_message_type_and_version() -> None:
    payload = wire.encode(SAMPLES[5])
    assert _refused(payload, wire.MapCorrection).reason == "message_type"
    current = wire.SCHEMA_VERSION
    for version in (0, current - 1, current + 1, str(current), float(current), True, None,
                    [current]):
        raw = _raw(SAMPLES[5])
        raw["v"] = version
        assert _refused(_pack(raw), wire.MapUpdate).reason == "schema_version", version
    raw = _raw(SAMPLES[5])
    del raw["v"]
    assert _refused(_pack(raw), wire.MapUpdate).reason == "schema_version"
    raw = _raw(SAMPLES[5])
    del raw["type"]
    assert _refused(_pack(raw), wire.MapUpdate).reason == "message_type"


@pytest.mark.parametrize("message", SAMPLES, ids=lambda m: type(m).__name__)
def test_extra_and_missing_fields(message: wire.Message) -> None:
    raw = _raw(message)
    raw["extra"] = 1
    assert _refused(_pack(raw), type(message)).reason == "fields"
    for name in message.SPEC:
        raw = _raw(message)
        del raw[name]
        assert _refused(_pack(raw), type(message)).reason == "fields"


def test_nested_records_have_exact_fields() -> None:
    raw = _raw(SAMPLES[12])
    raw["targets"][0]["bonus"] = 1
    assert _refused(_pack(raw), wire.ScoreReply).reason == "fields"
    raw = _raw(SAMPLES[0])
    del raw["intrinsics"]["distortion"]
    assert _refused(_pack(raw), wire.Frame).reason == "fields"


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_floats(value: float) -> None:
    for message, name in ((SAMPLES[5], "stamp_s"), (SAMPLES[0], "depth_units_per_m"),
                          (SAMPLES[12], "map_stamp_s")):
        raw = _raw(message)
        raw[name] = value
        assert _refused(_pack(raw), type(message)).reason == "range"
    raw = _raw(SAMPLES[3])
    raw["map_T_odom"][3] = value
    assert _refused(_pack(raw), wire.MapCorrection).reason == "range"
    raw = _raw(SAMPLES[2])
    vectors = np.frombuffer(raw["embeddings"], "<f2").copy()
    vectors[4] = value
    raw["embeddings"] = vectors.tobytes()
    assert _refused(_pack(raw), wire.TileEmbeddings).reason == "range"


def test_nan_in_heatmap_is_unobserved_but_inf_is_refused() -> None:
    raw = _raw(SAMPLES[12])
    values = np.frombuffer(raw["heatmap"]["values"], "<f4").copy()
    assert np.isnan(values).sum() == 1
    values[0] = np.inf
    raw["heatmap"]["values"] = values.tobytes()
    assert _refused(_pack(raw), wire.ScoreReply).reason == "range"


def test_shapes_and_lying_lengths() -> None:
    raw = _raw(SAMPLES[2])
    raw["embeddings"] = raw["embeddings"][:-2]
    assert _refused(_pack(raw), wire.TileEmbeddings).reason == "shape"
    raw = _raw(SAMPLES[2])
    raw["dim"] = 9
    assert _refused(_pack(raw), wire.TileEmbeddings).reason == "shape"
    raw = _raw(SAMPLES[8])
    raw["count"] = 2
    assert _refused(_pack(raw), wire.TextEmbeddingReply).reason == "shape"
    raw = _raw(SAMPLES[12])
    raw["heatmap"]["width"] = 5
    assert _refused(_pack(raw), wire.ScoreReply).reason == "shape"
    raw = _raw(SAMPLES[3])
    raw["map_T_odom"] = raw["map_T_odom"][:12]
    assert _refused(_pack(raw), wire.MapCorrection).reason == "shape"
    raw = _raw(SAMPLES[0])
    raw["intrinsics"]["height"] = 25  # the images say 24
    assert _refused(_pack(raw), wire.Frame).reason == "image"
    # msgpack headers that claim more than the payload holds
    payload = wire.encode(SAMPLES[5])
    for lie in (b"\xdd\xff\xff\xff\xff", b"\xdf\x00\x00\x10\x00", b"\xc6\x7f\xff\xff\xff\x00",
                b"\xdb\x00\x01\x00\x00abc", payload[:1] + b"\xff" + payload[2:]):
        assert _refused(lie, wire.MapUpdate).reason in ("msgpack", "fields", "type"), lie


def test_a_trajectory_must_be_a_path_of_rigid_poses() -> None:
    good = next(m for m in SAMPLES if isinstance(m, wire.TrajectoryCorrection))
    assert isinstance(good, wire.TrajectoryCorrection)
    np.testing.assert_array_equal(good.stamps_array(), [1.0, 2.0, 2.5])
    np.testing.assert_array_equal(good.poses_array()[1], np.asarray(_pose()).reshape(4, 4))
    raw = _raw(good)
    raw["stamps_s"] = raw["stamps_s"][:-8]
    assert _refused(_pack(raw), wire.TrajectoryCorrection).reason == "shape"
    raw = _raw(good)
    raw["map_T_odom"] = raw["map_T_odom"][:-3]
    assert _refused(_pack(raw), wire.TrajectoryCorrection).reason == "shape"
    for stamps in ([1.0, 1.0, 2.5], [2.0, 1.0, 2.5], [1.0, float("nan"), 2.5], [-1.0, 1.0, 2.0]):
        raw = _raw(good)
        raw["stamps_s"] = np.asarray(stamps, "<f8").tobytes()
        assert _refused(_pack(raw), wire.TrajectoryCorrection).reason == "range", stamps
    sheared = np.eye(4)
    sheared[0, 1] = 0.5
    raw = _raw(good)
    raw["map_T_odom"] = np.stack([np.eye(4), sheared, np.eye(4)]).astype("<f8").tobytes()
    assert _refused(_pack(raw), wire.TrajectoryCorrection).reason == "range"
    raw = _raw(good)
    raw["stamps_s"], raw["map_T_odom"] = b"", b""
    assert _refused(_pack(raw), wire.TrajectoryCorrection).reason == "shape"


def test_five_byte_length_bomb_is_refused() -> None:
    for bomb in (b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff",
                 b"\xdb\xff\xff\xff\xff"):
        for message_type in wire.MESSAGE_TYPES.values():
            assert _refused(bomb, message_type).reason == "msgpack"


def test_oversized_payload_refused_before_decoding() -> None:
    limit = wire.MapUpdate.MAX_BYTES
    assert _refused(b"\x00" * (limit + 1), wire.MapUpdate).reason == "too_large"


def test_element_budget_bounds_amplification() -> None:
    # 64 arrays of 64 empty maps: 4160 elements from about 4 KiB, well past the budget of 256
    raw = {"v": wire.SCHEMA_VERSION, "type": "map_update", "junk": [[{}] * 64] * 64}
    assert _refused(_pack(raw), wire.MapUpdate).reason == "too_large"


def test_deep_nesting_and_ext_types() -> None:
    assert _refused(b"\x91" * 5000 + b"\xc0", wire.MapStats).reason == "msgpack"
    nested: Any = "x"
    for _ in range(200):
        nested = [nested]
    raw = _raw(SAMPLES[0])
    raw["class_names"] = nested
    assert _refused(_pack(raw), wire.Frame).reason in ("type", "range")
    raw = _raw(SAMPLES[5])
    for ext in (msgpack.ExtType(5, b"abc"), msgpack.Timestamp(1, 2)):
        raw["stamp_s"] = ext
        assert _refused(_pack(raw), wire.MapUpdate).reason == "msgpack"
    assert _refused(b"\x81\xc7\x00\x05\x01", wire.MapUpdate).reason == "msgpack"  # 0-byte ext key


def test_non_map_and_junk_tops() -> None:
    for junk in (b"", b"\xc1", _pack([1, 2]), _pack("frame"), _pack(None), _pack({1: 2}),
                 wire.encode(SAMPLES[5]) + b"\x00", "text", None, 5):
        _refused(junk, wire.MapUpdate)


@pytest.mark.parametrize("rover_id", ["", "a/b", "*", "$x", "a#", "q?", "@r", "é", "a b",
                                      "x" * 65, "r\n", 5, None])
def test_bad_rover_ids(rover_id: Any) -> None:
    with pytest.raises(wire.WireError) as info:
        wire.validate_rover_id(rover_id)
    assert info.value.reason in ("rover_id", "type")
    raw = _raw(SAMPLES[0])
    raw["rover_id"] = rover_id
    assert _refused(_pack(raw), wire.Frame).reason in ("rover_id", "type")
    if rover_id != wire.ANY:  # the wildcard is allowed in keys, for subscribers
        with pytest.raises(wire.WireError):
            wire.Keys().frame(rover_id)


# ----------------------------------------------------------------------------------- fuzzing

_SCALARS = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1)
            | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12)
            | st.binary(max_size=24))
_VALUES = st.recursive(_SCALARS, lambda inner: st.lists(inner, max_size=5)
                       | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=12)
_TYPES = list(wire.MESSAGE_TYPES.values())


@FUZZ
@given(payload=st.binary(max_size=300), index=st.integers(0, len(_TYPES) - 1))
def test_random_bytes_never_escape(payload: bytes, index: int) -> None:
    _decodes_or_refuses(payload, _TYPES[index])


@FUZZ
@given(data=st.data())
def test_truncated_messages_are_refused(data: st.DataObject) -> None:
    expected, payload = data.draw(st.sampled_from(PAYLOADS))
    cut = data.draw(st.integers(0, len(payload) - 1))
    _refused(payload[:cut], expected)


@FUZZ
@given(data=st.data())
def test_mutated_fields_never_escape(data: st.DataObject) -> None:
    message = data.draw(st.sampled_from(SAMPLES))
    raw = _raw(message)
    target = raw
    names = [n for n in raw if n not in ("v", "type")]
    if names and data.draw(st.booleans()):  # sometimes one level down
        inner = raw[data.draw(st.sampled_from(names))]
        if isinstance(inner, dict) and inner:
            target = inner
        elif isinstance(inner, list) and inner and isinstance(inner[0], dict):
            target = inner[0]
    key = data.draw(st.sampled_from(sorted(target)) | st.text(max_size=6))
    action = data.draw(st.sampled_from(("replace", "delete")))
    if action == "delete":
        target.pop(key, None)
    else:
        target[key] = data.draw(_VALUES)
    _decodes_or_refuses(_pack(raw), type(message))


@FUZZ
@given(data=st.data())
def test_flipped_bytes_never_escape(data: st.DataObject) -> None:
    expected, payload = data.draw(st.sampled_from(PAYLOADS))
    mutated = bytearray(payload)
    for _ in range(data.draw(st.integers(1, 4))):
        mutated[data.draw(st.integers(0, len(mutated) - 1))] = data.draw(st.integers(0, 255))
    _decodes_or_refuses(bytes(mutated), expected)


@FUZZ
@given(value=_VALUES)
def test_random_documents_never_escape(value: Any) -> None:
    for expected in _TYPES:
        document = value if not isinstance(value, dict) else {
            "v": wire.SCHEMA_VERSION, "type": expected.TYPE, **value}
        _decodes_or_refuses(_pack(document), expected)


@FUZZ
@given(rover_id=st.text(max_size=70))
def test_rover_id_property(rover_id: str) -> None:
    valid = (1 <= len(rover_id) <= 64
             and all(c.isascii() and (c.isalnum() or c in "_-") for c in rover_id))
    try:
        assert wire.validate_rover_id(rover_id) == rover_id
        accepted = True
    except wire.WireError as exc:
        assert exc.reason == "rover_id"
        accepted = False
    assert accepted == valid


# -------------------------------------------------------------------------------------- keys


def test_keys() -> None:
    keys = wire.Keys()
    assert keys.frame("r1") == "crossmaps/rover/r1/frame"
    assert keys.tiles("r1") == "crossmaps/rover/r1/tiles"
    assert keys.correction("r1") == "crossmaps/rover/r1/correction"
    assert keys.rover_alive("r1") == "crossmaps/rover/r1/alive"
    assert keys.trajectory("r1") == "crossmaps/rover/r1/trajectory"
    assert keys.frame(wire.ANY) == "crossmaps/rover/*/frame"
    assert keys.map_update() == "crossmaps/map/update"
    assert keys.map_stats() == "crossmaps/map/stats"
    assert keys.map_score() == "crossmaps/map/score"
    assert keys.map_confidence() == "crossmaps/map/confidence"
    assert keys.encoder_text() == "crossmaps/encoder/text"
    assert keys.encoder_alive("gpu-0") == "crossmaps/encoder/gpu-0/alive"
    assert keys.mapper_alive() == "crossmaps/mapper/alive"
    assert keys.query() == "crossmaps/query"
    site = wire.Keys("site-a/fleet.2")
    assert site.tiles("r9") == "site-a/fleet.2/rover/r9/tiles"
    for kind in (site.frame, site.tiles, site.correction, site.rover_alive, site.trajectory):
        assert site.rover_id_from_key(kind("r9")) == "r9"
    assert wire.rover_id_from_key("crossmaps/rover/abc_1/frame") == "abc_1"


@pytest.mark.parametrize("key", ["crossmaps/rover/r1", "crossmaps/rover/r1/frame/x",
                                 "crossmaps/rover/*/frame", "crossmaps/rover/a$b/frame",
                                 "crossmaps/rover/r1/other", "other/rover/r1/frame",
                                 "crossmaps/map/update", ""])
def test_rover_id_from_bad_keys(key: str) -> None:
    with pytest.raises(wire.WireError) as info:
        wire.rover_id_from_key(key)
    assert info.value.reason == "key"


@pytest.mark.parametrize("prefix", ["", "/crossmaps", "crossmaps/", "a//b", "a/*", "a/**",
                                    "a$", "x?y"])
def test_bad_prefixes(prefix: str) -> None:
    with pytest.raises(wire.WireError) as info:
        wire.Keys(prefix)
    assert info.value.reason == "key"


def test_encoding_string() -> None:
    version = wire.SCHEMA_VERSION
    assert wire.encoding_of(wire.Frame) == f"application/msgpack;crossmaps.frame.v{version}"


def test_drop_counter_is_thread_safe() -> None:
    counter = wire.DropCounter()

    def work() -> None:
        for i in range(2000):
            counter.add("msgpack" if i % 2 else "range")
        counter.record(wire.WireError("image", "x"))

    threads = [threading.Thread(target=work) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert counter.snapshot() == {"msgpack": 4000, "range": 4000, "image": 4}
    assert counter.total() == 8004


def test_wire_and_sources_do_not_import_torch() -> None:
    code = ("import sys\n"
            "import crossmaps.shared.wire\n"
            "import crossmaps.services.bridge.sources as s\n"
            "import crossmaps.services.bridge.sources.tum\n"
            "import crossmaps.services.bridge.sources.rosbag\n"
            "import crossmaps.services.bridge.sources.sim\n"
            "try:\n"
            "    s.open_source('sim:small-clean').close()\n"
            "except s.SourceError:\n"
            "    pass  # the simulator is optional here\n"
            "assert 'torch' not in sys.modules, 'torch imported'\n"
            "print('ok')\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


def test_float32_packed_floats_decode() -> None:
    # Writers in other languages may pack floats as float32 (0xca); they must decode the same.
    raw = _raw(SAMPLES[5])
    body = _pack({k: v for k, v in raw.items() if k != "latency_ms"})
    count = body[0] & 0x0F
    payload = bytes([0x80 | (count + 1)]) + body[1:] + _pack("latency_ms") + b"\xca" + struct.pack(
        ">f", 85.5)
    assert wire.decode(payload, wire.MapUpdate).latency_ms == 85.5


def test_bench_codec_reports_figures() -> None:
    figures = wire.bench_codec(width=64, height=48, repeats=1)
    assert figures["payload_bytes"] > 0 and figures["width"] == 64
    assert all(figures[k] > 0 for k in ("encode_images_ms", "encode_ms", "decode_ms",
                                         "decode_rgb_ms", "decode_depth_ms"))


DIRECTED = next(m for m in SAMPLES if isinstance(m, wire.ScoreReply) and m.directions)
"""The sample score reply that carries its targets' directions."""


def test_target_directions_must_be_one_per_target_and_finite() -> None:
    raw = _raw(DIRECTED)
    raw["targets"] = raw["targets"][:1]
    assert _refused(_pack(raw), wire.ScoreReply).reason == "shape"
    raw = _raw(DIRECTED)
    raw["directions"]["values"] = raw["directions"]["values"][:-1]
    assert _refused(_pack(raw), wire.ScoreReply).reason == "shape"
    raw = _raw(DIRECTED)
    raw["directions"]["values"] = np.full(32, np.inf, "<f2").tobytes()
    assert _refused(_pack(raw), wire.ScoreReply).reason == "range"
    vectors = wire.decode(wire.encode(DIRECTED), wire.ScoreReply).directions.array()
    assert vectors.shape == (2, 16) and vectors.dtype == np.float32
