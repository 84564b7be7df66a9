"""The wire's declarations (pydantic v2): the bytes on the wire are the ones older peers send and
expect, the declaration rules hold, and construction takes what the code passes.

tests/test_wire.py has the round trips and the refusals by reason; this file pins the encoding
byte for byte and covers what the move to pydantic could have changed.
"""

from __future__ import annotations

import hashlib
import zlib
from typing import Annotated, ClassVar

import msgpack
import numpy as np
import pytest

from crossmaps.shared import wire
from crossmaps.shared.config import TileScale
from crossmaps.shared.geometry import Intrinsics
from crossmaps.shared.tiles import TileLayout


def _png16_header(width: int, height: int) -> bytes:
    """The signature and IHDR chunk of a 16-bit grey PNG: all a message checks before decoding."""
    ihdr = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([16, 0, 0, 0, 0])
    return (b"\x89PNG\r\n\x1a\n" + len(ihdr).to_bytes(4, "big") + b"IHDR" + ihdr
            + zlib.crc32(b"IHDR" + ihdr).to_bytes(4, "big"))


def _jpeg_header(width: int, height: int) -> bytes:
    """Start of image, a baseline start-of-frame segment of width x height, end of image."""
    sof = (bytes([8]) + height.to_bytes(2, "big") + width.to_bytes(2, "big")
           + bytes([3, 1, 0x22, 0, 2, 0x11, 1, 3, 0x11, 1]))
    return b"\xff\xd8\xff\xc0" + (len(sof) + 2).to_bytes(2, "big") + sof + b"\xff\xd9"


