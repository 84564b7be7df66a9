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
        wire.ShardScoreRequest(request_id="q-1", phase="directions", text_embedding=one_f32 * 2,
                               dim=2, memory="ltm", top_k=1, region_m=None,
                               include_heatmap=False, backgrounds=(),
                               target_cells=bytes([1] + [0] * 7 + [254] + [255] * 7)),
        wire.ShardDirections(shard_id="a", request_id="q-1",
                             cells=bytes([1] + [0] * 7 + [254] + [255] * 7),
                             directions=wire.TargetDirections(dim=2, values=bytes([0, 60] * 2))),
        wire.ShardCandidates(shard_id="b", request_id="q-1", count=0, cells=b"", rank=b"",
                             heat=b"", confidence=b"", heatmap=None, cells_scored=0,
                             resolution_m=0.1, target_separation_m=0.5, map_stamp_s=None,
                             region_cells=32),
    ]


GOLDEN_SHA256 = [
    # Wire version 6, byte for byte: a change here is a change older peers would not read, and
    # needs a SCHEMA_VERSION of its own. Version 6 added the shards' directions phase
    # (ShardScoreRequest.target_cells, ShardDirections); version 5 the score reply's target
    # directions (version 5's digests are in this file at e6fa2e0, version 4's at 61cacd5,
    # version 3's at 415f1f4, version 2's at 5f033fd, version 1's at 6d52ab2).
    "0a8ffb485b198010c8a307ecc1da508a90864fb50516da4735545231acd569d9",  # frame
    "0b0f7a5a396b3ce3a9d15d4f68aa69c0df9e2f792a992da8b313b83333c2829b",  # frame
    "32e2071c6dcb3cd2abc5e35c4c5b88785f68cc8da67d4ed06aa7b200941a3e37",  # tile_embeddings
    "f075f7d3ff85ee08437d7045203bce602593db02fd4837e7fcbc6e8e28b929e7",  # map_correction
    "fc60861f26fe449662f70178d58c4dd9dcb85164e28e8bc45b42a003b858cea0",  # map_correction
    "76811d90ed342d234c3a73183be6ca3b13c1885e2911a8b86665f7c0e1cf544e",  # map_update
    "9f00b5bfeeb382cf6e2cdcfa7911ce3a1fa4df7bf1da95d2450d90478438d688",  # map_update
    "032938e8b911bc7313b7a9d910ee22525db630705c5afec2c913429f3259359e",  # text_embedding_request
    "24f24873cae25d7219f1d90503bf37568e59bbc2453abea6a1c4a1ce62205ab9",  # text_embedding_reply
    "b7ae7e2c90fcc5fe5dbfbce450b0faa932fde809c49e160efb75a49308a989b7",  # text_embedding_reply
    "cd0aa1303b02e1cbe59d15fbed34241438bcb2a3e9f73a7f39cc9083570544cc",  # score_request
    "2ad35fc280f903653a45e74601b0f6d7266f5d8189abf21cddd2050d03e2cf3e",  # score_request
    "407076b01990e3d95da0c401e390d893f15508b91fdc31af22c3283e3e33eea4",  # text_query_request
    "b940f964280aa653bee96dd1a9185cb8021a328bf6786faf672314c320235144",  # text_query_request
    "e27bb4eaf4cba2c76114d07cbcc4280ef03270324064441fd6fd05b30ce71e77",  # score_reply
    "b09a304c6b82f852683df8057fbe314b70aa890dd6c61b3d15326128c59aa5c3",  # score_reply
    "f1c4b335e6d18fbe4c0393528bb51136dcb1815b59953f7db2e8afbc13b86554",  # map_stats_request
    "a0926cc43eb265cdf4431a96adce97306b94bc182792b7da88703de732852b3e",  # map_stats
    "23c01a386994df77305efe40f5e33739c598ac12a25b2dc4a77445e97af9d2ae",  # map_stats
    "df258121cce62b7222c6528d0339cc1219bea4865ac491c99f88b79b8d132524",  # health_request
    "b22ab706738ed44adecb2faeaab7f16072225eb3c9ed392387cc24aba4245726",  # service_health
    "d3c48ba50b269e7111ff14e6d4e4e5512d90a9bd0bbf40023542122d9eeaa1e1",  # rover_poses_request
    "21dd776c495f3e96d9ca2f086729a2782f53810efac29a2e5227b695b22358dc",  # rover_poses
    "6fdf43e123ec57a05a1e53054c5cf33f689ddba8c872cfb329c29636ce66c68e",  # rover_poses
    "dfcf44576f0116ab5291af42ecd723d7346e5bcbf20b69b9cb2b73f897604c0c",  # landmarks_request
    "2887441ffbcbc0c76585a9f50f34862ed0a4d36ff5791c7f209ab80b14eb69fc",  # landmarks
    "29205af233682ba17402ddd6957992caaac937dca1c046585615b1a0b8f878e8",  # landmarks
    "a6353a3a683385d5bac98744fdcdf3051ee8187ecca2f82315a2eabb1c9af275",  # trajectory_correction
    "44136230a6eb4e88108691e071bf9ca1091c7cfe3775294466a55bddaf62ab31",  # view_request
    "0792fabee182e39dc96966ac7662a60d75bdc18ad1179cd03095fc939f802f26",  # view_reply
    "3d959e545fb2377466b77036dbfc7dff305088e6af05e0281a5c364d75cafaf0",  # view_answer
    "e9bdeb01bc9f919323d025af0195dd9282a143f7fac5f13c0f739e7e23e7f7ce",  # confidence_request
    "1b91f12e184864bf8e83f01d7416f0e1455f736dd99dd1da9db3ea3ae022bc60",  # confidence_grid
    # Added in version 4 (new types, no older peer sends them): the mapper shards' questions.
    "9154039c434dc12ef80c76899e123e0a0c84b9531290c0f9b00e3624b8d0fa97",  # shard_score_request
    "2b59a13f7df3db120c309f029382b697e06652e15a6002c98386c11a112e4bef",  # shard_background
    "0b46374230f15135b6588551eef73ba47521456361356e4bfe7b8a1e5f4098e8",  # shard_candidates
    # Added in version 6: the directions phase.
    "5ccf047ac53c179ab01af14a0ad89eabf2c3493e2e5029afb0c375abac5f5ba3",  # shard_score_request
    "6ca29f1f52140921bafec6267558d7577ad41fe9bedb9ea06ea350bfcfac7bd5",  # shard_directions
    "efb26b69720505948a77c0bf14d0976131b6aafa415c2013056095ee0b626251",  # shard_candidates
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
