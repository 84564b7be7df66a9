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
                        cells_scored=12, map_stamp_s=99.0, found=True,
                        directions=wire.TargetDirections(dim=2, values=bytes([0, 60, 0, 0,
                                                                              0, 188, 0, 0]))),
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
    # Wire version 5, byte for byte: a change here is a change older peers would not read, and
    # needs a SCHEMA_VERSION of its own. Version 5 added the score reply's target directions
    # (version 4's digests are in this file at 61cacd5, version 3's at 415f1f4, version 2's at
    # 5f033fd, version 1's at 6d52ab2).
    "9e5de8384790ebd173a830dcec28953a09d11a1f0b1890aaa347260a948a13d9",  # frame
    "9c787362be525bf5b818829e2f0f1476e7d20b35a49e74891f6073b39ef53ac1",  # frame
    "a2e05d353b4359996d489c0bbdb210fed1aeb658933f177d5e2d01d7d51ab679",  # tile_embeddings
    "41a92ada01a54c1208e1e4e84241d9a37a6e6bfe5b52dca24ae89c6a489252c1",  # map_correction
    "5adb17a238c4c6f38b38352c62303891d5bb7009436adf70b04c27701a2b4b72",  # map_correction
    "9cf6185011ec06cc3899accdef0bfb837716f54ef7cbdebd7ebe1a8143661ec0",  # map_update
    "5125aca220d4f1751b11d36ad6321d551d1b47eb52f7cdef95b757674009e525",  # map_update
    "064d922e44bb17d65e122c1b02590a951eaf97131463fb21680273e8ddf034ec",  # text_embedding_request
    "13189db030bc59f6b7d93eca81df30809ca74af51e1d704208ad9d92bb29f74e",  # text_embedding_reply
    "c31340aca1d31a5f02b758728eb42a020ba40141acc056a79ca8feeea2d0dde7",  # text_embedding_reply
    "1dc54a5e4deadd8e79f5c0f29a5b07ae64d8ca1e28dcb804ce1bb9904645f7cd",  # score_request
    "25c2ff6f4e22f84bf59365dce58e7ebae88db560eed00c46670fccdab5f5ebb2",  # score_request
    "4bb981b4c51494c8710bc27bf10bebd0426a9e493369ab6a69b6d9a1b6a17300",  # text_query_request
    "ee198fe0364afcc87d3af6115c0b6ce7648f411dba20bc5a810f73c5df97b54b",  # text_query_request
    "37d476e2817e13754c7edc1cd9416bdc6286922fe40693d92eafade763057f81",  # score_reply
    "8fbc0d34a34292e75db5e8a72f585bb50d22744526e7d5b2a77d425941536b8a",  # score_reply
    "24796158f1b6c56dcb2da2a52e5c90a11c9c75b67ad3a2d3ede84bae36b12060",  # map_stats_request
    "7ae9bad800494c1ad1663177edd7012638d1fea90cd094624944fcf5f5403c9f",  # map_stats
    "a1785c3acbbd7c883a709b37a0d92901d25c2a2a81e94b3d6898db2fd0eeb676",  # map_stats
    "4da768d9f849e29da467171991f3af9f6ef1360ff75467745c1ebea555b427c8",  # health_request
    "c6f2db99b3948da6b1bc42683f330ecc83eafcef530e44ee7e6aa9dd1bdf2c08",  # service_health
    "2aa67efe2eeb0f372bad74614d6f576c4475016e467d2c9f10e097cd50fba1bb",  # rover_poses_request
    "104cb346b73b1afe3aab83323818758d7bf666b0257bd36252cf0ea09e36d7f8",  # rover_poses
    "cecb09aac4485e9141805f9f67ce5f1cfbcd17d5d6d204a7a1e4d95729085a3f",  # rover_poses
    "49f04e79735d2fff95627eaebc2d28893e0374b6ec7c030133e6d806f79a8ad1",  # landmarks_request
    "679e1b7b933aed6b8c573674d07f9a41de4c619a66d0d2deb09ef7199e059de5",  # landmarks
    "2dfbde29a3020276d6f4e133f53f65c58a7b919ce20443612b22159451d87bfd",  # landmarks
    "8cb4a39215806f772fafa32779ef67900c421f42db955110cca68caa9a5b5047",  # trajectory_correction
    "970c2048d9f61d353ff429eb345597274f491b64cbdd55063711141357b1c204",  # view_request
    "b060201cb83a8db00b2b19e2d79c1b621488c8b0d847227f3cdff730cd7905f8",  # view_reply
    "bab397563a0c2187d3938568a071e05c23b52143d116021d6d68e3558ffa9dbf",  # view_answer
    "ad10ecf9324d5de8785e72e1c3b3578dc71e908d8536edd42161fe103eb2285e",  # confidence_request
    "cc0ebb6a6d4e2a30fd7a15fa8ef4888d707955d4d7d532a4254911528a3a88ab",  # confidence_grid
    # Added in version 4 (new types, no older peer sends them): the mapper shards' questions.
    "af2b1ee39e2181b6be0989c7496726402ac6c4a4de771d275cee41c117aaaa3e",  # shard_score_request
    "9192c082a8c906baa4dca34b1ecbed005ff887489581d4032e4095c2b0e2e81c",  # shard_background
    "0d1dc141a3261fdd85e147e0d07cbb664f2c7e7a482aa9073302115010d524a5",  # shard_candidates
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