def golden_messages() -> list[wire.Message]:
    """Messages built from fixed values only (no codec, no random numbers), so that their
    encodings can be pinned: every type, optional parts present and absent, integers where
    floats belong (other writers send them), limits."""
    pose = (0.0, -1.0, 0.0, 0.5, 1.0, 0.0, 0.0, -1.25, 0.0, 0.0, 1.0, 0.3, 0.0, 0.0, 0.0, 1.0)
    layout = TileLayout(8, 6, (TileScale("coarse", 1, 1, 0.6), TileScale("fine", 2, 1, 1.0)))
    one_f32, nan_f32 = bytes([0, 0, 128, 63]), bytes([0, 0, 192, 127])
    spec = wire.ViewSpec(texts=("a chair",), memory="fused", top_k=3, region_m=(0, 0, 2, 1),
                         intent="inspect", min_interval_s=1, lease_s=600)
    return [
        wire.Frame(rover_id="rover-1", seq=7, stamp_s=1305031102.175304,
                   intrinsics=Intrinsics(30.0, 31.0, 3.5, 2.5, 8, 6, (0.1, -0.2, 0.0, 0.0, 0.01)),
                   depth_units_per_m=5000.0, odom_T_camera=pose, rgb_jpeg=_jpeg_header(8, 6),
                   depth_png=_png16_header(8, 6), class_png=_png16_header(8, 6),
                   class_names=("floor", "chair"), stream_id=2**62 + 7),
        wire.Frame(rover_id="r", seq=0, stamp_s=0, intrinsics=Intrinsics(5, 5, 4, 3, 8, 6),
                   depth_units_per_m=1000, odom_T_camera=pose, rgb_jpeg=_jpeg_header(8, 6),
                   depth_png=_png16_header(8, 6)),
        wire.TileEmbeddings(rover_id="r_2", seq=7, stamp_s=12.5, model_id="ViT-B-32/openai",
                            dim=2, layout=layout, embeddings=bytes(range(12)), encoder_id="enc-0",
                            encode_ms=12.5, stream_id=3),
        wire.MapCorrection(rover_id="r1", stamp_s=3.0, map_T_odom=pose, applies_from_s=2.5),
        wire.MapCorrection(rover_id="r1", stamp_s=3, map_T_odom=pose),
        wire.MapUpdate(rover_id="r1", seq=3, stamp_s=3.0, cells_updated=10, cells_stm=100,
                       cells_ltm=4, fused_wall_s=1.7e9, latency_ms=-85.5),
        wire.MapUpdate(rover_id="r1", seq=2**63 - 1, stamp_s=0.0, cells_updated=0, cells_stm=0,
                       cells_ltm=0, fused_wall_s=1e11),
        wire.TextEmbeddingRequest(texts=("a chair", "une chaise rouge \u2713", "x" * 300)),
        wire.TextEmbeddingReply(model_id="minilm", dim=2, dtype="float16", count=2,
                                embeddings=bytes([0, 60, 0, 188, 0, 56, 0, 0])),
        wire.TextEmbeddingReply(model_id="minilm", dim=1, dtype="float32", count=1,
                                embeddings=one_f32),
        wire.ScoreRequest(text_embedding=one_f32 + bytes(4), dim=2, memory="ltm", top_k=3,
                          region_m=(-1.0, -2.0, 3.0, 4.0), include_heatmap=True,
                          heatmap_grid=wire.HeatmapGrid(origin_m=(-1, -2), cell_m=0.5, width=8,
                                                        height=12)),
        wire.ScoreRequest(text_embedding=one_f32, dim=1, memory="fused", top_k=100,
                          region_m=None, include_heatmap=False),
        wire.TextQueryRequest("a chair"),
        wire.TextQueryRequest("une chaise \u2713", memory="stm", top_k=1,
                              region_m=(-1.0, -2.0, 3.0, 4.0), include_heatmap=True,
                              heatmap_grid=wire.HeatmapGrid(origin_m=(0.0, 0.0), cell_m=0.1,
                                                            width=256, height=256)),
        wire.ScoreReply(memory="fused",
                        targets=(wire.Target(1.0, 2.0, 0.31, 0.8, "ltm", 0.75),
                                 wire.Target(-1, 0.5, -0.2, 0, "stm", 0)),
                        heatmap=wire.Heatmap(origin_m=(-0.5, -0.5), resolution_m=0.1, width=2,
                                             height=1, values=one_f32 + nan_f32),
                        cells_scored=12, map_stamp_s=99.0, found=True),
        wire.ScoreReply(memory="stm", targets=(), heatmap=None, cells_scored=0, map_stamp_s=None,
                        found=False),
        wire.MapStatsRequest(),
        wire.MapStats(extent_m=(-1.0, -1.0, 4.0, 3.0), cells={"stm": 120, "ltm": 7},
                      rovers=(wire.RoverStats("r1", 10, 5.0),
                              wire.RoverStats("r2", 0, None, placed=False, submaps=3)),
                      last_update_s=1.7e9, model_id="minilm", dim=384),
        wire.MapStats(extent_m=None, cells={}, rovers=(), last_update_s=None, model_id=None,
                      dim=None),
        wire.HealthRequest(),
        wire.ServiceHealth(service="mapper", instance_id="mapper", uptime_s=12.5, rss_mb=310.2,
                           counters={"frames_fused": 40, "drop.msgpack": 2}),
        wire.RoverPosesRequest(max_points=500),
        wire.RoverPoses(rovers=(wire.RoverTrack.build(
            rover_id="r1", stamp_s=3.5, x_m=1.0, y_m=-2.0, yaw_rad=0.5,
            points_m=np.array([[0.0, 0.0], [1.0, -2.0]])),)),
        wire.RoverPoses(rovers=()),
        wire.LandmarksRequest(),
        wire.Landmarks(cells=2, confidence=wire.Heatmap(origin_m=(-0.5, -0.5), resolution_m=0.1,
                                                          width=2, height=1,
                                                          values=one_f32 + nan_f32)),
        wire.Landmarks(cells=0, confidence=None),
        wire.TrajectoryCorrection.build(rover_id="r1", stamp_s=3.0, stamps_s=[1.0, 2.5],
                                        map_T_odom=[np.eye(4), np.asarray(pose).reshape(4, 4)]),
        wire.ViewRequest(op="create", view_id="v-1", spec=spec, text_embeddings=one_f32 * 2,
                         dim=2),
        wire.ViewReply(views=(wire.ViewInfo(view_id="v-1", spec=spec, expires_in_s=60,
                                            seq=3),)),
        wire.ViewAnswer(view_id="v-1", seq=3, stamp_s=12.5, answers=(wire.TextAnswer(
            text="a chair", targets=(wire.Target(1.0, 2.0, 0.31, 0.8, "ltm", 0.75),)),),
            explore=(wire.ExploreTarget(x_m=-1.0, y_m=0.5, reason="frontier", priority=16,
                                        cells=16),), changed_wall_s=1.7e9,
            answered_wall_s=1.7e9 + 0.25),
        wire.ConfidenceRequest(memory="fused"),
        wire.ConfidenceGrid(memory="stm", cells=1, confidence=wire.Heatmap(
            origin_m=(-0.5, -0.5), resolution_m=0.1, width=2, height=1,
            values=one_f32 + nan_f32)),
        wire.ShardScoreRequest(request_id="q-1", phase="answer", text_embedding=one_f32 * 2,
                               dim=2, memory="fused", top_k=3, region_m=(0, 0, 2, 1),
                               include_heatmap=True, backgrounds=(0.25, -0.5)),
        wire.ShardBackground(shard_id="a", request_id="q-1", cells=(4, 2), sample_counts=(2, 1),
                             cosines=one_f32 * 3, quantile=0.5, contrast_cells=100000,
                             extent_m=(0, 0, 2, 1), map_stamp_s=12.5),
        wire.ShardCandidates(shard_id="a", request_id="q-1", count=1,
                             cells=bytes([1] + [0] * 7 + [254] + [255] * 7), rank=one_f32,
                             heat=one_f32, confidence=one_f32, heatmap=wire.Heatmap(
                                 origin_m=(-0.5, -0.5), resolution_m=0.1, width=2, height=1,
                                 values=one_f32 + nan_f32), cells_scored=4, resolution_m=0.1,
                             target_separation_m=0.5, map_stamp_s=None),
    ]


