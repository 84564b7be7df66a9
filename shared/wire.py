"""Every message CrossMaps puts on the network, its codec, and every Zenoh key expression.

Nothing else in the code base spells a key or packs a payload, so no two services can disagree.

Messages are frozen pydantic v2 dataclasses, declared once: their annotated field types (the
vocabulary below: `RoverId`, `Stamp`, `Pose`, `Count`, ...) say the type, range and shape of every
field, and pydantic checks them (mostly in its Rust core) on construction and on decoding alike,
so an invalid message can be neither sent nor received. On the wire each one is a msgpack map
``{"v": SCHEMA_VERSION, "type": <name>, <field>: <value>, ...}`` with exactly the dataclass's
fields; units are in the field names; images travel as JPEG/PNG bytes and arrays as little-endian
bytes with their shape declared beside them. Nothing is ever pickled.

`decode(payload, expected_type)` is the one door from the network into the code: it is total (any
byte string gives either a valid message of the expected type or a `WireError`) and bounded (the
payload size is checked before decoding, msgpack runs with tight per-type limits and an element
budget, so a small payload cannot expand into a large object graph, and ext types are refused).

To declare a message: a class under `@_record` deriving from `Message` (`_Record` for a record
nested in messages), with `TYPE` (its name on the wire) and, where the defaults do not fit,
`MAX_BYTES`, `MAX_ARRAY_LEN` and `MAX_ELEMENTS` (the decoder's limits). Annotate each field with a
type of the vocabulary below (`RoverId`, `Seq`, `Stamp`, `Coord`, `Count`, `Pose`, `Box`,
`Memory`, ...) or `Annotated[<python type>, <marker>]` with one of its markers (`FloatIn`, `IntIn`,
`Chars`, `MaxBytes`, `Items`, `Exactly`, `KeyChunk`); `| None`, another record and defaults
(for the code that builds it: a payload still names every field) are fine. Checks across fields
go in `_validate`, raising `WireError`. Then give it a sample in `crossmaps/tools/faults.py`
(`sample_messages`) and in tests/test_wire.py (`samples`).

Every declaration gets for free: exact fields on decoding (missing, extra, and absent despite a
default, all refused as ``fields``); strict types (no bool for a number, no float for an integer,
no string for either; numpy scalars and arrays are taken on construction); finite floats within
their bounds; lengths of strings, bytes, lists and maps; fixed shapes; the same checks on
construction as on decoding, every failure a `WireError` with its reason; and its fields
encoded in declaration order.

`WireError.reason` is one of `REASONS`, short and machine-readable, so services count drops by
reason (`DropCounter`):

- ``too_large``: payload over the type's byte limit, or too many elements once decoded;
- ``msgpack``: not decodable msgpack (truncated, trailing bytes, ext types, too deep, bad UTF-8,
  non-string map keys), or not a map at the top level;
- ``schema_version``: "v" missing or not `SCHEMA_VERSION`;
- ``message_type``: "type" missing or not the expected message;
- ``fields``: missing or extra fields, or fields that contradict each other;
- ``type``: a field of the wrong type;
- ``range``: a number out of range or not finite, a string or list of the wrong length, a pose that
  is not rigid;
- ``shape``: byte lengths that do not match the declared array shape, fixed-size lists of the wrong
  size;
- ``image``: image bytes that are not the declared format or size;
- ``rover_id``: a rover id that is not a single key chunk;
- ``key``: a key expression that is not one of ours;
- ``internal``: a bug in this module (logged with its traceback); never expected.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import inspect
import itertools
import logging
import math
import re
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import (
    Annotated,
    Any,
    ClassVar,
    Literal,
    NamedTuple,
    Self,
    TypeVar,
    dataclass_transform,
    get_args,
)

import annotated_types
import cv2
import msgpack
import numpy as np
import pydantic
import pydantic.dataclasses
from annotated_types import MaxLen
from numpy.typing import NDArray
from pydantic import AfterValidator, BeforeValidator, ConfigDict, Field, Strict, WithJsonSchema
from pydantic.types import AllowInfNan
from pydantic_core import PydanticCustomError, core_schema
from typing_extensions import TypedDict

from crossmaps.shared.config import ConfigError, TileScale
from crossmaps.shared.geometry import GeometryError, Intrinsics, decode_depth, validate_pose
from crossmaps.shared.tiles import TileLayout

logger = logging.getLogger(__name__)

SCHEMA_VERSION = 7
"""2: `RoverStats` says whether a rover is placed and how many submaps it has; trajectory
corrections. 3: targets carry a calibrated probability, replies say `found`. 4: score and
text-query requests may ask for the heatmap on a grid of their own (`HeatmapGrid`: XYZ tiles,
a region at a coarser resolution). 5: a mapper's score reply carries its targets' cell
directions (`TargetDirections`), from which the query service measures the question's
agreement with them over its negative phrases (shared/negatives.py) for the calibrated
probability. 6: a sharded question's third phase, `directions`: each shard sends the cell
directions of the merged targets in its regions (`ShardDirections`), so that a split map's
targets take the same calibrated probability as one map's; a shard's candidates say its
region size (`ShardCandidates.region_cells`). 7: cells that a correction moves across a shard
border migrate to their new owner (`CellMigration`, acknowledged by `MigrationAck`), and a
shard's candidates name the regions whose cells it is handing over (`ShardCandidates.
handover_regions`). A peer of another version is refused as ``schema_version``."""
DEFAULT_PREFIX = "crossmaps"
MSGPACK_ENCODING = "application/msgpack"
"""Zenoh encoding of every payload; `encoding_of` adds the message type and version as schema."""

REASONS = (
    "too_large", "msgpack", "schema_version", "message_type", "fields", "type", "range", "shape",
    "image", "rover_id", "key", "internal",
)

ANY = "*"
"""Wildcard for one key chunk: `Keys().frame(ANY)` selects the frames of every rover."""

Memory = Literal["stm", "ltm", "fused"]
"""stm: recent evidence (decays); ltm: promoted, multi-view evidence; fused: both combined."""
MEMORIES: tuple[str, ...] = get_args(Memory)
Service = Literal["bridge", "encoder", "mapper", "query"]
SERVICES: tuple[str, ...] = get_args(Service)
MAX_COUNTERS = 128
MAX_IMAGE_SIDE_PX = 4096
MAX_DISTORTION_COEFFS = 14
"""OpenCV's longest distortion model (k1..k6, p1, p2, s1..s4, tx, ty)."""
MAX_CLASS_NAMES = 1024
MAX_CLASS_NAME_CHARS = 200
MAX_EMBEDDING_DIM = 4096
MAX_TILES = 4096
MAX_TILE_SCALES = 8
MAX_TILE_GRID = 256
MAX_TEXTS = 64
MAX_TEXT_CHARS = 1000
MAX_TOP_K = 100
MAX_HEATMAP_SIDE = 4096
MAX_HEATMAP_CELLS = 2048 * 2048
MAX_ROVERS = 1024
MAX_MEMORY_COUNTS = 16
MAX_ID_CHARS = 256
MAX_STAMP_S = 1e11
"""Sensor and wall stamps are seconds since an epoch (0 for simulators, 1970 for clocks)."""
MAX_COORD_M = 1e7
MAX_MAP_LEN = 64
MAX_STR_BYTES = 4 * MAX_TEXT_CHARS + 96
"""The longest string a message may hold, in UTF-8 bytes (a text of 4-byte characters)."""

_CHUNK_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
_PREFIX_CHUNK_RE = re.compile(r"[A-Za-z0-9_.-]{1,64}")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


class WireError(ValueError):
    """A payload or message that is not valid; `reason` is one of `REASONS`."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


def validate_rover_id(rover_id: object) -> str:
    """A rover id that is one Zenoh key chunk (`^[A-Za-z0-9_-]{1,64}$`), or WireError."""
    if not isinstance(rover_id, str):
        raise WireError("type", "rover_id must be a string")
    if not _CHUNK_RE.fullmatch(rover_id):
        raise WireError("rover_id", f"rover id must match {_CHUNK_RE.pattern}: {rover_id[:80]!r}")
    return rover_id


def _validate_instance_id(instance_id: object, what: str) -> str:
    """An encoder or service instance id that is one key chunk, or WireError("range")."""
    if not isinstance(instance_id, str):
        raise WireError("type", f"{what} must be a string")
    if not _CHUNK_RE.fullmatch(instance_id):
        raise WireError("range", f"{what} must match {_CHUNK_RE.pattern}: {instance_id[:80]!r}")
    return instance_id


# --------------------------------------------------------------------------------------------
# Field types: the vocabulary every message is declared with. A field's type is
# `Annotated[python type, marker...]`; each marker below unpacks into pydantic's own constraints
# (checked in Rust, and shown in the HTTP API's JSON Schema) plus, where pydantic has no word for
# a rule (numpy inputs, a length before the items, fixed shapes, rigid poses, key chunks), a
# small function that refuses with one of our reasons as the error type.


def _python_scalar(value: Any) -> Any:
    """A numpy scalar as the Python value it holds (code passes them; msgpack never does)."""
    return value.item() if isinstance(value, np.generic) else value


def _as_bytes(value: Any) -> Any:
    return bytes(value) if isinstance(value, bytearray | memoryview) else value


def _as_list(value: Any) -> list[Any] | tuple[Any, ...]:
    """Sequences are lists on the wire and tuples in memory; a numpy array counts as its list."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if not isinstance(value, list | tuple):
        raise PydanticCustomError("type", "must be a list")
    return value


@dataclasses.dataclass(frozen=True)
class FloatIn(annotated_types.GroupedMetadata):
    """A finite float in [lo, hi] ((0, hi] when `positive`). Integers are taken (some msgpack
    writers pack 1.0 as 1) and become floats; booleans and strings are refused."""

    lo: float
    hi: float
    positive: bool = False

    def __iter__(self) -> Iterator[Any]:
        yield Strict()
        yield annotated_types.Gt(0.0) if self.positive else annotated_types.Ge(self.lo)
        yield annotated_types.Le(self.hi)
        yield AllowInfNan(False)
        yield BeforeValidator(_python_scalar)


@dataclasses.dataclass(frozen=True)
class IntIn(annotated_types.GroupedMetadata):
    """An integer in [lo, hi]; booleans, floats and strings are refused."""

    lo: int
    hi: int

    def __iter__(self) -> Iterator[Any]:
        yield Strict()
        yield annotated_types.Ge(self.lo)
        yield annotated_types.Le(self.hi)
        yield BeforeValidator(_python_scalar)


@dataclasses.dataclass(frozen=True)
class Chars(annotated_types.GroupedMetadata):
    """A string of lo..hi characters (valid UTF-8: msgpack refuses anything else)."""

    lo: int
    hi: int

    def __iter__(self) -> Iterator[Any]:
        yield Strict()
        yield annotated_types.MinLen(self.lo)
        yield annotated_types.MaxLen(self.hi)


@dataclasses.dataclass(frozen=True)
class MaxBytes(annotated_types.GroupedMetadata):
    """Bytes, at most `limit` of them (a bytearray or memoryview is taken)."""

    limit: int

    def __iter__(self) -> Iterator[Any]:
        yield Strict()
        yield annotated_types.MaxLen(self.limit)
        yield BeforeValidator(_as_bytes)


@dataclasses.dataclass(frozen=True)
class Items(annotated_types.GroupedMetadata):
    """A list on the wire, a tuple in memory (a numpy array is taken), of lo..hi items. The
    length is checked before the items, so a list too long is refused without looking inside."""

    lo: int
    hi: int

    def __iter__(self) -> Iterator[Any]:
        yield annotated_types.MinLen(self.lo)
        yield annotated_types.MaxLen(self.hi)
        yield BeforeValidator(self._check)

    def _check(self, value: Any) -> Any:
        value = _as_list(value)
        if not self.lo <= len(value) <= self.hi:
            raise PydanticCustomError("range", "must have {lo}..{hi} items",
                                      {"lo": self.lo, "hi": self.hi})
        return value


@dataclasses.dataclass(frozen=True)
class Exactly(annotated_types.GroupedMetadata):
    """A list of exactly `count` items, refused as ``shape`` otherwise; with `flatten`, an array
    of `count` numbers (a 4x4 pose) counts as its row-major list."""

    count: int
    flatten: bool = False

    def __iter__(self) -> Iterator[Any]:
        yield annotated_types.MinLen(self.count)
        yield annotated_types.MaxLen(self.count)
        yield BeforeValidator(self._check)

    def _check(self, value: Any) -> Any:
        if self.flatten and isinstance(value, np.ndarray) and value.size == self.count:
            value = value.reshape(-1)
        value = _as_list(value)
        if len(value) != self.count:
            raise PydanticCustomError("shape", "must have {count} items", {"count": self.count})
        return value


@dataclasses.dataclass(frozen=True)
class KeyChunk(annotated_types.GroupedMetadata):
    """One Zenoh key chunk (`^[A-Za-z0-9_-]{1,64}$`), refused as `reason` otherwise."""

    reason: str

    def __iter__(self) -> Iterator[Any]:
        yield Strict()
        yield AfterValidator(self._check)
        yield WithJsonSchema({"type": "string", "pattern": f"^{_CHUNK_RE.pattern}$"})

    def _check(self, value: str) -> str:
        if not _CHUNK_RE.fullmatch(value):
            raise PydanticCustomError(self.reason, "must match {pattern}",
                                      {"pattern": _CHUNK_RE.pattern})
        return value


def _rigid(pose: tuple[float, ...]) -> tuple[float, ...]:
    try:
        validate_pose(np.asarray(pose, np.float64).reshape(4, 4))
    except GeometryError as exc:
        raise PydanticCustomError("range", "{detail}", {"detail": str(exc)}) from None
    return pose


def _strictly_ordered(box: tuple[float, ...]) -> tuple[float, ...]:
    x0, y0, x1, y1 = box
    if not (x0 < x1 and y0 < y1):
        raise PydanticCustomError("range", "must be [x0, y0, x1, y1] with x0 < x1, y0 < y1")
    return box


def _ordered(box: tuple[float, ...]) -> tuple[float, ...]:
    x0, y0, x1, y1 = box
    if not (x0 <= x1 and y0 <= y1):
        raise PydanticCustomError("range", "must be [x0, y0, x1, y1] with x0 <= x1, y0 <= y1")
    return box


RoverId = Annotated[str, KeyChunk("rover_id")]
"""A rover id: one key chunk; anything else is refused as ``rover_id``."""
InstanceId = Annotated[str, KeyChunk("range")]
"""An encoder's or a service instance's id: one key chunk."""
ModelId = Annotated[str, Chars(1, MAX_ID_CHARS)]
Text = Annotated[str, Chars(1, MAX_TEXT_CHARS)]
"""A question, or a text to embed."""
Seq = Annotated[int, IntIn(0, 2**63 - 1)]
StreamId = Annotated[int, IntIn(0, 2**63 - 1)]
Count = Annotated[int, IntIn(0, 2**63 - 1)]
Dim = Annotated[int, IntIn(1, MAX_EMBEDDING_DIM)]
"""The width of an embedding."""
TopK = Annotated[int, IntIn(1, MAX_TOP_K)]
ImageSide = Annotated[int, IntIn(1, MAX_IMAGE_SIDE_PX)]
Stamp = Annotated[float, FloatIn(0.0, MAX_STAMP_S)]
"""Seconds since an epoch (sensor or wall time)."""
Coord = Annotated[float, FloatIn(-MAX_COORD_M, MAX_COORD_M)]
"""A coordinate in metres."""
Resolution = Annotated[float, FloatIn(0.0, 1e4, positive=True)]
"""The side of a grid cell, in metres."""
HeatmapSide = Annotated[int, IntIn(1, MAX_HEATMAP_SIDE)]
Flag = Annotated[bool, Strict(), BeforeValidator(_python_scalar)]
Pose = Annotated[tuple[Coord, ...], Exactly(16, flatten=True), AfterValidator(_rigid)]
"""A rigid 4x4 transform as 16 floats, row-major; a 4x4 array is taken."""
Box = Annotated[tuple[Coord, ...], Exactly(4), AfterValidator(_strictly_ordered)]
"""[x0, y0, x1, y1] in metres with x0 < x1 and y0 < y1."""
Extent = Annotated[tuple[Coord, ...], Exactly(4), AfterValidator(_ordered)]
"""[x0, y0, x1, y1] in metres with x0 <= x1 and y0 <= y1."""
CounterName = Annotated[str, Chars(1, 64)]
TextDtype = Literal["float16", "float32"]


class _Converted:
    """Annotation of a field whose in-memory type belongs to another module (`Intrinsics`,
    `TileLayout`): it travels as the record `on_wire`, is validated as that, then `build` makes
    the value (its own errors refused as ``range``); `dump` turns a value back into the record."""

    def __init__(self, on_wire: Any, build: Callable[[Any], Any],
                 dump: Callable[[Any], dict[str, Any]]) -> None:
        self.on_wire, self.build, self.dump = on_wire, build, dump

    def __get_pydantic_core_schema__(self, source: Any,
                                     handler: pydantic.GetCoreSchemaHandler) -> Any:
        def from_value(value: Any) -> Any:
            return self.dump(value) if isinstance(value, source) else value

        def build(data: Any) -> Any:
            try:
                return self.build(data)
            except (ConfigError, GeometryError) as exc:
                raise PydanticCustomError("range", "{detail}", {"detail": str(exc)}) from None

        return core_schema.no_info_before_validator_function(
            from_value,
            core_schema.no_info_after_validator_function(build,
                                                         handler.generate_schema(self.on_wire)),
            serialization=core_schema.plain_serializer_function_ser_schema(self.dump))


_Focal = Annotated[float, FloatIn(0.0, 1e6, positive=True)]
_PrincipalPoint = Annotated[float, FloatIn(-1e6, 1e6)]
_Distortion = Annotated[float, FloatIn(-1e6, 1e6)]


@pydantic.with_config(ConfigDict(extra="forbid"))
class _IntrinsicsOnWire(TypedDict):
    fx: _Focal
    fy: _Focal
    cx: _PrincipalPoint
    cy: _PrincipalPoint
    width: ImageSide
    height: ImageSide
    distortion: Annotated[tuple[_Distortion, ...], Items(0, MAX_DISTORTION_COEFFS)]


def _dump_intrinsics(value: Intrinsics) -> dict[str, Any]:
    return {"fx": value.fx, "fy": value.fy, "cx": value.cx, "cy": value.cy,
            "width": value.width, "height": value.height, "distortion": list(value.distortion)}


CameraIntrinsics = Annotated[Intrinsics, _Converted(
    _IntrinsicsOnWire, lambda data: Intrinsics(**data), _dump_intrinsics)]
"""Pinhole intrinsics: {fx, fy, cx, cy, width, height, distortion} on the wire."""

_TileGrid = Annotated[int, IntIn(1, MAX_TILE_GRID)]
_ScaleOnWire = Annotated[tuple[Annotated[str, Chars(1, 32)], _TileGrid, _TileGrid,
                               Annotated[float, FloatIn(0.0, 1.0, positive=True)]], Exactly(4)]
"""[name, cols, rows, boost]"""


@pydantic.with_config(ConfigDict(extra="forbid"))
class _LayoutOnWire(TypedDict):
    width: ImageSide
    height: ImageSide
    scales: Annotated[tuple[_ScaleOnWire, ...], Items(1, MAX_TILE_SCALES)]


def _build_layout(data: dict[str, Any]) -> TileLayout:
    layout = TileLayout(width=data["width"], height=data["height"],
                        scales=tuple(TileScale(*scale) for scale in data["scales"]))
    if layout.tile_count > MAX_TILES:
        raise ConfigError(f"more than {MAX_TILES} tiles")
    return layout


def _dump_layout(value: TileLayout) -> dict[str, Any]:
    return {"width": value.width, "height": value.height,
            "scales": [[s.name, s.cols, s.rows, s.boost] for s in value.scales]}


Layout = Annotated[TileLayout, _Converted(_LayoutOnWire, _build_layout, _dump_layout)]
"""A TileLayout; its scales travel as [name, cols, rows, boost]."""


# --------------------------------------------------------------------------------------------
# Records and messages

_FIELD_ERRORS = frozenset({
    "missing", "extra_forbidden", "unexpected_keyword_argument", "unexpected_positional_argument",
    "missing_argument", "missing_keyword_only_argument", "missing_positional_only_argument",
    "multiple_argument_values",
})
_RANGE_ERRORS = frozenset({
    "greater_than", "greater_than_equal", "less_than", "less_than_equal", "finite_number",
    "string_too_short", "string_too_long", "bytes_too_short", "bytes_too_long", "too_short",
    "too_long", "string_pattern_mismatch",
})


def _reason_of(error: Any) -> str:
    """Our reason for one of pydantic's errors."""
    kind = error["type"]
    if kind in REASONS:  # raised here as PydanticCustomError(reason, ...)
        return kind
    if kind in _FIELD_ERRORS:
        return "fields"
    if kind in _RANGE_ERRORS:
        return "range"
    if kind.endswith("_type") or kind == "string_unicode":
        return "type"
    if kind == "literal_error":  # a closed set of strings: another string is out of range
        return "range" if isinstance(error.get("input"), str) else "type"
    if kind == "value_error":
        cause = error.get("ctx", {}).get("error")
        return cause.reason if isinstance(cause, WireError) else "range"
    return "internal"


def _record_of(fields_error: Any) -> tuple[Any, ...]:
    """Where the record is whose fields a "fields" error is about: pydantic's errors name the
    missing or extra field, ours (`_every_field`) the record."""
    loc = tuple(fields_error["loc"])
    return loc if fields_error["type"] == "fields" else loc[:-1]


def _wire_error(exc: pydantic.ValidationError) -> WireError:
    """The WireError of a refused record: its first error, in field order, except that a record
    with missing or extra fields is refused as "fields" before anything inside it is looked at
    (as `_Record.load` does for a message)."""
    errors = exc.errors(include_url=False)
    error = errors[0]
    for candidate in errors:
        if _reason_of(candidate) != "fields":
            continue
        record = _record_of(candidate)
        if error["loc"][:len(record)] == record and (
                _reason_of(error) != "fields" or len(record) < len(_record_of(error))):
            error = candidate
    reason = _reason_of(error)
    cause = error.get("ctx", {}).get("error")
    if isinstance(cause, WireError):
        return cause
    if reason == "internal":
        logger.error("pydantic error without a wire reason: %s", errors[:4])
    where = ".".join(str(part) for part in error["loc"])
    return WireError(reason, f"{where}: {error['msg']}" if where else error["msg"])


class _Record:
    """A frozen pydantic dataclass (`@_record`) whose fields are checked on construction and on
    decoding, the same way."""

    SPEC: ClassVar[dict[str, Any]] = {}
    """The declared fields in wire order: name -> pydantic's FieldInfo."""
    _FIELD_NAMES: ClassVar[frozenset[str]] = frozenset()
    __pydantic_validator__: ClassVar[Any]
    __pydantic_serializer__: ClassVar[Any]

    def __post_init__(self) -> None:
        self._validate()

    def _validate(self) -> None:
        """Checks across fields; records that have some override this."""

    def dump(self) -> dict[str, Any]:
        """The record as msgpack-ready data (lists, bytes, numbers, strings)."""
        return self.__pydantic_serializer__.to_python(self)

    @classmethod
    def load(cls, data: Any, path: str = "") -> Self:
        """Build from decoded msgpack data with exactly this record's fields."""
        where = path or cls.__name__
        if not isinstance(data, dict):
            raise WireError("type", f"{where} must be a map")
        if data.keys() != cls._FIELD_NAMES:
            missing = sorted(cls._FIELD_NAMES - data.keys())
            extra = sorted(repr(k)[:40] for k in data.keys() - cls._FIELD_NAMES)
            raise WireError("fields", f"{where}: missing {missing}, extra {extra}")
        try:
            return cls.__pydantic_validator__.validate_python(data)
        except pydantic.ValidationError as exc:
            raise _wire_error(exc) from None


class Message(_Record):
    """A top-level message: a type name, a byte limit and decoder limits of its own."""

    TYPE: ClassVar[str]
    MAX_BYTES: ClassVar[int] = 64 * 1024
    MAX_ARRAY_LEN: ClassVar[int] = 64
    MAX_ELEMENTS: ClassVar[int] = 256
    """Array items plus map entries allowed in one decoded payload (bounds amplification)."""


MESSAGE_TYPES: dict[str, type[Message]] = {}

R = TypeVar("R", bound=type[_Record])

_RECORD_CONFIG = ConfigDict(extra="forbid", revalidate_instances="never")


def _every_field(cls: type[_Record], data: Any) -> Any:
    """A nested record's map on the wire names every field, those with defaults too."""
    if isinstance(data, dict) and data.keys() != cls._FIELD_NAMES:
        raise PydanticCustomError("fields", "must have exactly the fields {names}",
                                  {"names": sorted(cls._FIELD_NAMES)})
    return data


def _has_defaults(cls: type) -> bool:
    """Whether a class body gives a field (not a ClassVar) a default."""
    return any(name in cls.__dict__ and "ClassVar" not in str(annotation)
               for name, annotation in inspect.get_annotations(cls).items())


@dataclass_transform(frozen_default=True, field_specifiers=(Field,))
def _record(cls: R) -> R:
    """Make a record class a frozen pydantic dataclass whose errors are WireErrors, check its
    declaration and register it when it is a message."""
    if not issubclass(cls, Message) and _has_defaults(cls):
        # `load` checks a message's keys itself; inside a message, a default would otherwise
        # fill in for a field the payload left out.
        cls._every_field = pydantic.model_validator(mode="before")(  # type: ignore[attr-defined]
            classmethod(_every_field))
    record = pydantic.dataclasses.dataclass(frozen=True, config=_RECORD_CONFIG)(cls)
    spec = dict(record.__pydantic_fields__)  # type: ignore[attr-defined]
    if {"v", "type"} & set(spec):
        raise TypeError(f"{cls.__name__}: 'v' and 'type' are the envelope's")
    record.SPEC = spec
    record._FIELD_NAMES = frozenset(spec)
    construct = record.__init__

    @functools.wraps(construct)
    def checked_init(self: Any, *args: Any, **kwargs: Any) -> None:
        try:
            construct(self, *args, **kwargs)
        except pydantic.ValidationError as exc:
            for error in exc.errors(include_url=False):
                if len(error["loc"]) <= 1 and error["type"] in _FIELD_ERRORS:
                    # Arguments that do not fit the signature: a bug of the caller, as with
                    # any dataclass.
                    raise TypeError(f"{cls.__name__}(): {error['msg']} "
                                    f"({'.'.join(map(str, error['loc']))})") from None
            raise _wire_error(exc) from None

    record.__init__ = checked_init  # type: ignore[method-assign]
    if issubclass(record, Message):
        if record.TYPE in MESSAGE_TYPES:
            raise TypeError(f"message type {record.TYPE} defined twice")
        MESSAGE_TYPES[record.TYPE] = record
    return record


def _png_header(data: bytes) -> tuple[int, int, int, int] | None:
    """(width, height, bit depth, colour type) from a PNG's IHDR, without decoding it."""
    if len(data) < 33 or not data.startswith(_PNG_SIGNATURE) or data[12:16] != b"IHDR":
        return None
    return (int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big"),
            data[24], data[25])


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's start-of-frame segment, without decoding it."""
    if len(data) < 4 or data[0] != 0xFF or data[1] != 0xD8:
        return None
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # segments without a length
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image or scan data before any frame header
            return None
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if length < 2:
            return None
        if marker in _JPEG_SOF_MARKERS:
            if length < 8 or i + 9 > n:
                return None
            height = int.from_bytes(data[i + 5:i + 7], "big")
            width = int.from_bytes(data[i + 7:i + 9], "big")
            return width, height
        i += 2 + length
    return None


def _check_png16(data: bytes, width: int, height: int, what: str) -> None:
    header = _png_header(data)
    if header != (width, height, 16, 0):
        raise WireError("image", f"{what} must be a {width}x{height} 16-bit grey PNG, "
                                 f"header says {header}")


def _decode_png16(data: bytes, width: int, height: int, what: str) -> NDArray[np.uint16]:
    _check_png16(data, width, height, what)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.dtype != np.uint16 or image.shape != (height, width):
        raise WireError("image", f"{what} does not decode to a {width}x{height} uint16 image")
    return image


def _encode_png16(image: NDArray[np.uint16], what: str) -> bytes:
    ok, buffer = cv2.imencode(".png", image)
    if not ok:
        raise WireError("image", f"could not encode {what} as PNG")
    return buffer.tobytes()


class FrameImages(NamedTuple):
    """The encoded images of one frame, as `Frame` carries them."""

    rgb_jpeg: bytes
    depth_png: bytes
    class_png: bytes | None


def encode_frame_images(rgb: NDArray[np.uint8], depth_m: NDArray[np.floating],
                        depth_units_per_m: float,
                        class_image: NDArray[np.integer] | None = None,
                        jpeg_quality: int = 90) -> FrameImages:
    """JPEG colour, 16-bit PNG depth (metres * units_per_m, rounded, clipped to 65535; NaN and
    non-positive depths become 0 = no reading) and, for simulated frames, a 16-bit PNG of class
    ids. `rgb` is H x W x 3 uint8 in RGB order; all images must have the same H x W."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise WireError("shape", f"rgb must be H x W x 3 uint8, got {rgb.shape} {rgb.dtype}")
    size = rgb.shape[:2]
    if depth_m.shape != size:
        raise WireError("shape", f"depth {depth_m.shape} does not match rgb {size}")
    if not (math.isfinite(depth_units_per_m) and depth_units_per_m > 0):
        raise WireError("range", "depth_units_per_m must be a positive number")
    if not 1 <= jpeg_quality <= 100:
        raise WireError("range", "jpeg_quality must lie in [1, 100]")
    ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]),
                            [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:
        raise WireError("image", "could not encode rgb as JPEG")
    with np.errstate(invalid="ignore", over="ignore"):
        scaled = np.asarray(depth_m, np.float64) * depth_units_per_m
    scaled = np.nan_to_num(scaled, nan=0.0, posinf=65535.0, neginf=0.0)
    raw_depth = np.clip(np.rint(scaled), 0, 65535).astype(np.uint16)
    class_png = None
    if class_image is not None:
        if class_image.shape != size:
            raise WireError("shape", f"class image {class_image.shape} does not match rgb {size}")
        ids = np.asarray(class_image)
        if not np.issubdtype(ids.dtype, np.integer) or (ids.size and (
                int(ids.min()) < 0 or int(ids.max()) > 65535)):
            raise WireError("range", "class ids must be integers in [0, 65535]")
        class_png = _encode_png16(ids.astype(np.uint16), "class image")
    return FrameImages(jpeg.tobytes(), _encode_png16(raw_depth, "depth"), class_png)


_FRAME_MAX_BYTES = 32 * 1024 * 1024


@_record
class Frame(Message):
    """One RGB-D frame from a rover, with its odometry pose at the sensor stamp.

    `odom_T_camera` is the camera optical frame in the rover's odometry frame (16 floats,
    row-major; a 4x4 array is accepted and flattened). Depth is a 16-bit PNG of
    `depth_units_per_m` units per metre, 0 = no reading. `class_png` (16-bit class ids) and
    `class_names` come only from the simulator. Image sizes must equal the intrinsics' size: the
    headers are checked here, the pixels when decoded.
    """

    TYPE: ClassVar[str] = "frame"
    MAX_BYTES: ClassVar[int] = _FRAME_MAX_BYTES
    MAX_ARRAY_LEN: ClassVar[int] = MAX_CLASS_NAMES
    MAX_ELEMENTS: ClassVar[int] = 2 * MAX_CLASS_NAMES

    rover_id: RoverId
    seq: Seq
    stamp_s: Stamp
    intrinsics: CameraIntrinsics
    depth_units_per_m: Annotated[float, FloatIn(0.0, 1e6, positive=True)]
    odom_T_camera: Pose
    rgb_jpeg: Annotated[bytes, MaxBytes(_FRAME_MAX_BYTES)]
    depth_png: Annotated[bytes, MaxBytes(_FRAME_MAX_BYTES)]
    class_png: Annotated[bytes, MaxBytes(_FRAME_MAX_BYTES)] | None = None
    class_names: Annotated[tuple[Annotated[str, Chars(1, MAX_CLASS_NAME_CHARS)], ...],
                           Items(0, MAX_CLASS_NAMES)] = ()
    stream_id: StreamId = 0
    """Drawn at random by each bridge process: (rover_id, stream_id, seq) names a frame, so the
    frames of a rebooted rover, whose seq starts over, are not taken for duplicates."""

    def _validate(self) -> None:
        if self.class_png is None and self.class_names:
            raise WireError("fields", "class_names without class_png")
        width, height = self.intrinsics.width, self.intrinsics.height
        if _jpeg_size(self.rgb_jpeg) != (width, height):
            raise WireError("image", f"rgb_jpeg must be a {width}x{height} JPEG, "
                                     f"header says {_jpeg_size(self.rgb_jpeg)}")
        _check_png16(self.depth_png, width, height, "depth_png")
        if self.class_png is not None:
            _check_png16(self.class_png, width, height, "class_png")

    def odom_T_camera_matrix(self) -> NDArray[np.float64]:
        return np.asarray(self.odom_T_camera, np.float64).reshape(4, 4)

    def decode_rgb(self) -> NDArray[np.uint8]:
        """H x W x 3 uint8 in RGB order, or WireError("image")."""
        width, height = self.intrinsics.width, self.intrinsics.height
        image = cv2.imdecode(np.frombuffer(self.rgb_jpeg, np.uint8), cv2.IMREAD_COLOR)
        if image is None or image.dtype != np.uint8 or image.shape != (height, width, 3):
            raise WireError("image", f"rgb_jpeg does not decode to {width}x{height} colour")
        return np.ascontiguousarray(image[:, :, ::-1])

    def decode_depth_m(self) -> NDArray[np.float32]:
        """H x W metres, NaN where there is no reading, or WireError("image")."""
        raw = _decode_png16(self.depth_png, self.intrinsics.width, self.intrinsics.height,
                            "depth_png")
        return decode_depth(raw, self.depth_units_per_m)

    def decode_class_image(self) -> NDArray[np.int32] | None:
        """H x W int32 class ids (simulated frames), None when the frame has none."""
        if self.class_png is None:
            return None
        raw = _decode_png16(self.class_png, self.intrinsics.width, self.intrinsics.height,
                            "class_png")
        return raw.astype(np.int32)


_TILES_MAX_BYTES = 16 * 1024 * 1024


@_record
class TileEmbeddings(Message):
    """The encoder's tile embeddings of one frame (seq, stamp_s refer to that frame).

    `embeddings` is T x dim little-endian float16, T = `layout.tile_count`, tiles in layout order.
    """

    TYPE: ClassVar[str] = "tile_embeddings"
    MAX_BYTES: ClassVar[int] = _TILES_MAX_BYTES

    rover_id: RoverId
    seq: Seq
    stamp_s: Stamp
    model_id: ModelId
    dim: Dim
    layout: Layout
    embeddings: Annotated[bytes, MaxBytes(_TILES_MAX_BYTES)]
    encoder_id: InstanceId
    encode_ms: Annotated[float, FloatIn(0.0, 1e7)]
    stream_id: StreamId = 0
    """The frame's `stream_id`."""

    def _validate(self) -> None:
        expected = self.layout.tile_count * self.dim * 2
        if len(self.embeddings) != expected:
            raise WireError("shape", f"embeddings hold {len(self.embeddings)} bytes, {expected} "
                                     f"needed for {self.layout.tile_count} x {self.dim} float16")
        if not np.all(np.isfinite(np.frombuffer(self.embeddings, "<f2"))):
            raise WireError("range", "embeddings must be finite")

    @classmethod
    def build(cls, *, rover_id: str, seq: int, stamp_s: float, model_id: str, layout: TileLayout,
              embeddings: NDArray[np.floating], encoder_id: str,
              encode_ms: float, stream_id: int = 0) -> TileEmbeddings:
        """From a (layout.tile_count, dim) float array."""
        array = np.asarray(embeddings)
        if array.ndim != 2 or array.shape[0] != layout.tile_count:
            raise WireError("shape", f"embeddings {array.shape} do not match "
                                     f"{layout.tile_count} tiles")
        return cls(rover_id=rover_id, seq=seq, stamp_s=stamp_s, model_id=model_id,
                   dim=int(array.shape[1]), layout=layout,
                   embeddings=array.astype("<f2").tobytes(), encoder_id=encoder_id,
                   encode_ms=encode_ms, stream_id=stream_id)

    def embeddings_array(self) -> NDArray[np.float32]:
        """(T, dim) float32."""
        return (np.frombuffer(self.embeddings, "<f2").astype(np.float32)
                .reshape(self.layout.tile_count, self.dim))


@_record
class MapCorrection(Message):
    """A new map <- odom transform for a rover (a loop closure or relocalisation).

    It applies to the rover's evidence stamped at or after `applies_from_s` (sensor time); None
    means all of that rover's evidence.
    """

    TYPE: ClassVar[str] = "map_correction"

    rover_id: RoverId
    stamp_s: Stamp
    map_T_odom: Pose
    applies_from_s: Stamp | None = None

    def map_T_odom_matrix(self) -> NDArray[np.float64]:
        return np.asarray(self.map_T_odom, np.float64).reshape(4, 4)


@_record
class MapUpdate(Message):
    """Published by the mapper after fusing one frame.

    `fused_wall_s` is the mapper's wall clock at fusion; `latency_ms` is fused_wall_s minus the
    frame's stamp, given only when the rover's sensor clock is wall time (None otherwise). It may
    be negative when the rover's clock runs ahead.
    """

    TYPE: ClassVar[str] = "map_update"

    rover_id: RoverId
    seq: Seq
    stamp_s: Stamp
    cells_updated: Count
    cells_stm: Count
    cells_ltm: Count
    fused_wall_s: Stamp
    latency_ms: Annotated[float, FloatIn(-1e9, 1e9)] | None = None


_TEXT_DTYPES = {"float16": "<f2", "float32": "<f4"}


@_record
class TextEmbeddingRequest(Message):
    """Texts to embed (1..64 of them, 1..1000 characters each)."""

    TYPE: ClassVar[str] = "text_embedding_request"
    MAX_BYTES: ClassVar[int] = MAX_TEXTS * MAX_STR_BYTES + 1024

    texts: Annotated[tuple[Text, ...], Items(1, MAX_TEXTS)]


_TEXT_REPLY_MAX_BYTES = MAX_TEXTS * MAX_EMBEDDING_DIM * 4 + 1024


@_record
class TextEmbeddingReply(Message):
    """`count` x `dim` unit embeddings, little-endian `dtype` ("float16" or "float32")."""

    TYPE: ClassVar[str] = "text_embedding_reply"
    MAX_BYTES: ClassVar[int] = _TEXT_REPLY_MAX_BYTES

    model_id: ModelId
    dim: Dim
    dtype: TextDtype
    count: Annotated[int, IntIn(1, MAX_TEXTS)]
    embeddings: Annotated[bytes, MaxBytes(_TEXT_REPLY_MAX_BYTES)]

    def _validate(self) -> None:
        numpy_dtype = np.dtype(_TEXT_DTYPES[self.dtype])
        expected = self.count * self.dim * numpy_dtype.itemsize
        if len(self.embeddings) != expected:
            raise WireError("shape", f"embeddings hold {len(self.embeddings)} bytes, "
                                     f"{self.count} x {self.dim} {self.dtype} need {expected}")
        if not np.all(np.isfinite(np.frombuffer(self.embeddings, numpy_dtype))):
            raise WireError("range", "embeddings must be finite")

    @classmethod
    def build(cls, model_id: str, embeddings: NDArray[np.floating],
              dtype: str = "float32") -> TextEmbeddingReply:
        """From a (count, dim) float array."""
        array = np.asarray(embeddings)
        if array.ndim != 2:
            raise WireError("shape", f"embeddings must be (count, dim), got {array.shape}")
        if dtype not in _TEXT_DTYPES:
            raise WireError("range", f"dtype must be one of {list(_TEXT_DTYPES)}")
        return cls(model_id=model_id, dim=int(array.shape[1]), dtype=dtype,
                   count=int(array.shape[0]),
                   embeddings=array.astype(_TEXT_DTYPES[dtype]).tobytes())

    def embeddings_array(self) -> NDArray[np.float32]:
        """(count, dim) float32."""
        return (np.frombuffer(self.embeddings, _TEXT_DTYPES[self.dtype]).astype(np.float32)
                .reshape(self.count, self.dim))


@_record
class HeatmapGrid(_Record):
    """The raster a heatmap is asked on: `width` x `height` pixels of `cell_m` metres whose
    lower-left corner is `origin_m`. A pixel holds the best heat of the map cells whose centres
    fall in it (NaN where none does), so a coarse grid shows every peak of the cells it
    covers: an XYZ tile or an overview of a big map, without one value per cell."""

    origin_m: Annotated[tuple[Coord, ...], Exactly(2)]
    cell_m: Resolution
    width: HeatmapSide
    height: HeatmapSide

    def _validate(self) -> None:
        if self.width * self.height > MAX_HEATMAP_CELLS:
            raise WireError("range", f"a heatmap grid of more than {MAX_HEATMAP_CELLS} cells")

    def box_m(self) -> tuple[float, float, float, float]:
        """[x0, y0, x1, y1] that the grid covers."""
        x0, y0 = self.origin_m
        return (x0, y0, x0 + self.width * self.cell_m, y0 + self.height * self.cell_m)


@_record
class ScoreRequest(Message):
    """Score the map against one text embedding (`dim` little-endian float32).

    `region_m` = [x0, y0, x1, y1] in map metres restricts scoring; None scores everything.
    `heatmap_grid` asks for a picture instead of an answer: the heatmap on that grid, of the
    cells in the grid's box, and no targets (an XYZ tile; None: targets, and with
    `include_heatmap` one value per map cell over the scored cells' bounding box).
    """

    TYPE: ClassVar[str] = "score_request"
    MAX_BYTES: ClassVar[int] = MAX_EMBEDDING_DIM * 4 + 1024

    text_embedding: Annotated[bytes, MaxBytes(MAX_EMBEDDING_DIM * 4)]
    dim: Dim
    memory: Memory
    top_k: TopK
    region_m: Box | None
    include_heatmap: Flag
    heatmap_grid: HeatmapGrid | None = None

    def _validate(self) -> None:
        if len(self.text_embedding) != self.dim * 4:
            raise WireError("shape", f"text_embedding holds {len(self.text_embedding)} bytes, "
                                     f"dim {self.dim} float32 needs {self.dim * 4}")
        if not np.all(np.isfinite(np.frombuffer(self.text_embedding, "<f4"))):
            raise WireError("range", "text_embedding must be finite")

    @classmethod
    def build(cls, embedding: NDArray[np.floating], *, memory: str = "fused", top_k: int = 5,
              region_m: Sequence[float] | None = None, include_heatmap: bool = False,
              heatmap_grid: HeatmapGrid | None = None) -> ScoreRequest:
        """From a 1-D float array."""
        vector = np.asarray(embedding)
        if vector.ndim != 1:
            raise WireError("shape", f"text embedding must be 1-D, got {vector.shape}")
        return cls(text_embedding=vector.astype("<f4").tobytes(), dim=int(vector.shape[0]),
                   memory=memory, top_k=top_k,
                   region_m=None if region_m is None else tuple(region_m),
                   include_heatmap=include_heatmap, heatmap_grid=heatmap_grid)

    def embedding_array(self) -> NDArray[np.float32]:
        """(dim,) float32."""
        return np.frombuffer(self.text_embedding, "<f4").astype(np.float32)


@_record
class TextQueryRequest(Message):
    """Ask the query service a question in words; it answers with a `ScoreReply`.

    The same question as `ScoreRequest`, with the text in place of its embedding: the query
    service embeds it (through an encoder) and scores it (through the mapper), so a client needs
    no model. `region_m` = [x0, y0, x1, y1] in map metres, None for the whole map.
    """

    TYPE: ClassVar[str] = "text_query_request"
    MAX_BYTES: ClassVar[int] = MAX_STR_BYTES + 1024

    text: Text
    memory: Memory = "fused"
    top_k: TopK = 5
    region_m: Box | None = None
    include_heatmap: Flag = False
    heatmap_grid: HeatmapGrid | None = None


@_record
class Target(_Record):
    """A navigation target: a cell centre in map metres, its score, its confidence and the
    calibrated probability that it is the thing asked for (shared/calibration.py)."""

    x_m: Coord
    y_m: Coord
    score: Annotated[float, FloatIn(-1e6, 1e6)]
    confidence: Annotated[float, FloatIn(0.0, 1.0)]
    memory: Memory
    probability: Annotated[float, FloatIn(0.0, 1.0)]


@_record
class Heatmap(_Record):
    """Scores on a grid: `values` is height x width little-endian float32, row-major, NaN where
    unobserved; values[iy, ix] is the cell whose lower-left corner is
    origin_m + (ix, iy) * resolution_m (nav2's convention)."""

    origin_m: Annotated[tuple[Coord, ...], Exactly(2)]
    resolution_m: Resolution
    width: HeatmapSide
    height: HeatmapSide
    values: Annotated[bytes, MaxBytes(MAX_HEATMAP_CELLS * 4)]

    def _validate(self) -> None:
        cells = self.width * self.height
        if cells > MAX_HEATMAP_CELLS:
            raise WireError("range", f"heatmap has more than {MAX_HEATMAP_CELLS} cells")
        if len(self.values) != cells * 4:
            raise WireError("shape", f"values hold {len(self.values)} bytes, "
                                     f"{self.height} x {self.width} float32 need {cells * 4}")
        if np.any(np.isinf(np.frombuffer(self.values, "<f4"))):
            raise WireError("range", "heatmap values must be finite or NaN")

    @classmethod
    def build(cls, origin_m: Sequence[float], resolution_m: float,
              values: NDArray[np.floating]) -> Heatmap:
        """From a (height, width) float array."""
        grid = np.asarray(values)
        if grid.ndim != 2:
            raise WireError("shape", f"heatmap must be 2-D, got {grid.shape}")
        return cls(origin_m=tuple(origin_m), resolution_m=resolution_m, width=int(grid.shape[1]),
                   height=int(grid.shape[0]), values=grid.astype("<f4").tobytes())

    def array(self) -> NDArray[np.float32]:
        """(height, width) float32, NaN where unobserved."""
        return (np.frombuffer(self.values, "<f4").astype(np.float32)
                .reshape(self.height, self.width))


@_record
class TargetDirections(_Record):
    """Each target's cell direction S / |S| (`scoring.cell_directions`), `dim` little-endian
    float16 per target in target order (zero where a cell holds no vector)."""

    dim: Dim
    values: Annotated[bytes, MaxBytes(MAX_TOP_K * MAX_EMBEDDING_DIM * 2)]

    def _validate(self) -> None:
        if len(self.values) % (2 * self.dim):
            raise WireError("shape", f"directions hold {len(self.values)} bytes, not a whole "
                                     f"number of {self.dim} float16")
        if not np.all(np.isfinite(np.frombuffer(self.values, "<f2"))):
            raise WireError("range", "directions must be finite")

    @classmethod
    def build(cls, vectors: NDArray[np.floating]) -> TargetDirections:
        """From a (targets, dim) float array."""
        grid = np.asarray(vectors)
        if grid.ndim != 2:
            raise WireError("shape", f"directions must be 2-D, got {grid.shape}")
        return cls(dim=int(grid.shape[1]), values=grid.astype("<f2").tobytes())

    def array(self) -> NDArray[np.float32]:
        """(targets, dim) float32."""
        return np.frombuffer(self.values, "<f2").astype(np.float32).reshape(-1, self.dim)


@_record
class ScoreReply(Message):
    """Targets (best first) and optionally a heatmap; map_stamp_s None when the map is empty.
    `found` says whether the best target's probability reaches the calibration's threshold:
    false when nothing like the query was seen (the targets are then the best of the rest).
    `directions` (a mapper's reply; None in the query service's) are the targets' cell
    directions: the mapper, which has no text model, gives each target the probability of
    its score and confidence alone, and the query service, which embeds the question and the
    negative phrases, gives it the probability with its agreement (shared/calibration.py)."""

    TYPE: ClassVar[str] = "score_reply"
    MAX_BYTES: ClassVar[int] = (MAX_HEATMAP_CELLS * 4 + MAX_TOP_K * MAX_EMBEDDING_DIM * 2
                                + 64 * 1024)
    MAX_ARRAY_LEN: ClassVar[int] = MAX_TOP_K
    MAX_ELEMENTS: ClassVar[int] = (2 + len(dataclasses.fields(Target))) * MAX_TOP_K + 64

    memory: Memory
    targets: Annotated[tuple[Target, ...], Items(0, MAX_TOP_K)]
    heatmap: Heatmap | None
    cells_scored: Count
    map_stamp_s: Stamp | None
    found: Flag
    directions: TargetDirections | None = None

    def _validate(self) -> None:
        if self.directions is not None and (
                len(self.directions.values) != 2 * self.directions.dim * len(self.targets)):
            raise WireError("shape", f"{len(self.targets)} targets need "
                                     f"{len(self.targets)} directions of {self.directions.dim}")


MAX_SHARD_SAMPLE = 4 * 1024 * 1024
MAX_HANDOVER_REGIONS = 4096
"""Most regions a shard names as being handed over."""
"""Most cosines one shard sends for a background quantile, per memory (16 MiB of float32)."""
ShardPhase = Literal["background", "answer", "directions"]
"""background: a shard's cosines for the quantile every shard's ranks take; answer: its best
candidates and heatmap ranked with the backgrounds given."""
Cosine = Annotated[float, FloatIn(-1.0, 1.0)]


@_record
class ShardScoreRequest(Message):
    """A question to every mapper shard at once (`Keys.shard_score(ANY)`), in two phases of one
    `request_id`: `background` asks each shard for the cosines of its cells (all of them, or an
    evenly strided sample on big maps), from which the query service takes the background
    quantile over the whole map; `answer` gives that background (`backgrounds`: one per
    memory of the pass, stm then ltm for ``fused``) and asks each shard for its best-ranked
    cells, so that the greedy, separated selection over all of them is the one map's;
    `directions` gives the merged targets' map cells (`target_cells`, little-endian int64 x
    and y) and asks each shard for the cell directions of those in its regions."""

    TYPE: ClassVar[str] = "shard_score_request"
    MAX_BYTES: ClassVar[int] = MAX_EMBEDDING_DIM * 4 + MAX_TOP_K * 16 + 1024

    request_id: InstanceId
    phase: ShardPhase
    text_embedding: Annotated[bytes, MaxBytes(MAX_EMBEDDING_DIM * 4)]
    dim: Dim
    memory: Memory
    top_k: TopK
    region_m: Box | None
    include_heatmap: Flag
    backgrounds: Annotated[tuple[Cosine, ...], Items(0, 2)]
    target_cells: Annotated[bytes, MaxBytes(MAX_TOP_K * 16)] = b""

    def _validate(self) -> None:
        if (self.phase == "directions") != bool(self.target_cells) \
                or len(self.target_cells) % 16:
            raise WireError("fields", "the directions phase, and it alone, takes target_cells "
                                      "(whole int64 x, y pairs)")
        if len(self.text_embedding) != self.dim * 4:
            raise WireError("shape", f"text_embedding holds {len(self.text_embedding)} bytes, "
                                     f"dim {self.dim} float32 needs {self.dim * 4}")
        if not np.all(np.isfinite(np.frombuffer(self.text_embedding, "<f4"))):
            raise WireError("range", "text_embedding must be finite")
        parts = 2 if self.memory == "fused" else 1
        if self.phase == "answer" and len(self.backgrounds) != parts:
            raise WireError("fields", f"an answer of {self.memory} needs {parts} backgrounds")
        if self.phase == "background" and self.backgrounds:
            raise WireError("fields", "the background phase takes no backgrounds")

    def embedding_array(self) -> NDArray[np.float32]:
        """(dim,) float32."""
        return np.frombuffer(self.text_embedding, "<f4").astype(np.float32)

    def target_cells_array(self) -> NDArray[np.int64]:
        """(n, 2) int64 map cells of the directions phase."""
        return np.frombuffer(self.target_cells, "<i8").astype(np.int64).reshape(-1, 2)


@_record
class ShardDirections(Message):
    """A shard's reply to the `directions` phase: of the targets' cells asked, those in its
    regions (`cells`, little-endian int64 x and y) and their cell directions (`directions`,
    in the same order; None where it owns none of them)."""

    TYPE: ClassVar[str] = "shard_directions"
    MAX_BYTES: ClassVar[int] = MAX_TOP_K * (16 + MAX_EMBEDDING_DIM * 2) + 1024

    shard_id: InstanceId
    request_id: InstanceId
    cells: Annotated[bytes, MaxBytes(MAX_TOP_K * 16)]
    directions: TargetDirections | None

    def _validate(self) -> None:
        count = len(self.cells) // 16
        if len(self.cells) % 16:
            raise WireError("shape", f"cells hold {len(self.cells)} bytes, not whole cells")
        held = 0 if self.directions is None else \
            len(self.directions.values) // (2 * self.directions.dim)
        if held != count:
            raise WireError("shape", f"{count} cells with {held} directions")

    def cells_array(self) -> NDArray[np.int64]:
        """(n, 2) int64 map cells."""
        return np.frombuffer(self.cells, "<i8").astype(np.int64).reshape(-1, 2)


@_record
class ShardBackground(Message):
    """A shard's cosines for the background quantile: per memory of the pass (stm then ltm
    for ``fused``), `cells` it owns and scored and `sample_counts` cosines of them, all
    concatenated in `cosines` (little-endian float32); `quantile` and `contrast_cells` are the
    shard's `QueryConfig` (target_contrast_quantile, target_contrast_cells), None where off;
    `extent_m` the box of its scored cells (None: it has none)."""

    TYPE: ClassVar[str] = "shard_background"
    MAX_BYTES: ClassVar[int] = 2 * MAX_SHARD_SAMPLE * 4 + 4096

    shard_id: InstanceId
    request_id: InstanceId
    cells: Annotated[tuple[Count, ...], Items(1, 2)]
    sample_counts: Annotated[tuple[Annotated[int, IntIn(0, MAX_SHARD_SAMPLE)], ...], Items(1, 2)]
    cosines: Annotated[bytes, MaxBytes(2 * MAX_SHARD_SAMPLE * 4)]
    quantile: Annotated[float, FloatIn(0.0, 1.0)] | None
    contrast_cells: Count | None
    extent_m: Extent | None
    map_stamp_s: Stamp | None

    def _validate(self) -> None:
        if len(self.cells) != len(self.sample_counts):
            raise WireError("fields", "one sample count per memory")
        if any(n > c for n, c in zip(self.sample_counts, self.cells, strict=True)):
            raise WireError("range", "more cosines sampled than cells")
        if len(self.cosines) != 4 * sum(self.sample_counts):
            raise WireError("shape", f"cosines hold {len(self.cosines)} bytes, "
                                     f"{sum(self.sample_counts)} float32 need "
                                     f"{4 * sum(self.sample_counts)}")

    def samples(self) -> list[NDArray[np.float32]]:
        """Each memory's cosines."""
        values = np.frombuffer(self.cosines, "<f4").astype(np.float32)
        bounds = np.cumsum((0, *self.sample_counts))
        return [values[a:b] for a, b in itertools.pairwise(bounds)]


@_record
class ShardCandidates(Message):
    """A shard's answer: its `count` best-ranked cells (map cells, int64 x and y) with their
    rank, heat and confidence (float32), all little-endian, ranked with the backgrounds the
    request gave; its heatmap (one value per cell over its cells' bounding box, NaN elsewhere)
    when asked; how many of its cells it scored; `target_separation_m` of its config."""

    TYPE: ClassVar[str] = "shard_candidates"
    MAX_BYTES: ClassVar[int] = MAX_HEATMAP_CELLS * 4 + 64 * MAX_TOP_K * 64 + 4096

    shard_id: InstanceId
    request_id: InstanceId
    count: Annotated[int, IntIn(0, 64 * MAX_TOP_K)]
    cells: Annotated[bytes, MaxBytes(64 * MAX_TOP_K * 16)]
    rank: Annotated[bytes, MaxBytes(64 * MAX_TOP_K * 4)]
    heat: Annotated[bytes, MaxBytes(64 * MAX_TOP_K * 4)]
    confidence: Annotated[bytes, MaxBytes(64 * MAX_TOP_K * 4)]
    heatmap: Heatmap | None
    cells_scored: Count
    resolution_m: Resolution
    target_separation_m: Annotated[float, FloatIn(0.0, 1e4)]
    map_stamp_s: Stamp | None
    region_cells: Annotated[int, IntIn(1, 2**31 - 1)] | None = None
    """The side in cells of the shard's regions (`ShardConfig`): the query service computes
    the owners too, and refuses to judge candidates by regions of another size."""
    handover_regions: Annotated[bytes, MaxBytes(MAX_HANDOVER_REGIONS * 16)] = b""
    """The regions (little-endian int64 x, y pairs) whose cells this shard is handing over
    to their new owner and that owner has not acknowledged (`CellMigration`): until then the
    owner answers there without them, and the answer is flagged."""

    def _validate(self) -> None:
        if len(self.handover_regions) % 16:
            raise WireError("shape", "handover_regions must be whole int64 x, y pairs")
        if len(self.cells) != 16 * self.count:
            raise WireError("shape", f"cells hold {len(self.cells)} bytes, {self.count} "
                                     f"cells need {16 * self.count}")
        for name in ("rank", "heat", "confidence"):
            values = getattr(self, name)
            if len(values) != 4 * self.count:
                raise WireError("shape", f"{name} holds {len(values)} bytes, {self.count} "
                                         f"float32 need {4 * self.count}")

    def arrays(self) -> tuple[NDArray[np.int64], NDArray[np.float32], NDArray[np.float32],
                              NDArray[np.float32]]:
        """(cells (count, 2), rank, heat, confidence)."""
        return (np.frombuffer(self.cells, "<i8").astype(np.int64).reshape(-1, 2),
                *(np.frombuffer(getattr(self, name), "<f4").astype(np.float32)
                  for name in ("rank", "heat", "confidence")))

    def handover_array(self) -> NDArray[np.int64]:
        """(n, 2) int64 regions being handed over."""
        return np.frombuffer(self.handover_regions, "<i8").astype(np.int64).reshape(-1, 2)


MAX_MIGRATION_CELLS = 4096
"""Most cells one `CellMigration` carries (a layer's cells for one owner go in several)."""
MIGRATED_STATE: tuple[tuple[str, str], ...] = (
    ("s_norm", "<f4"), ("weight", "<f4"), ("coherence_weight", "<f4"), ("count", "<u4"),
    ("viewpoints", "u1"), ("passes", "u1"), ("top_m", "<f2"), ("first_seen_s", "<f8"),
    ("last_seen_s", "<f8"), ("mean_seen_s", "<f8"))
"""A migrated cell's state besides its direction: every field of a chunk row (the mapper's
`cells.SCALAR_FIELDS`) but its slot's `local`, which the cell gives; each field's array
follows the last, in this order."""
_STATE_ITEMSIZE = sum(np.dtype(kind).itemsize for _, kind in MIGRATED_STATE)
_DIRECTION_ITEMSIZE = {"float16": 2, "float32": 4, "int8": 1}
LayerDtype = Literal["float16", "float32", "int8"]


@_record
class CellMigration(Message):
    """Cells of one layer (a rover's piece, named by its start, or its settled layers; one
    memory) that a correction moved into a region of another shard, with their full state,
    sent by the shard that held them to the region's owner (`Keys.shard_migrate`): `cells`
    (map-frame cells of the layer, little-endian int64 x, y), `direction` (the stored rows:
    float16, float32 or int8 codes), `code_scale` (int8's float32 scales, else empty) and
    `state` (`MIGRATED_STATE`'s arrays one after another). `map_T_layer` is the sender's
    placement of the layer: the receiver takes the cells only under the same one (else it
    has not seen the correction yet, and refuses until it has). `migration_id` names it for
    good: the sender keeps it in its map file until acknowledged and sends it again after a
    restart, so the receiver that holds that id already does not apply it twice."""

    TYPE: ClassVar[str] = "cell_migration"
    MAX_BYTES: ClassVar[int] = MAX_MIGRATION_CELLS * (16 + MAX_EMBEDDING_DIM * 4 + 64) + 4096

    migration_id: InstanceId
    sender: InstanceId
    receiver: InstanceId
    rover_id: RoverId
    memory: Literal["stm", "ltm"]
    settled: Flag
    piece_start_s: Stamp | None
    """The piece's first submap's start (None: the rover's first piece, which starts at the
    beginning of time); unused for the settled layers."""
    map_T_layer: Pose
    dim: Dim
    dtype: LayerDtype
    count: Annotated[int, IntIn(1, MAX_MIGRATION_CELLS)]
    cells: Annotated[bytes, MaxBytes(MAX_MIGRATION_CELLS * 16)]
    direction: Annotated[bytes, MaxBytes(MAX_MIGRATION_CELLS * MAX_EMBEDDING_DIM * 4)]
    code_scale: Annotated[bytes, MaxBytes(MAX_MIGRATION_CELLS * 4)]
    state: Annotated[bytes, MaxBytes(MAX_MIGRATION_CELLS * 64)]

    def _validate(self) -> None:
        n = self.count
        checks = (("cells", self.cells, 16 * n),
                  ("direction", self.direction, n * self.dim * _DIRECTION_ITEMSIZE[self.dtype]),
                  ("code_scale", self.code_scale, 4 * n if self.dtype == "int8" else 0),
                  ("state", self.state, n * _STATE_ITEMSIZE))
        for name, data, size in checks:
            if len(data) != size:
                raise WireError("shape", f"{name} holds {len(data)} bytes, {n} cells need {size}")
        if self.sender == self.receiver:
            raise WireError("fields", "a shard migrates cells to another shard, not itself")
        arrays = self.state_arrays()
        floats = [a for a in (*arrays.values(), self.direction_array(), self.code_scale_array())
                  if a.dtype.kind == "f"]
        if not all(np.all(np.isfinite(a)) for a in floats):
            raise WireError("range", "a migrated cell's values must be finite")
        cells = self.cells_array()
        if np.unique(cells, axis=0).shape[0] != n:
            raise WireError("fields", "a migration holds a cell twice")

    def cells_array(self) -> NDArray[np.int64]:
        """(count, 2) int64 layer cells."""
        return np.frombuffer(self.cells, "<i8").astype(np.int64).reshape(-1, 2)

    def direction_array(self) -> NDArray[np.generic]:
        """(count, dim) stored rows in the layer's dtype."""
        kind = {"float16": "<f2", "float32": "<f4", "int8": "i1"}[self.dtype]
        out = np.frombuffer(self.direction, kind).reshape(-1, self.dim)
        return out.astype(out.dtype.newbyteorder("="))

    def code_scale_array(self) -> NDArray[np.float32]:
        return np.frombuffer(self.code_scale, "<f4").astype(np.float32)

    def state_arrays(self) -> dict[str, NDArray[np.generic]]:
        """Each field of `MIGRATED_STATE`, (count,) in native byte order."""
        out, at = {}, 0
        for name, kind in MIGRATED_STATE:
            dt = np.dtype(kind)
            size = dt.itemsize * self.count
            out[name] = np.frombuffer(self.state[at:at + size], dt).astype(
                dt.newbyteorder("="))
            at += size
        return out

    def map_T_layer_matrix(self) -> NDArray[np.float64]:
        return np.asarray(self.map_T_layer, np.float64).reshape(4, 4)

    @classmethod
    def build(cls, *, migration_id: str, sender: str, receiver: str, rover_id: str,
              memory: str, settled: bool, piece_start_s: float | None,
              map_T_layer: NDArray[np.floating], cells: NDArray[np.integer],
              arrays: dict[str, NDArray[np.generic]]) -> CellMigration:
        """From a layer's cells and their chunk-row arrays (`direction`, `code_scale` where
        int8, and every field of `MIGRATED_STATE`)."""
        direction = np.asarray(arrays["direction"])
        dtype = {"f2": "float16", "f4": "float32", "i1": "int8"}.get(
            f"{direction.dtype.kind}{direction.dtype.itemsize}")
        if dtype is None or direction.ndim != 2:
            raise WireError("type", f"direction rows of {direction.dtype} cannot migrate")
        scale = (np.ascontiguousarray(arrays["code_scale"], "<f4").tobytes()
                 if dtype == "int8" else b"")
        return cls(
            migration_id=migration_id, sender=sender, receiver=receiver, rover_id=rover_id,
            memory=memory, settled=settled, piece_start_s=piece_start_s,
            map_T_layer=np.asarray(map_T_layer, np.float64), dim=int(direction.shape[1]),
            dtype=dtype, count=int(direction.shape[0]),
            cells=np.ascontiguousarray(cells, "<i8").tobytes(),
            direction=np.ascontiguousarray(direction, direction.dtype.newbyteorder("<"))
            .tobytes(), code_scale=scale,
            state=b"".join(np.ascontiguousarray(arrays[name], kind).tobytes()
                           for name, kind in MIGRATED_STATE))


MigrationStatus = Literal["applied", "duplicate", "refused"]
"""applied: committed to the receiver's map file now; duplicate: it held that id already
(committed before); refused: not taken (`reason`), the sender keeps the cells and asks again."""


@_record
class MigrationAck(Message):
    """A receiver's answer to a `CellMigration`: `applied` or `duplicate` once the cells are
    committed on its side (the sender may let them go), `refused` with a reason otherwise
    (``pose``: it has not seen the correction that moved them yet; ``layer``: it holds no
    such piece yet; ``shape``: another embedding width or dtype; ``no_map``: no map yet)."""

    TYPE: ClassVar[str] = "migration_ack"
    MAX_BYTES: ClassVar[int] = 1024

    migration_id: InstanceId
    receiver: InstanceId
    status: MigrationStatus
    cells: Count
    reason: Annotated[str, Chars(1, 64)] | None = None

    def _validate(self) -> None:
        if (self.status == "refused") != (self.reason is not None):
            raise WireError("fields", "a refusal, and it alone, gives a reason")


@_record
class MapStatsRequest(Message):
    """Ask the mapper for `MapStats`; it has no fields."""

    TYPE: ClassVar[str] = "map_stats_request"
    MAX_BYTES: ClassVar[int] = 1024


@_record
class RoverStats(_Record):
    """What the map holds from one rover; last_stamp_s None before its first fused frame.

    `placed` is False while the rover has no map <- odom (no configuration, no correction):
    its evidence is kept but answers no query. `submaps` counts its submaps not yet settled."""

    rover_id: RoverId
    frames_fused: Count
    last_stamp_s: Annotated[Stamp | None, Field(description="null before its first fused frame")]
    placed: Annotated[Flag, Field(description=(
        "false while the rover has no map <- odom (no configuration, no correction yet): its "
        "evidence is kept but answers no query"))] = True
    submaps: Annotated[Count, Field(description="its submaps not yet settled")] = 1


@_record
class MapStats(Message):
    """The map's extent (None when empty), cells per memory, rovers and model.

    `model_id` and `dim` are both None until the map has a model.
    """

    TYPE: ClassVar[str] = "map_stats"
    MAX_BYTES: ClassVar[int] = 512 * 1024
    MAX_ARRAY_LEN: ClassVar[int] = MAX_ROVERS
    # Each rover is an array header and its fields; the count follows RoverStats as it grows.
    MAX_ELEMENTS: ClassVar[int] = (1 + len(dataclasses.fields(RoverStats))) * MAX_ROVERS + 128

    extent_m: Extent | None
    cells: Annotated[dict[CounterName, Count], MaxLen(MAX_MEMORY_COUNTS)]
    rovers: Annotated[tuple[RoverStats, ...], Items(0, MAX_ROVERS)]
    last_update_s: Stamp | None
    model_id: ModelId | None
    dim: Dim | None

    def _validate(self) -> None:
        if (self.model_id is None) != (self.dim is None):
            raise WireError("fields", "model_id and dim must both be set or both be None")
        ids = [r.rover_id for r in self.rovers]
        if len(set(ids)) != len(ids):
            raise WireError("fields", "a rover is listed twice")


MAX_TRACK_POINTS = 2000
"""Most points of one rover's track in a `RoverPoses` answer."""


@_record
class RoverPosesRequest(Message):
    """Ask the mapper where each rover is and has been (`RoverPoses`): up to `max_points` of
    each track."""

    TYPE: ClassVar[str] = "rover_poses_request"
    MAX_BYTES: ClassVar[int] = 1024

    max_points: Annotated[int, IntIn(1, MAX_TRACK_POINTS)] = 500


@_record
class RoverTrack(_Record):
    """A rover's camera in the map frame at its newest fused frame (`stamp_s`, sensor time),
    its heading about z (0 = +x, counter-clockwise), and its recent track: `point_count`
    little-endian float32 (x, y) pairs in map metres, oldest first, the newest pose last."""

    rover_id: RoverId
    stamp_s: Stamp
    x_m: Coord
    y_m: Coord
    yaw_rad: Annotated[float, FloatIn(-math.pi - 1e-6, math.pi + 1e-6)]
    point_count: Annotated[int, IntIn(1, MAX_TRACK_POINTS)]
    points_m: Annotated[bytes, MaxBytes(MAX_TRACK_POINTS * 8)]

    def _validate(self) -> None:
        if len(self.points_m) != self.point_count * 8:
            raise WireError("shape", f"points_m holds {len(self.points_m)} bytes, "
                                     f"{self.point_count} float32 pairs need "
                                     f"{self.point_count * 8}")
        if not np.all(np.isfinite(np.frombuffer(self.points_m, "<f4"))):
            raise WireError("range", "track points must be finite")

    @classmethod
    def build(cls, *, rover_id: str, stamp_s: float, x_m: float, y_m: float, yaw_rad: float,
              points_m: NDArray[np.floating]) -> RoverTrack:
        """From an (n, 2) array of map-frame points."""
        points = np.asarray(points_m)
        if points.ndim != 2 or points.shape[1] != 2:
            raise WireError("shape", f"track points must be (n, 2), got {points.shape}")
        return cls(rover_id=rover_id, stamp_s=stamp_s, x_m=x_m, y_m=y_m, yaw_rad=yaw_rad,
                   point_count=int(points.shape[0]), points_m=points.astype("<f4").tobytes())

    def points_array(self) -> NDArray[np.float32]:
        """(point_count, 2) float32 map metres."""
        return np.frombuffer(self.points_m, "<f4").astype(np.float32).reshape(-1, 2)


@_record
class RoverPoses(Message):
    """Every rover the mapper has fused a frame of, placed in the map frame."""

    TYPE: ClassVar[str] = "rover_poses"
    MAX_BYTES: ClassVar[int] = MAX_ROVERS * (MAX_TRACK_POINTS * 8 + 512)
    MAX_ARRAY_LEN: ClassVar[int] = MAX_ROVERS
    MAX_ELEMENTS: ClassVar[int] = (1 + len(dataclasses.fields(RoverTrack))) * MAX_ROVERS + 64

    rovers: Annotated[tuple[RoverTrack, ...], Items(0, MAX_ROVERS)]

    def _validate(self) -> None:
        ids = [r.rover_id for r in self.rovers]
        if len(set(ids)) != len(ids):
            raise WireError("fields", "a rover is listed twice")


@_record
class LandmarksRequest(Message):
    """Ask the mapper for the LTM's landmarks (`Landmarks`); it has no fields."""

    TYPE: ClassVar[str] = "landmarks_request"
    MAX_BYTES: ClassVar[int] = 1024


@_record
class Landmarks(Message):
    """The LTM's cells in the map frame: `confidence` is a grid of their composed confidence
    (NaN where the LTM holds nothing; None when it is empty), `cells` how many it holds."""

    TYPE: ClassVar[str] = "landmarks"
    MAX_BYTES: ClassVar[int] = MAX_HEATMAP_CELLS * 4 + 1024

    cells: Count
    confidence: Heatmap | None


@_record
class ConfidenceRequest(Message):
    """Ask the mapper for one memory's composed confidence per map cell (`ConfidenceGrid`):
    what `crossmaps ros2-out` draws beside a view of that memory."""

    TYPE: ClassVar[str] = "confidence_request"
    MAX_BYTES: ClassVar[int] = 1024

    memory: Memory = "ltm"


@_record
class ConfidenceGrid(Message):
    """One memory's cells in the map frame (``fused``: both memories' layers composed, as
    the explorer's view composes them), as a grid of their composed confidence: NaN where the
    memory holds nothing, None when it is empty; `cells` how many it holds."""

    TYPE: ClassVar[str] = "confidence_grid"
    MAX_BYTES: ClassVar[int] = MAX_HEATMAP_CELLS * 4 + 1024

    memory: Memory
    cells: Count
    confidence: Heatmap | None


@_record
class HealthRequest(Message):
    """Ask a service for its `ServiceHealth`; it has no fields."""

    TYPE: ClassVar[str] = "health_request"
    MAX_BYTES: ClassVar[int] = 1024


@_record
class ServiceHealth(Message):
    """A service's counters: work done and payloads dropped, by reason (e.g. "drop.msgpack")."""

    TYPE: ClassVar[str] = "service_health"
    MAX_ELEMENTS: ClassVar[int] = MAX_COUNTERS + 16

    service: Service
    instance_id: InstanceId
    uptime_s: Annotated[float, FloatIn(0.0, MAX_STAMP_S)]
    rss_mb: Annotated[float, FloatIn(0.0, 1e7)]
    counters: Annotated[dict[CounterName, Count], MaxLen(MAX_COUNTERS)]


# --------------------------------------------------------------------------------------------
# Trajectory corrections: a rover's re-optimised path (one self-contained block)

MAX_TRAJECTORY_POSES = 4096
"""Most stamped poses one trajectory correction carries (an optimiser's keyframes; a longer
path goes as its newest poses)."""
_POSE_BYTES = 16 * 8


@_record
class TrajectoryCorrection(Message):
    """A rover's corrected trajectory: the map <- odom that places its evidence at each of
    strictly increasing sensor stamps (what a pose-graph optimiser knows after a loop closure:
    its keyframes' corrected poses, each times the inverse of the rover's odometry there).

    The mapper re-anchors every submap of the rover whose reference time lies within the
    stamps, interpolating on SE(3) between the nearest two; `stamp_s` is when the correction
    was made (the newest information wins where corrections overlap). `stamps_s` are
    little-endian float64s, `map_T_odom` 16 little-endian float64s per stamp (row-major 4x4
    rigid transforms).
    """

    TYPE: ClassVar[str] = "trajectory_correction"
    MAX_BYTES: ClassVar[int] = MAX_TRAJECTORY_POSES * (8 + _POSE_BYTES) + 4096

    rover_id: RoverId
    stamp_s: Stamp
    stamps_s: Annotated[bytes, MaxBytes(MAX_TRAJECTORY_POSES * 8)]
    map_T_odom: Annotated[bytes, MaxBytes(MAX_TRAJECTORY_POSES * _POSE_BYTES)]

    def _validate(self) -> None:
        if len(self.stamps_s) % 8 or len(self.map_T_odom) % _POSE_BYTES:
            raise WireError("shape", "stamps_s must hold float64s and map_T_odom 4x4 float64s")
        count = len(self.stamps_s) // 8
        if count == 0 or count != len(self.map_T_odom) // _POSE_BYTES:
            raise WireError("shape", "a trajectory needs one pose per stamp, at least one")
        stamps = self.stamps_array()
        if (not np.all(np.isfinite(stamps)) or np.any(stamps < 0)
                or np.any(stamps > MAX_STAMP_S)):
            raise WireError("range", f"stamps must be finite and within [0, {MAX_STAMP_S:g}]")
        if np.any(np.diff(stamps) <= 0):
            raise WireError("range", "stamps must increase strictly")
        for i, pose in enumerate(self.poses_array()):
            try:
                validate_pose(pose)
            except GeometryError as exc:
                raise WireError("range", f"map_T_odom[{i}]: {exc}") from None

    @classmethod
    def build(cls, *, rover_id: str, stamp_s: float, stamps_s: Sequence[float],
              map_T_odom: Sequence[NDArray[np.floating]]) -> TrajectoryCorrection:
        return cls(rover_id=rover_id, stamp_s=stamp_s,
                   stamps_s=np.asarray(stamps_s, "<f8").tobytes(),
                   map_T_odom=np.asarray(map_T_odom, "<f8").reshape(-1, 4, 4).tobytes())

    def stamps_array(self) -> NDArray[np.float64]:
        return np.frombuffer(self.stamps_s, "<f8").astype(np.float64)

    def poses_array(self) -> NDArray[np.float64]:
        """(n, 4, 4) map <- odom per stamp."""
        return np.frombuffer(self.map_T_odom, "<f8").astype(np.float64).reshape(-1, 4, 4)



# --------------------------------------------------------------------------------------------
# Codec

# --------------------------------------------------------------------------------------------
# Views (standing questions): the query service asks the mapper to keep answering them.

MAX_VIEWS = 1024
"""Most views a mapper keeps at once."""
MAX_VIEW_TEXTS = 8
"""Most texts one view asks about."""
MIN_VIEW_INTERVAL_S = 0.01
MAX_VIEW_INTERVAL_S = 3600.0
MIN_LEASE_S = 1.0
MAX_LEASE_S = 7 * 86400.0
ViewId = Annotated[str, KeyChunk("range")]
"""A view's id: one key chunk (it names the view's answer key)."""
Intent = Literal["inspect", "explore"]
"""inspect: where each text is; explore: where the map is thin (frontiers, weak cells)."""
INTENTS: tuple[str, ...] = get_args(Intent)
ViewOp = Literal["create", "get", "list", "delete"]
ExploreReason = Literal["frontier", "low_confidence", "single_view"]
"""Why an exploration target is one: it borders unobserved space; its cells are weakly
confident; its cells were seen from one viewpoint bin only."""
EXPLORE_REASONS: tuple[str, ...] = get_args(ExploreReason)


@_record
class ViewSpec(_Record):
    """A standing question: `texts` (none for an explorer's view) asked of `memory`, its
    `top_k` targets within `region_m` (None: the whole map), answered again when the map
    changes inside the region, at most every `min_interval_s`, for as long as its lease of
    `lease_s` (renewed by any use) runs."""

    texts: Annotated[tuple[Text, ...], Items(0, MAX_VIEW_TEXTS)]
    memory: Memory
    top_k: TopK
    region_m: Box | None
    intent: Intent
    min_interval_s: Annotated[float, FloatIn(MIN_VIEW_INTERVAL_S, MAX_VIEW_INTERVAL_S)]
    lease_s: Annotated[float, FloatIn(MIN_LEASE_S, MAX_LEASE_S)]

    def _validate(self) -> None:
        if self.intent == "inspect" and not self.texts:
            raise WireError("fields", "an inspect view needs at least one text")


_VIEW_SPEC_BYTES = MAX_VIEW_TEXTS * MAX_STR_BYTES + 512


@_record
class ViewRequest(Message):
    """Create, get, list or delete views. `create` carries the spec and, towards the mapper,
    the texts' embeddings (`dim` little-endian float32 each, in the order of `texts`; a
    client of the query service leaves them empty with `dim` 0); `view_id` names the view
    (for `create`, None lets the receiver choose one). `get` and `list` renew the leases of
    what they name."""

    TYPE: ClassVar[str] = "view_request"
    MAX_BYTES: ClassVar[int] = MAX_VIEW_TEXTS * MAX_EMBEDDING_DIM * 4 + _VIEW_SPEC_BYTES

    op: ViewOp
    view_id: ViewId | None = None
    spec: ViewSpec | None = None
    text_embeddings: Annotated[bytes, MaxBytes(MAX_VIEW_TEXTS * MAX_EMBEDDING_DIM * 4)] = b""
    dim: Annotated[int, IntIn(0, MAX_EMBEDDING_DIM)] = 0

    def _validate(self) -> None:
        if (self.op == "create") != (self.spec is not None):
            raise WireError("fields", "create, and only create, carries a spec")
        if self.op in ("get", "delete") and self.view_id is None:
            raise WireError("fields", f"{self.op} needs a view_id")
        if self.op == "list" and self.view_id is not None:
            raise WireError("fields", "list takes no view_id")
        if self.op != "create" and (self.text_embeddings or self.dim):
            raise WireError("fields", "only create carries embeddings")
        if self.text_embeddings or self.dim:
            texts = len(self.spec.texts) if self.spec is not None else 0
            if self.dim == 0 or len(self.text_embeddings) != texts * self.dim * 4:
                raise WireError("shape", f"text_embeddings hold {len(self.text_embeddings)} "
                                         f"bytes; {texts} texts of dim {self.dim} float32 "
                                         f"need {texts * self.dim * 4}")
            if not np.all(np.isfinite(np.frombuffer(self.text_embeddings, "<f4"))):
                raise WireError("range", "text_embeddings must be finite")

    def embeddings_array(self) -> NDArray[np.float32]:
        """(texts, dim) float32 (no rows without embeddings)."""
        if self.dim == 0:
            return np.zeros((0, 0), np.float32)
        return np.frombuffer(self.text_embeddings, "<f4").astype(np.float32).reshape(-1, self.dim)


@_record
class ViewInfo(_Record):
    """A view as its owner keeps it: its spec, how long its lease has left and the sequence
    number of its newest answer (0 before the first)."""

    view_id: ViewId
    spec: ViewSpec
    expires_in_s: Annotated[float, FloatIn(0.0, MAX_LEASE_S)]
    seq: Count


@_record
class ViewReply(Message):
    """The views a `ViewRequest` named (`list`: all of them; `delete`: the one deleted, or
    none when it did not exist)."""

    TYPE: ClassVar[str] = "view_reply"
    MAX_BYTES: ClassVar[int] = MAX_VIEWS * (_VIEW_SPEC_BYTES + 256)
    MAX_ARRAY_LEN: ClassVar[int] = MAX_VIEWS
    MAX_ELEMENTS: ClassVar[int] = MAX_VIEWS * (len(dataclasses.fields(ViewInfo))
                                               + len(dataclasses.fields(ViewSpec))
                                               + MAX_VIEW_TEXTS + 12) + 64

    views: Annotated[tuple[ViewInfo, ...], Items(0, MAX_VIEWS)]


@_record
class TextAnswer(_Record):
    """One text's targets in a view's answer, best first."""

    text: Text
    targets: Annotated[tuple[Target, ...], Items(0, MAX_TOP_K)]


@_record
class ExploreTarget(_Record):
    """Where an explorer should go, and why: the centre of a cluster of `cells` map cells of
    one `reason`, ranked by `priority` (higher first)."""

    x_m: Coord
    y_m: Coord
    reason: ExploreReason
    priority: Annotated[float, FloatIn(0.0, 1e9)]
    cells: Count


@_record
class ViewAnswer(Message):
    """A view's answer, published on `Keys.view_answer(view_id)` when it changed. `seq`
    counts the view's answers from 1; `stamp_s` is the map's sensor time (None while it is
    empty); `changed_wall_s` the wall time of the first change of the map this answer
    reflects (the fusion of a frame, a correction, the view's creation), so that a receiver
    can tell how long the push took."""

    TYPE: ClassVar[str] = "view_answer"
    MAX_BYTES: ClassVar[int] = MAX_VIEW_TEXTS * (MAX_STR_BYTES + MAX_TOP_K * 96) + 64 * 1024
    MAX_ARRAY_LEN: ClassVar[int] = MAX_TOP_K
    MAX_ELEMENTS: ClassVar[int] = (MAX_VIEW_TEXTS * (4 + (1 + len(dataclasses.fields(Target)))
                                                     * MAX_TOP_K)
                                   + (1 + len(dataclasses.fields(ExploreTarget))) * MAX_TOP_K
                                   + 64)

    view_id: ViewId
    seq: Annotated[int, IntIn(1, 2**63 - 1)]
    stamp_s: Stamp | None
    answers: Annotated[tuple[TextAnswer, ...], Items(0, MAX_VIEW_TEXTS)]
    explore: Annotated[tuple[ExploreTarget, ...], Items(0, MAX_TOP_K)]
    changed_wall_s: Stamp
    answered_wall_s: Stamp


M = TypeVar("M", bound=Message)


class _ElementBudgetError(Exception):
    """Raised inside msgpack's hooks when a payload decodes into too many elements."""


def _refuse_ext(code: int, data: bytes) -> Any:
    raise WireError("msgpack", f"ext type {code} refused")


def encoding_of(message_type: type[Message]) -> str:
    """The Zenoh encoding string of a message type, e.g. "application/msgpack;crossmaps.frame.v2"
    (wrap it in `zenoh.Encoding(...)` when putting)."""
    return f"{MSGPACK_ENCODING};crossmaps.{message_type.TYPE}.v{SCHEMA_VERSION}"


def encode(message: Message) -> bytes:
    """The msgpack payload of a message; WireError("too_large") past the type's byte limit."""
    if type(message) not in MESSAGE_TYPES.values():
        raise TypeError(f"not a wire message: {type(message).__name__}")
    payload = msgpack.packb({"v": SCHEMA_VERSION, "type": message.TYPE, **message.dump()},
                            use_bin_type=True)
    if len(payload) > message.MAX_BYTES:
        raise WireError("too_large", f"{message.TYPE} of {len(payload)} bytes exceeds "
                                     f"{message.MAX_BYTES}")
    return payload


def decode(payload: bytes | bytearray | memoryview, expected_type: type[M]) -> M:
    """A valid message of `expected_type` from untrusted bytes, or WireError (never anything else).

    Zenoh payloads: pass `sample.payload.to_bytes()`.
    """
    if expected_type not in MESSAGE_TYPES.values():
        raise TypeError(f"not a wire message type: {expected_type!r}")
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise WireError("type", "payload must be bytes")
    if len(payload) > expected_type.MAX_BYTES:
        raise WireError("too_large", f"{len(payload)} bytes exceeds {expected_type.MAX_BYTES} "
                                     f"for {expected_type.TYPE}")
    remaining = [expected_type.MAX_ELEMENTS]

    def spend(container: Any) -> Any:
        remaining[0] -= len(container)
        if remaining[0] < 0:
            raise _ElementBudgetError
        return container

    try:
        data = msgpack.unpackb(
            payload, raw=False, strict_map_key=True, max_str_len=MAX_STR_BYTES,
            max_bin_len=expected_type.MAX_BYTES, max_array_len=expected_type.MAX_ARRAY_LEN,
            max_map_len=MAX_MAP_LEN, max_ext_len=0, ext_hook=_refuse_ext, timestamp=0,
            list_hook=spend, object_hook=spend,
        )
    except _ElementBudgetError:
        raise WireError("too_large", f"more than {expected_type.MAX_ELEMENTS} elements") from None
    except Exception as exc:  # untrusted input: every decoder failure is a drop
        raise WireError("msgpack", type(exc).__name__) from None
    if not isinstance(data, dict):
        raise WireError("msgpack", "top level is not a map")
    version = data.pop("v", None)
    if type(version) is not int or version != SCHEMA_VERSION:
        raise WireError("schema_version", f"expected v={SCHEMA_VERSION}, got {version!r:.40}")
    message_type = data.pop("type", None)
    if message_type != expected_type.TYPE:
        raise WireError("message_type", f"expected {expected_type.TYPE}, got {message_type!r:.40}")
    try:
        return expected_type.load(data, expected_type.TYPE)
    except WireError:
        raise
    except Exception as exc:
        # A check that raised something else is a bug here; the payload is still refused.
        logger.exception("unexpected failure decoding %s", expected_type.TYPE)
        raise WireError("internal", type(exc).__name__) from None


class DropCounter:
    """Thread-safe counts of dropped payloads by reason (Zenoh callbacks run on its threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: collections.Counter[str] = collections.Counter()

    def add(self, reason: str, count: int = 1) -> None:
        with self._lock:
            self._counts[reason] += count

    def record(self, error: WireError) -> None:
        """Count a refused payload under its reason."""
        self.add(error.reason)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())


# --------------------------------------------------------------------------------------------
# Key expressions

_ROVER_KINDS = ("frame", "tiles", "correction", "alive", "trajectory")


class Keys:
    """Every key expression, under a prefix of one or more chunks (default "crossmaps").

    Rover and encoder ids are one chunk each; pass `ANY` to subscribe to all of them.
    """

    def __init__(self, prefix: str = DEFAULT_PREFIX) -> None:
        chunks = prefix.split("/") if isinstance(prefix, str) else []
        if not chunks or not all(_PREFIX_CHUNK_RE.fullmatch(c) for c in chunks):
            raise WireError("key", f"prefix must be '/'-separated chunks of "
                                   f"{_PREFIX_CHUNK_RE.pattern}: {prefix!r:.80}")
        self.prefix = prefix

    def _rover(self, rover_id: str, kind: str) -> str:
        if rover_id != ANY:
            validate_rover_id(rover_id)
        return f"{self.prefix}/rover/{rover_id}/{kind}"

    def frame(self, rover_id: str) -> str:
        return self._rover(rover_id, "frame")

    def tiles(self, rover_id: str) -> str:
        return self._rover(rover_id, "tiles")

    def correction(self, rover_id: str) -> str:
        return self._rover(rover_id, "correction")

    def trajectory(self, rover_id: str) -> str:
        """A rover's trajectory corrections (`TrajectoryCorrection`)."""
        return self._rover(rover_id, "trajectory")

    def rover_alive(self, rover_id: str) -> str:
        """Liveliness token of a rover's bridge."""
        return self._rover(rover_id, "alive")

    def map_update(self) -> str:
        return f"{self.prefix}/map/update"

    def map_stats(self) -> str:
        """Queryable: MapStatsRequest -> MapStats."""
        return f"{self.prefix}/map/stats"

    def map_score(self) -> str:
        """Queryable: ScoreRequest -> ScoreReply."""
        return f"{self.prefix}/map/score"

    def map_poses(self) -> str:
        """Queryable: RoverPosesRequest -> RoverPoses."""
        return f"{self.prefix}/map/poses"

    def map_landmarks(self) -> str:
        """Queryable: LandmarksRequest -> Landmarks."""
        return f"{self.prefix}/map/landmarks"

    def map_confidence(self) -> str:
        """Queryable: ConfidenceRequest -> ConfidenceGrid."""
        return f"{self.prefix}/map/confidence"

    def encoder_text(self) -> str:
        """Queryable: TextEmbeddingRequest -> TextEmbeddingReply."""
        return f"{self.prefix}/encoder/text"

    def encoder_alive(self, encoder_id: str) -> str:
        if encoder_id != ANY:
            _validate_instance_id(encoder_id, "encoder_id")
        return f"{self.prefix}/encoder/{encoder_id}/alive"

    def mapper_alive(self) -> str:
        return f"{self.prefix}/mapper/alive"

    def shard_alive(self, shard_id: str) -> str:
        """Liveliness token of a mapper shard (`ANY` for every shard's)."""
        if shard_id != ANY:
            _validate_instance_id(shard_id, "shard_id")
        return f"{self.prefix}/mapper/{shard_id}/alive"

    def shard_score(self, shard_id: str) -> str:
        """Queryable of a mapper shard: ShardScoreRequest -> ShardBackground or
        ShardCandidates (`ANY` to ask every shard at once)."""
        if shard_id != ANY:
            _validate_instance_id(shard_id, "shard_id")
        return f"{self.prefix}/mapper/{shard_id}/score"

    def shard_migrate(self, shard_id: str) -> str:
        """Queryable of a mapper shard: CellMigration -> MigrationAck (cells a correction
        moved into its regions, from the shard that held them)."""
        _validate_instance_id(shard_id, "shard_id")
        return f"{self.prefix}/mapper/{shard_id}/migrate"

    def query(self) -> str:
        """Queryable of the query service: TextQueryRequest -> ScoreReply."""
        return f"{self.prefix}/query"

    def views(self) -> str:
        """Queryable of the query service: ViewRequest (texts) -> ViewReply."""
        return f"{self.prefix}/views"

    def map_views(self) -> str:
        """Queryable of the mapper: ViewRequest (texts with their embeddings) -> ViewReply."""
        return f"{self.prefix}/map/views"

    def view_answer(self, view_id: str) -> str:
        """A view's answers (`ViewAnswer`), from an advanced publisher with a cache of one:
        a late subscriber gets the last. `ANY` for every view's."""
        if view_id != ANY:
            _validate_instance_id(view_id, "view_id")
        return f"{self.prefix}/view/{view_id}/answer"

    def view_id_from_key(self, key: str) -> str:
        """The view id in a concrete `view_answer` key, or WireError("key")."""
        head, tail = f"{self.prefix}/view/", "/answer"
        if not isinstance(key, str) or not key.startswith(head) or not key.endswith(tail):
            raise WireError("key", f"not a view answer key: {key!r:.120}")
        view_id = key[len(head):-len(tail)]
        if not _CHUNK_RE.fullmatch(view_id):
            raise WireError("key", f"bad view id in key: {key!r:.120}")
        return view_id

    def health(self, service: str, instance_id: str) -> str:
        """Queryable: HealthRequest -> ServiceHealth (`ANY` for either part to ask them all)."""
        if service != ANY and service not in SERVICES:
            raise WireError("key", f"unknown service {service!r:.40}")
        if instance_id != ANY:
            _validate_instance_id(instance_id, "instance_id")
        return f"{self.prefix}/health/{service}/{instance_id}"

    def rover_id_from_key(self, key: str) -> str:
        """The rover id in a concrete rover key (frame, tiles, correction, alive), or
        WireError("key")."""
        head = f"{self.prefix}/rover/"
        if not isinstance(key, str) or not key.startswith(head):
            raise WireError("key", f"not a rover key under {self.prefix!r}: {key!r:.120}")
        parts = key[len(head):].split("/")
        if len(parts) != 2 or parts[1] not in _ROVER_KINDS:
            raise WireError("key", f"not a rover key: {key!r:.120}")
        try:
            return validate_rover_id(parts[0])
        except WireError:
            raise WireError("key", f"bad rover id in key: {key!r:.120}") from None


def rover_id_from_key(key: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The rover id in a concrete rover key under `prefix`, or WireError("key")."""
    return Keys(prefix).rover_id_from_key(key)


def bench_codec(width: int = 640, height: int = 480, repeats: int = 20) -> dict[str, float]:
    """Milliseconds per operation of the frame codec on a synthetic width x height RGB-D frame
    (smooth colour, noisy depth), and the payload size: what a rover CPU pays per frame."""
    rng = np.random.default_rng(0)
    u = np.linspace(0, 255, width, dtype=np.float32)[None, :]
    v = np.linspace(0, 255, height, dtype=np.float32)[:, None]
    rgb = np.stack([u + 0 * v, v + 0 * u, (u + v) / 2], axis=2).astype(np.uint8)
    depth = (2.0 + 0.5 * np.sin(u / 40.0) + 0.01 * rng.normal(size=(height, width))
             ).astype(np.float32)
    intrinsics = Intrinsics.from_fov(width, height, 70.0)

    def timed(operation: Callable[[], Any]) -> tuple[Any, float]:
        start = time.perf_counter()
        for _ in range(repeats):
            result = operation()
        return result, (time.perf_counter() - start) * 1000.0 / repeats

    images, encode_images_ms = timed(lambda: encode_frame_images(rgb, depth, 1000.0))
    frame = Frame(rover_id="bench", seq=0, stamp_s=0.0, intrinsics=intrinsics,
                  depth_units_per_m=1000.0, odom_T_camera=np.eye(4), rgb_jpeg=images.rgb_jpeg,
                  depth_png=images.depth_png)
    payload, encode_ms = timed(lambda: encode(frame))
    decoded, decode_ms = timed(lambda: decode(payload, Frame))
    _, decode_rgb_ms = timed(decoded.decode_rgb)
    _, decode_depth_ms = timed(decoded.decode_depth_m)
    return {"width": width, "height": height, "payload_bytes": len(payload),
            "encode_images_ms": encode_images_ms, "encode_ms": encode_ms,
            "decode_ms": decode_ms, "decode_rgb_ms": decode_rgb_ms,
            "decode_depth_ms": decode_depth_ms}
