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
                      rovers=(wire.RoverStats("r1", 10, 5.0), wire.RoverStats("r2", 0, None)),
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
    ]


GOLDEN_SHA256 = [
    # What the hand-written decoder of commit 8b3abf1 (before pydantic) encoded, byte for byte:
    # peers built from it and peers built from this code read each other's payloads.
    "b88d3d6755c4278aa3d957b3c6d30268c66e9fac2f4fdbfa7563086911ae42db",  # frame
    "a6ac86905dc2d8f9f512f866c5ba094020f9e2557bc966a32916dfc379ff5b08",  # frame
    "ec6d3af103b2c5b4c868316458c7ba096a1ad32e9f285647e09baa4b87194acc",  # tile_embeddings
    "6cc7b3003ffa01a687f9241fe0fc92065a809c06be28666a7b5e20985c1b894e",  # map_correction
    "8c97258585ded9611a376d325e3dac0f4e2578f58a973ff2ae823b65268334b4",  # map_correction
    "e9d6fc7ca6203e8548876ca3bf4f9a4dcd8eb3f99eefd5fbaff56f339d078c9b",  # map_update
    "3986b51d61307885d983c663e2c2d591298da9adfd89400a92abc9d2fac7c386",  # map_update
    "b523eea26dc3be06fa6dd4b4f61bb749f0bc9cf3e53fdaedff8f57732943ae61",  # text_embedding_request
    "ba9c53db1b912c2fb7940eb78da25958a6cac6cd6f623025aa83e1abcdb38b3f",  # text_embedding_reply
    "08912a025984f9646ba48134532548229aff3f08271f7736b65bf303f1749b07",  # text_embedding_reply
    "204a72ff4afff2be7087b64d795641eedf163b2baa6e972742db01f626e71b39",  # score_request
    "539299fb4844d6c61dcc2c2241ec8d63f0dd0cc9e094ce8b3c35b19ce27840fa",  # score_request
    "3a311c6186f43446b763bfbc687b3f3aebc9e2540e61e445770aca5fb5c9f777",  # text_query_request
    "c247b6d228230f4f084610b51b781cd4a3fa79ddd701f958c3fe1112c77233b2",  # text_query_request
    "7680f1d43e14687fa807696fd1b1efe3704bedc5e837939cc268d0d073a850cd",  # score_reply
    "8ebfaf4f3224d4f83c3c76966adbb1f226ee37c618b42e5ad047a343c9b797f5",  # score_reply
    "85ab15b0708f5a35b70c0713550240d720b544db1f56a8c167ad1791c2c8c1e3",  # map_stats_request
    "1a4b0e2db76be88463158a5f88248a2370e8ff72e58c7bf7ef20a78fe81dd844",  # map_stats
    "e253d719c1376b7b3f209f0056552ed70c784958932767ac35ed3f94ddfb29da",  # map_stats
    "9fe25c0a6ed6cada52bf6527435029bcbb6edac330eaf127205ea5f34591ca9d",  # health_request
    "e5f0e13f95ea6ad2cf401a948edfaee8cff2f72d155275f9e15749974d7d47fa",  # service_health
    # Declared after the move (old-style on their branch, encoded there byte for byte alike):
    "b8052316a32c7c23b5efcf16cabea3ef8c5c6756b4e91397a1ac8a08cc777d00",  # rover_poses_request
    "c7409929f188d83edda52d72f65f01920b1a1f4ffc5b941c262be5c710b04fa4",  # rover_poses
    "d604d80192eea901dae7e4a16254b184419c231acb56202d168e9c78501cf1b2",  # rover_poses
    "0b3307a363ec76c98b0a9f2e1e8bc3e96cd8dacaf5d9a46855646f7fd5653cb5",  # landmarks_request
    "be1fd9506fd48e3db6f80b9475bcf1228626fa61c25b6fc2d92c15050374393e",  # landmarks
    "10a274af84107a9dd37c9cc3605b79815724c65cb04db09f7c9120f6a859efdf",  # landmarks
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