GOLDEN_SHA256 = [
    # Wire version 4, byte for byte: a change here is a change older peers would not read, and
    # needs a SCHEMA_VERSION of its own. Version 4 added the requests' heatmap_grid and the
    # confidence grids' messages (version 3's digests are in this file at 415f1f4, version
    # 2's at 5f033fd, version 1's at 6d52ab2).
    "cd81db829717a134f4b63fcf230fef8968fdec2f668ef08e31c38f44973334dd",  # frame
    "6e0b707892681ec857304cd50e8e6ff011af96c10cfab16d7b70bae3ee7970e4",  # frame
    "06095cb6641029c222cafac6f75966b393a29edd8704ef1b5f3b398493ca780c",  # tile_embeddings
    "0b9e80b1c450b3167c5807b7c16dffd6ec604b9b7b578a4ce293e6b2c62b21a5",  # map_correction
    "1b7d5918617439848871b3f5aa1c67996901a4bacef6db7b50835bd428c4d6bf",  # map_correction
    "27df8679f17b1ffe238c311b9b70c67444184f94dee194a3cbe8739ef06e1431",  # map_update
    "7e557ed0cd65caf25e00a0594427c565118b1e2864145d155dfe437b14fe5e7b",  # map_update
    "d325bbc742196b4b807e0b968344eb0d12b9b90e174d3663efdbb840a7901a25",  # text_embedding_request
    "5731c2fa35f42d8ea5d6ef62f24c91ded7880803d114a4e21be73d00cdf05619",  # text_embedding_reply
    "cb378c18059c3be3d4a75125f1153e0a0ba3ed08e12f7a51ad1a0c06e5f0cf85",  # text_embedding_reply
    "59d2df764d8693e58f690a8146d7c923b4c34714ac6c3acf0891efc1ab368df1",  # score_request
    "67b66714d3c49a13e7c87225ec2e4b5b6cd54f3ee832a03b7b5cc43ee0f9e17f",  # score_request
    "f75a72becaf49a862f38b83ba0bf4bfe8a7b61cf959ae2572d1b302d60fa6976",  # text_query_request
    "49dc4945905976667c45eb4298976baec2520e8ecc7579d55a6a0e160a317d04",  # text_query_request
    "2c940eb96205201a82a2760af0e646d5c01b9db5e1cf48b7567e9fc0a1223706",  # score_reply
    "fed42478baef9f9a926d9cf7b486dd8210c0cba4e571884da5d2308ad3c19e43",  # score_reply
    "0d2251a07ac93cc4ecb4fae2174765548e8ed8ffab08185f5d28d402c0c6b479",  # map_stats_request
    "77ce5faa84eb75ec31de7bafc4d9d6778256d450b8e027245f00c74e5e4a9e29",  # map_stats
    "9fbffa5fab6e8919a23fdc2a68cff675315155ca7a3fe8f0c4d2cb1ad71f2391",  # map_stats
    "d92d3053699e7f41393b4fdd382d151e92b63bb7a2884902d9ef307cfbae4cc4",  # health_request
    "b5dc37d359c973e76d2c3007a03a85ec8cd224ef3fcca499e216848fdc210be1",  # service_health
    "4dd61167461df58dff26cfcc1a06968bf25801699173c9de095ee0c856395e44",  # rover_poses_request
    "9d77e7c695209677c4b91b69a7f05b2b467512be0397d6575f8611a10e4cc8ed",  # rover_poses
    "84f8e624c6231e84f8001e98aa6b9d0446aef66ad1084c0f16162e7d79ac7cca",  # rover_poses
    "56f0c3d7acb178105278f8eefa578bf79b7ac2d6add7248b21901007888b0cda",  # landmarks_request
    "511ab3181ad30f38938f1f2e9c0837ba958fa6430a476f6f8649774e557a3a9b",  # landmarks
    "208c37367cff8adad6cd28e05fdc715eafe51c019e76f6906c6761f3d1a09d70",  # landmarks
    "f7b10e294afe1cb869bfc282b7e262dc95d2a227a9398e1711aa7cac2e33db14",  # trajectory_correction
    "18e28ae645b0db2b028964451db259b25a04eaf0ed95b390d77466a2e8b7f2b3",  # view_request
    "452da8ec2130f7c6d5a9727e700d4de75adfe79e65e0fe650438766563d414fc",  # view_reply
    "3319fa3450f23de1e1a72f8f8d07367fc0523da88f1000b4d396c0bfd3bca593",  # view_answer
    "a509eaaa9474ff5344d9c0388a686058d0fe61d698781cdd71945afecd8e6459",  # confidence_request
    "8d240857891396d0e44923e4e9234064d3d1b800f57ef1a633bd0b89421003fd",  # confidence_grid
    # Added in version 4 (new types, no older peer sends them): the mapper shards' questions.
    "0c1af7828526db5c3c6d717658a910b9f35f9f1bc655a75b80b735ed39065341",  # shard_score_request
    "2c2f06d57c6b019e264e4438fe442e0ebf0c43295dede9e95ee86024b3478652",  # shard_background
    "593bf75013f47f5dd7ee94e219f0bfc82ef7f55fbff63485b7345a6adaa47f47",  # shard_candidates
]


