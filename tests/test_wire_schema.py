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
        wire.CellMigration.build(
            migration_id="a-0f", sender="a", receiver="b", rover_id="r1", memory="stm",
            settled=False, piece_start_s=2.5, map_T_layer=np.eye(4),
            cells=np.array([[1, -2], [3, 4]]),
            arrays={"direction": np.array([[0.6, 0.8], [1.0, 0.0]], np.float16),
                    **{name: np.array([1, 2], kind) for name, kind in wire.MIGRATED_STATE}}),
        wire.MigrationAck(migration_id="a-0f", receiver="b", status="applied", cells=2),
        wire.MigrationAck(migration_id="a-0f", receiver="b", status="refused", cells=2,
                          reason="pose"),
        wire.ShardCandidates(shard_id="b", request_id="q-1", count=0, cells=b"", rank=b"",
                             heat=b"", confidence=b"", heatmap=None, cells_scored=0,
                             resolution_m=0.1, target_separation_m=0.5, map_stamp_s=None,
                             region_cells=32,
                             handover_regions=np.array([[0, -1]], "<i8").tobytes()),
    ]


GOLDEN_SHA256 = [
    # Wire version 7, byte for byte: a change here is a change older peers would not read, and
    # needs a SCHEMA_VERSION of its own. Version 7 added the shards' hand-over of cells across
    # borders (CellMigration, MigrationAck, ShardCandidates.handover_regions); version 6 the
    # directions phase (version 6's digests are in this file at 85926f0, version 5's at
    # e6fa2e0, version 4's at 61cacd5, version 3's at 415f1f4, version 2's at 5f033fd,
    # version 1's at 6d52ab2).
    "6f5281dfb43aa0d4809f32f4053d0498d6aa98d5371b0d2c3f162389f4674e26",  # frame
    "81681f5197aced4190fecc557f48f43e76282acc5d85b1af1621bb38da7a60e6",  # frame
    "bca0d66c786ddab3908d3002cf39da5d293724312ae90c094a20ef34764846d6",  # tile_embeddings
    "57764bade96bc2b8d1510adc7cde3f2606ac448c10cb3651918e2498813f2f2f",  # map_correction
    "2dfb71f9ecd7af5d10d664024ab8be66697b96ebc703e9de0b026e6e537c2b15",  # map_correction
    "9a3aa36e20cb25da79c4d10108660ce68dfefc1a56420324b93b91ff245ba0d0",  # map_update
    "1006f22351ba79f23fecd6ac3581579cab5b7f577808514a5ecd62bcd67a7bc2",  # map_update
    "558af594aae0fa20a0c2febf05dd67675d77e6e21a2190e581ffaca46c03ad27",  # text_embedding_request
    "7d0dd55ef387912c13af6c490caea3b17424c4977464bc056a9d18bc8ee0e9a3",  # text_embedding_reply
    "6502ae9647ea92696cda39e5cf031379bda8322376217057385d28704b81580f",  # text_embedding_reply
    "e12783ae3a948a79778f9f159290684532d5eecd18c3d997b5335542ca49bb4e",  # score_request
    "3f82e8881d53da5c72c57131b801491a0463df1e3e508e79f9f3d4825ad177a9",  # score_request
    "34924fd47d21649bb1521130b44d116d5e99adb1f994a746de76e3415b0c19b3",  # text_query_request
    "0692b9a88af11c796478da35ed2273aa57a0d00b0846ca87602566920ddd0a38",  # text_query_request
    "affe91df0579248bc71d3f22c71e4a52ad15ab4998af2ae4796b5caed0b72cb4",  # score_reply
    "d41f188b9df8940590236639f78b9339bd7fb32f1c3f37471a7e72db389a8f8c",  # score_reply
    "f77fba4366c732296d6101c2c5efd7653ff3313d1b9ab6e053eb5521d3320d1c",  # map_stats_request
    "9f8fe72d4be1a056049cdb05aa589e4ce0a55d4c25baa6aca20b75c97011afb0",  # map_stats
    "a83072858e91bc40277a8b25c91d95cdbd49322e01bff25ff5e719a1368fc4a3",  # map_stats
    "be2b927b1b14a02bdb8221583c9425e2f50d4e9770106cf39cd81ee21a5ea7ec",  # health_request
    "61971f2f2d6274733e7a7322f8abd18c7682a02e8106e0822af46a4da85a1fa0",  # service_health
    "a4809b2c85b3c082cca48a34c9e3503a1f9bd558cacc625fa4d6c74363e08ed5",  # rover_poses_request
    "967b9c4c72b0942f8c7e8eba40a85d06a2caacf04fc4478c6341dcd6c7de6b70",  # rover_poses
    "45055096baccec0b9d6871f07187475b227b3f02ca5a64f711441b58d1ac9bb5",  # rover_poses
    "d99dc85fa872e7eb0c2c54225ec0e0099878f4627c4813fa053750448f06136c",  # landmarks_request
    "af2143302b0428579e731586d809d1b316fbe0f2f0cc76c39e451413d155c899",  # landmarks
    "214e0262a0fc1241b8834e4620b9af19d8e20ec87d5b2da860869a1fefd97bda",  # landmarks
    "ef8035548e29877114cf70c89d17d04f9e651cbbcdb6fe4fc78c3c0787813e3a",  # trajectory_correction
    "97880e389d74f153075d25a62df7cbeef6b7873dae4157ff8de51b99a2fc642e",  # view_request
    "80d49dcd00d6d8bec7b036bef67cdb1eb996c5cdb701197e3662159fcdc5ef07",  # view_reply
    "827278f75d526c1c1929eca36a06337fd2cbe144aa1f388e144695c6a03731b0",  # view_answer
    "2af3517ce057d70950181843ca94518c8dd72372169ceeb609c0a500f82ce5d6",  # confidence_request
    "197e2c3f5afeb491d27e1e38d29a28ecc71a458165736e4c8d3f089f06397b77",  # confidence_grid
    "f30bfef8a068e3799ba000bd1088fa155da48b235fa693432ee0100a9cd74a56",  # shard_score_request
    "bea9c8b71a7b42474595f9478e5557b38deccf171f0f899b728a0bef33520f54",  # shard_background
    "e182439c6203661d26fb883660e64ee3564da818c20cfea0eb3a23ad3cf81462",  # shard_candidates
    "3d6ec592b7e11bb8883b480b7742f1d2e89c3717a336a7b7558c64eaa6b00a0f",  # shard_score_request
    "d22de46edcb4ed5dd544d931f0f023fe3adf97bab6392b13bbdbddcbc7281a30",  # shard_directions
    "690ee2cb386e2aabd775b098881b7007df393c57ed61d1b98d1a21cb0966fb72",  # shard_candidates
    "076ee59b308f7f4fbbb4c8997d1550d43b1334852311d0f030ab988fa2013566",  # cell_migration
    "e7b6f4fe71d7cb560bd54ab7b3bd8358e19dbd44752de72e102b22680174971c",  # migration_ack
    "d99abc63b7d397ab9d76ad239466b2eaa22cab4b892cf37e371ec1d35cfa8c15",  # migration_ack
    "ed271f87b613e984cd7875c7b31bb7d10329315f02c9a0d60cedbba62c06b0fe",  # shard_candidates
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
