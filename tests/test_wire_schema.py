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
    ]


GOLDEN_SHA256 = [
    # Wire version 3, byte for byte: a change here is a change older peers would not read, and
    # needs a SCHEMA_VERSION of its own. Version 3 added Target.probability, ScoreReply.found
    # and the views' messages (version 2's digests are in this file at 5f033fd; version 1's
    # at 6d52ab2).
    "475e59f3def61fc93405b2ce435060582e2e7eece1e65689dbabc2479e514dad",  # frame
    "559eea34027f65d85f04f150b2c4a6caf5890007922667f319ba29f4d71e5392",  # frame
    "f5ed6a10af88416cbd44451250cf5391d26e6cbd6af39387f98a022fac0ab267",  # tile_embeddings
    "8f594055cf7cc9d50322ab546914fb193420c9fe31df352fed8006ab59ddb6a2",  # map_correction
    "556bedf24d6d249515c8f95e94f2087d008d6060cfd4f513e36a81aadd89db35",  # map_correction
    "ce5e75bfe5a84b01d640b37239e88af014fb5b1cd4f3e0c5b737fdb82aa5ed18",  # map_update
    "b573930ab9619609a0544cc6cad5c133edb0a634372b423cea6aa45c6a3c797b",  # map_update
    "990d243efd06078cb09183685dc0c8c7eac33eba6216544ddacf62203b57ba6f",  # text_embedding_request
    "c8945e2f659a331cd4cca533a0465f3ecb90503fa08406e9d9e4fbd83097845c",  # text_embedding_reply
    "ce87b3eb83e9aee8ea3964a8cd5ae6c73d0432a2b9cdf1fae6e6418e71c296bd",  # text_embedding_reply
    "f3e9d3be479c29d8a9f3dfa35e4452f9d943dc4aab30fa217c0dfe3c050fd2c0",  # score_request
    "c33bafad32fc94345028d046db684a73c908ae0f7cce6aa5ad91ae11913be985",  # score_request
    "8c8393b930fbec854537eab90a2cd9c1a39fb6eb2ff0481453d0bd53a6fa2b6d",  # text_query_request
    "d1b4091ff27cd71ee8528e9f70273be6dd4553fd8ba7e9cef4f259a42e700b44",  # text_query_request
    "a6fb1c0cca3c8344652c7ca415951b8b95fb8052516f3ccd1892ec49dfbc44a6",  # score_reply
    "d02d651bd4992f4c9a12544f548f480f47cc3526bcd963c8c5c7b278b880b1e2",  # score_reply
    "23b94bb1fc3f5cb5a91dc9880f08054e62551b8d854e48af71be0235f53293a6",  # map_stats_request
    "d221d6154a317e591e7dad52959f0df1ef8ab7c6e008d965b765b5a22931a529",  # map_stats
    "23176eb24d8ae8b1eace0ba7d0776079b7ac944cb8942135afcabdc2cf2d99c1",  # map_stats
    "074174ca17f7def0588e18fcbb92a0bfd7b2ab0051e05a3b5ac203cbb40cd337",  # health_request
    "3ad7c9b94ec6dbb0331caca0bee00a94ec30be3669e878b8d8257b37ad00f4ef",  # service_health
    "776ec9dc8a93cb1d09c5d7fbf1eefd20f57831634bfe86b8eda2f460956b8b53",  # rover_poses_request
    "9b436653cbf53b067b8cd37b48e9f7ef6cd89474e88af4d70ffd12975762df34",  # rover_poses
    "d32fa47fa2045ac09bae6711917c1a0e0036a3fab2a771952f1a7c3501b7f9e9",  # rover_poses
    "eb00bcb5ccedcf07632f2e973fda4d3c30ada239037142da907edd515229f50a",  # landmarks_request
    "cbe3edded8459bef297c9245a92139688ea39f92b90e0620dd1b50b7cadc4198",  # landmarks
    "de1562f9b6ff6be0f78541638e8426c0209474e9d167f33a11f2cdf153c83786",  # landmarks
    "8b545ce7677696ef276d96b4f88cf0048dcd9207bf8cb9fe42ec7070649e4ea6",  # trajectory_correction
    "ccf3de9c79b91c6be526694ce81c610fc1236ab58da978ad921869261cb7322a",  # view_request
    "b2d4615bfc3000257ae737fb5688c405ec396a808f48509357a050bda9a30aa4",  # view_reply
    "79db2c038924e4b7429babc6e6f8a2a18683ba5885237b111a37db2c22df7a54",  # view_answer
    # New types added within version 3 (older peers never send or ask for them):
    "7e0d2f3b1a9352713614a1bde55f0693110c44017f66b662258a574620140484",  # confidence_request
    "10b8af31524144a7f43facf1f02cfb87f35c296278793a9b300b9a48749ed9b7",  # confidence_grid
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