def test_the_bytes_on_the_wire_are_those_of_older_peers() -> None:
    messages = golden_messages()
    assert {type(m) for m in messages} == set(wire.MESSAGE_TYPES.values())
    digests = [hashlib.sha256(wire.encode(m)).hexdigest() for m in messages]
    changed = [m.TYPE for m, got, want in zip(messages, digests, GOLDEN_SHA256, strict=True)
               if got != want]
    assert not changed, f"the encoding of {changed} changed: older peers would not read it"
    for message in messages:
        assert wire.decode(wire.encode(message), type(message)) == message


def test_construction_takes_what_the_code_passes() -> None:
    """numpy scalars and arrays, integers for floats, lists for tuples: the same message."""
    plain = wire.MapUpdate(rover_id="r1", seq=3, stamp_s=2.0, cells_updated=1, cells_stm=2,
                           cells_ltm=3, fused_wall_s=4.5, latency_ms=None)
    numpy = wire.MapUpdate(rover_id="r1", seq=np.int64(3), stamp_s=np.float32(2.0),
                           cells_updated=np.uint8(1), cells_stm=np.int32(2), cells_ltm=3,
                           fused_wall_s=np.float64(4.5))
    assert numpy == plain and type(numpy.seq) is int and type(numpy.stamp_s) is float
    request = wire.TextQueryRequest("a", region_m=np.array([0, 0, 1, 1.5]),
                                    include_heatmap=np.bool_(True), top_k=np.int16(2))
    assert request.region_m == (0.0, 0.0, 1.0, 1.5) and request.include_heatmap is True
    assert wire.MapCorrection(rover_id="r", stamp_s=1, map_T_odom=np.eye(4)).map_T_odom == \
        tuple(np.eye(4).reshape(-1).tolist())
    frame_like = wire.Heatmap(origin_m=[0, 0], resolution_m=1, width=1, height=1,
                              values=bytearray(4))
    assert frame_like.origin_m == (0.0, 0.0) and type(frame_like.values) is bytes


