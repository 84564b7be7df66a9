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
                          region_m=(-1.0, -2.0, 3.0, 4.0), include_heatmap=True),
        wire.ScoreRequest(text_embedding=one_f32, dim=1, memory="fused", top_k=100,
                          region_m=None, include_heatmap=False),
        wire.TextQueryRequest("a chair"),
        wire.TextQueryRequest("une chaise \u2713", memory="stm", top_k=1,
                              region_m=(-1.0, -2.0, 3.0, 4.0), include_heatmap=True),
        wire.ScoreReply(memory="fused",
                        targets=(wire.Target(1.0, 2.0, 0.31, 0.8, "ltm"),
                                 wire.Target(-1, 0.5, -0.2, 0, "stm")),
                        heatmap=wire.Heatmap(origin_m=(-0.5, -0.5), resolution_m=0.1, width=2,
                                             height=1, values=one_f32 + nan_f32),
                        cells_scored=12, map_stamp_s=99.0),
        wire.ScoreReply(memory="stm", targets=(), heatmap=None, cells_scored=0, map_stamp_s=None),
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
            text="a chair", targets=(wire.Target(1.0, 2.0, 0.31, 0.8, "ltm"),)),),
            explore=(wire.ExploreTarget(x_m=-1.0, y_m=0.5, reason="frontier", priority=16,
                                        cells=16),), changed_wall_s=1.7e9,
            answered_wall_s=1.7e9 + 0.25),
    ]


GOLDEN_SHA256 = [
    # Wire version 2, byte for byte: a change here is a change older peers would not read, and
    # needs a SCHEMA_VERSION of its own. (Version 1's digests, which the hand-written encoder of
    # 8b3abf1 and the pydantic declarations produced alike, are in this file at 6d52ab2.)
    "db2127ed0583d09b2ef2245aad37e6cf56b42fb20c250b5ff9a4d270fc8aea1c",  # frame
    "d9814024ee2cdbe14dba1be076ed5b16ea5e330fb5bc9670b095d75722c36d9f",  # frame
    "6820b76afa3deda6edac4dc0c609b5b66fa93995b778be5c9ad4a52d860eba16",  # tile_embeddings
    "697ad53682fbbff1fccda660c5cf4d0f2c224efcd5b234c223936ddcc6c9ac76",  # map_correction
    "221979d1ab63f7a76c49a230f70497147b4bb1315accd0cfe85e2e5444dd4ef1",  # map_correction
    "d235099baaf55526b22e6ffd7785ff72842ba77fe15b981ea6d2e2612dc139a6",  # map_update
    "6fbdf58cad2aaf8438777974c4311eecb3a96f27dbf4e44a259deda6859699ae",  # map_update
    "841f7a611215aedce344875aea609dd11429c01a38e1ab21a2f72a82f5d5d4a2",  # text_embedding_request
    "ec325de395d956535fe42d6a1751e1faaa7374ede30dd863e7a8635c33ea05ab",  # text_embedding_reply
    "08c4ad8f4953de6827a74c10bd1ef4fc355179b56b6a0e545427dc05d36e176e",  # text_embedding_reply
    "98bef71378c9c2d3ff4501f22354700f56e5aed1381b77b6a39a101fe24a6100",  # score_request
    "68ae911885066e90382e5eb150f79bf325c6c0b55299241dc1f90e1a8c430843",  # score_request
    "3e25bec9b785648e1d9a595e7bee1fbdb879cb67b43c337988c7618c2e151560",  # text_query_request
    "7cad3c423ec8d30ea139a78cad0ba11532a59fe4430b3ee88db67434dbe09886",  # text_query_request
    "9b859a2bb72d9d54ab06f13e3d4c18fcba78b6699e7a4bb77fcddd34555b66e8",  # score_reply
    "bd469562470c788a501a1036c3b2976f44e23383d75af550aff5b2e61ae5e2df",  # score_reply
    "b7342c91e0aa11d881157e0c0f63e0f7a95cdd62af6becb72d8cfb04f597b9c0",  # map_stats_request
    "3ed68d61da64ebfd46cce2f463667055c76f2fd1469d9caf81cb2f268fb0bf98",  # map_stats
    "e0a9cc0f14977b706d973068a14b03d88b0932d29f8bbc48f48fbd1c401e1453",  # map_stats
    "11fad9c5817ed25acacc421128fcc7b107bea2e7816cab16209e1e6642310188",  # health_request
    "30c5de29847670200a66eb66c1dd2f363128ce4a24307ec36772760d0273b265",  # service_health
    "bafaf084b9b6b04a6652880eea82c0c75033f36512c7956d0bce50de41341924",  # rover_poses_request
    "d019933fc9333b63d37fde10c0ccb8af661b842040807496ef67437eeb2978ae",  # rover_poses
    "805b3b83f4887b890f8be0f5f973218f16a036cf63a110c25a50d41bd96e18ae",  # rover_poses
    "dbd3ac23b2fa06bdebdff1bb9de937bfca56390cd23ed6b1541011f89a93f88d",  # landmarks_request
    "a1f2cdf6d89d5910f2c46b82257fa077af6ee4a7de17ec5c528101aab1bd18d5",  # landmarks
    "e68dd8103e200b7c23ad4518cad7fd199d8b7c74a8a9d9b14a38632b0efa3309",  # landmarks
    "8dd9031215d6fbbff1a730f76b75408ee58869115ba3532e47e074de06379aa7",  # trajectory_correction
    "47abc61c3e4244b64ed563f4d63266d644f976b7d5a5c70b6093bff177c8bba3",  # view_request
    "9f254721746736d627b996ec7ad231aaf15b7f251e609bc0515b3db040af990e",  # view_reply
    "be2b149da7ad2e37e7d6ab46348d26621a314042f629e45840f40551d832b555",  # view_answer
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
        wire.Target(1.0, 2.0, 0.5, 0.5, "ltm", "extra")
    with pytest.raises(TypeError):
        wire.MapStatsRequest(extra=1)
    with pytest.raises(wire.WireError) as info:  # a nested record given as a map is data
        wire.ScoreReply(memory="ltm", targets=({"x_m": 1.0},), heatmap=None, cells_scored=0,
                        map_stamp_s=None)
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