@pytest.mark.parametrize(("fields", "reason"), [
    ({"seq": np.bool_(True)}, "type"),
    ({"seq": 3.0}, "type"),
    ({"seq": "3"}, "type"),
    ({"stamp_s": True}, "type"),
    ({"stamp_s": np.bool_(False)}, "type"),
    ({"stamp_s": "1.0"}, "type"),
    ({"stamp_s": -1.0}, "range"),
    ({"stamp_s": float("nan")}, "range"),
    ({"rover_id": "a b"}, "rover_id"),
    ({"rover_id": b"r1"}, "type"),
])
def test_strict_types_on_construction(fields: dict, reason: str) -> None:
    base = {"rover_id": "r1", "seq": 3, "stamp_s": 2.0, "cells_updated": 1, "cells_stm": 2,
            "cells_ltm": 3, "fused_wall_s": 4.5}
    with pytest.raises(wire.WireError) as info:
        wire.MapUpdate(**{**base, **fields})
    assert info.value.reason == reason


def test_wrong_arguments_are_the_caller_s_bug() -> None:
    """As with any dataclass: a TypeError, not a refused message."""
    with pytest.raises(TypeError):
        wire.Target(1.0, 2.0, 0.5, 0.5)
    with pytest.raises(TypeError):
        wire.Target(1.0, 2.0, 0.5, 0.5, "ltm", 0.5, "extra")
    with pytest.raises(TypeError):
        wire.MapStatsRequest(extra=1)
    with pytest.raises(wire.WireError) as info:  # a nested record given as a map is data
        wire.ScoreReply(memory="ltm", targets=({"x_m": 1.0},), heatmap=None, cells_scored=0,
                        map_stamp_s=None, found=False)
    assert info.value.reason == "fields"


def test_messages_are_frozen_dataclasses() -> None:
    import dataclasses

    message = wire.TextQueryRequest("a chair")
    with pytest.raises(dataclasses.FrozenInstanceError):
        message.text = "a table"  # type: ignore[misc]
    assert [f.name for f in dataclasses.fields(message)] == list(message.SPEC)
    assert dataclasses.replace(message, top_k=3) == wire.TextQueryRequest("a chair", top_k=3)
    with pytest.raises(wire.WireError):
        dataclasses.replace(message, top_k=0)
    assert hash(message) == hash(wire.TextQueryRequest("a chair"))


@wire._record
class Place(wire._Record):
    """A nested record with a default (a record, not a message: it is registered nowhere)."""

    x_m: wire.Coord
    label: Annotated[str, wire.Chars(1, 8)] | None = None


def test_a_default_never_fills_in_for_a_field_a_payload_left_out() -> None:
    @wire._record
    class PlacesTest(wire.Message):
        TYPE: ClassVar[str] = "places_test"
        places: Annotated[tuple[Place, ...], wire.Items(0, 4)]
        note: Annotated[str, wire.Chars(0, 8)] = ""

    try:
        message = PlacesTest(places=(Place(1.0), Place(2.0, "door")))
        assert message.places[0].label is None and message.note == ""
        assert wire.decode(wire.encode(message), PlacesTest) == message
        raw = msgpack.unpackb(wire.encode(message))
        for incomplete in ({**raw, "places": [{"x_m": 1.0}]},
                           {key: value for key, value in raw.items() if key != "note"}):
            with pytest.raises(wire.WireError) as info:
                wire.decode(msgpack.packb(incomplete), PlacesTest)
            assert info.value.reason == "fields"
    finally:
        del wire.MESSAGE_TYPES["places_test"]


def test_declaration_rules() -> None:
    with pytest.raises(TypeError, match="envelope"):
        @wire._record
        class Enveloped(wire.Message):
            TYPE: ClassVar[str] = "enveloped_test"
            type: Annotated[str, wire.Chars(1, 8)]

    with pytest.raises(TypeError, match="twice"):
        @wire._record
        class Again(wire.Message):
            TYPE: ClassVar[str] = "frame"

    assert "enveloped_test" not in wire.MESSAGE_TYPES


def test_http_schemas_share_the_wire_s_declarations() -> None:
    """The HTTP API's JSON Schema says what the wire checks (services/query/schemas.py)."""
    from crossmaps.services.query.schemas import MapResponse, QueryResponse

    targets = QueryResponse.model_json_schema()["$defs"]["Target"]["properties"]
    assert targets["confidence"] == {"type": "number", "minimum": 0.0, "maximum": 1.0,
                                     "title": "Confidence"}
    assert targets["memory"]["enum"] == list(wire.MEMORIES)
    rovers = MapResponse.model_json_schema()["$defs"]["RoverStats"]["properties"]
    assert rovers["rover_id"]["pattern"] == "^[A-Za-z0-9_-]{1,64}$"
