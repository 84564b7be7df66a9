"""Every message CrossMaps puts on the network, its codec, and every Zenoh key expression.

Nothing else in the code base spells a key or packs a payload, so no two services can disagree.

Messages are small frozen dataclasses. On the wire each one is a msgpack map
``{"v": SCHEMA_VERSION, "type": <name>, <field>: <value>, ...}`` with exactly the dataclass's
fields; units are in the field names; images travel as JPEG/PNG bytes and arrays as little-endian
bytes with their shape declared beside them. Nothing is ever pickled.

`decode(payload, expected_type)` is the one door from the network into the code: it is total (any
byte string gives either a valid message of the expected type or a `WireError`) and bounded (the
payload size is checked before decoding, msgpack runs with tight per-type limits and an element
budget, so a small payload cannot expand into a large object graph). Local construction runs the
same checks, so an invalid message can be neither sent nor received.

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

import abc
import collections
import logging
import math
import numbers
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import Any, ClassVar, NamedTuple, Self, TypeVar

import cv2
import msgpack
import numpy as np
from numpy.typing import NDArray

from crossmaps.shared.config import ConfigError, TileScale
from crossmaps.shared.geometry import GeometryError, Intrinsics, decode_depth, validate_pose
from crossmaps.shared.tiles import TileLayout

logger = logging.getLogger(__name__)

SCHEMA_VERSION = 1
DEFAULT_PREFIX = "crossmaps"
MSGPACK_ENCODING = "application/msgpack"
"""Zenoh encoding of every payload; `encoding_of` adds the message type and version as schema."""

REASONS = (
    "too_large", "msgpack", "schema_version", "message_type", "fields", "type", "range", "shape",
    "image", "rover_id", "key", "internal",
)

ANY = "*"
"""Wildcard for one key chunk: `Keys().frame(ANY)` selects the frames of every rover."""

MEMORIES = ("stm", "ltm", "fused")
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


# --------------------------------------------------------------------------------------------
# Field checks: each turns a wire value (or the equivalent Python value) into the field's
# in-memory value or raises WireError, and turns the in-memory value back into msgpack data.


class _Field(abc.ABC):
    @abc.abstractmethod
    def check(self, value: Any, path: str) -> Any:
        """The in-memory value of a wire or Python value, or WireError."""

    def dump(self, value: Any) -> Any:
        """The msgpack-ready form of a checked value."""
        return value


class _Str(_Field):
    def __init__(self, min_len: int, max_len: int, pattern: re.Pattern[str] | None = None,
                 reason: str = "range") -> None:
        self.min_len, self.max_len, self.pattern, self.reason = min_len, max_len, pattern, reason

    def check(self, value: Any, path: str) -> str:
        if not isinstance(value, str):
            raise WireError("type", f"{path} must be a string")
        if not self.min_len <= len(value) <= self.max_len:
            raise WireError(self.reason,
                            f"{path} must have {self.min_len}..{self.max_len} characters")
        if self.pattern is not None and not self.pattern.fullmatch(value):
            raise WireError(self.reason, f"{path} must match {self.pattern.pattern}")
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            raise WireError("type", f"{path} is not encodable as UTF-8") from None
        return str(value)


class _Int(_Field):
    def __init__(self, lo: int, hi: int) -> None:
        self.lo, self.hi = lo, hi

    def check(self, value: Any, path: str) -> int:
        if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Integral):
            raise WireError("type", f"{path} must be an integer")
        number = int(value)
        if not self.lo <= number <= self.hi:
            raise WireError("range", f"{path} must lie in [{self.lo}, {self.hi}]")
        return number


class _Float(_Field):
    """A finite float in [lo, hi]; `positive` excludes 0. Integers are accepted (some msgpack
    writers pack 1.0 as 1) and become floats."""

    def __init__(self, lo: float = -math.inf, hi: float = math.inf, positive: bool = False) -> None:
        self.lo, self.hi, self.positive = lo, hi, positive

    def check(self, value: Any, path: str) -> float:
        if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
            raise WireError("type", f"{path} must be a number")
        try:
            number = float(value)
        except (OverflowError, ValueError, TypeError):
            raise WireError("range", f"{path} is not representable as a float") from None
        if not math.isfinite(number):
            raise WireError("range", f"{path} must be finite")
        if not self.lo <= number <= self.hi or (self.positive and number <= 0.0):
            bound = "(0" if self.positive else f"[{self.lo}"
            raise WireError("range", f"{path} must lie in {bound}, {self.hi}]")
        return number


class _Bool(_Field):
    def check(self, value: Any, path: str) -> bool:
        if not isinstance(value, bool | np.bool_):
            raise WireError("type", f"{path} must be a boolean")
        return bool(value)


class _Bytes(_Field):
    def __init__(self, max_len: int) -> None:
        self.max_len = max_len

    def check(self, value: Any, path: str) -> bytes:
        if not isinstance(value, bytes | bytearray | memoryview):
            raise WireError("type", f"{path} must be bytes")
        data = bytes(value)
        if len(data) > self.max_len:
            raise WireError("range", f"{path} longer than {self.max_len} bytes")
        return data


class _OneOf(_Field):
    def __init__(self, choices: tuple[str, ...]) -> None:
        self.choices = choices

    def check(self, value: Any, path: str) -> str:
        if not isinstance(value, str):
            raise WireError("type", f"{path} must be a string")
        if value not in self.choices:
            raise WireError("range", f"{path} must be one of {list(self.choices)}")
        return value


class _Optional(_Field):
    def __init__(self, inner: _Field) -> None:
        self.inner = inner

    def check(self, value: Any, path: str) -> Any:
        return None if value is None else self.inner.check(value, path)

    def dump(self, value: Any) -> Any:
        return None if value is None else self.inner.dump(value)


class _Seq(_Field):
    """A list on the wire, a tuple in memory. A fixed length (min == max) is a shape."""

    def __init__(self, item: _Field, min_len: int, max_len: int) -> None:
        self.item, self.min_len, self.max_len = item, min_len, max_len

    def check(self, value: Any, path: str) -> tuple[Any, ...]:
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if not isinstance(value, list | tuple):
            raise WireError("type", f"{path} must be a list")
        if not self.min_len <= len(value) <= self.max_len:
            reason = "shape" if self.min_len == self.max_len else "range"
            raise WireError(reason, f"{path} must have {self.min_len}..{self.max_len} items")
        return tuple(self.item.check(v, f"{path}[{i}]") for i, v in enumerate(value))

    def dump(self, value: Any) -> list[Any]:
        return [self.item.dump(v) for v in value]


class _Pose(_Field):
    """A rigid 4x4 transform as 16 floats, row-major; accepts a 4x4 array."""

    _numbers = _Seq(_Float(-MAX_COORD_M, MAX_COORD_M), 16, 16)

    def check(self, value: Any, path: str) -> tuple[float, ...]:
        if isinstance(value, np.ndarray):
            value = value.reshape(-1) if value.size == 16 else value
        numbers16 = self._numbers.check(value, path)
        try:
            validate_pose(np.asarray(numbers16, np.float64).reshape(4, 4))
        except GeometryError as exc:
            raise WireError("range", f"{path}: {exc}") from None
        return numbers16


class _Box(_Field):
    """[x0, y0, x1, y1] in metres with x0 < x1 and y0 < y1 (or <= when not `strict`)."""

    def __init__(self, strict: bool) -> None:
        self.strict = strict
        self._numbers = _Seq(_Float(-MAX_COORD_M, MAX_COORD_M), 4, 4)

    def check(self, value: Any, path: str) -> tuple[float, ...]:
        x0, y0, x1, y1 = self._numbers.check(value, path)
        ordered = (x0 < x1 and y0 < y1) if self.strict else (x0 <= x1 and y0 <= y1)
        if not ordered:
            raise WireError("range", f"{path} must be [x0, y0, x1, y1] with x0 < x1, y0 < y1")
        return (x0, y0, x1, y1)


class _RecordField(_Field):
    def __init__(self, record: type[_Record]) -> None:
        self.record = record

    def check(self, value: Any, path: str) -> _Record:
        if isinstance(value, self.record):
            return value
        return self.record.load(value, path)

    def dump(self, value: Any) -> dict[str, Any]:
        return value.dump()


_INTRINSICS_KEYS = frozenset({"fx", "fy", "cx", "cy", "width", "height", "distortion"})


class _IntrinsicsField(_Field):
    _focal = _Float(0.0, 1e6, positive=True)
    _centre = _Float(-1e6, 1e6)
    _side = _Int(1, MAX_IMAGE_SIDE_PX)
    _distortion = _Seq(_Float(-1e6, 1e6), 0, MAX_DISTORTION_COEFFS)

    def check(self, value: Any, path: str) -> Intrinsics:
        if isinstance(value, Intrinsics):
            value = self.dump(value)
        data = _exact_map(value, _INTRINSICS_KEYS, path)
        try:
            return Intrinsics(
                fx=self._focal.check(data["fx"], f"{path}.fx"),
                fy=self._focal.check(data["fy"], f"{path}.fy"),
                cx=self._centre.check(data["cx"], f"{path}.cx"),
                cy=self._centre.check(data["cy"], f"{path}.cy"),
                width=self._side.check(data["width"], f"{path}.width"),
                height=self._side.check(data["height"], f"{path}.height"),
                distortion=self._distortion.check(data["distortion"], f"{path}.distortion"),
            )
        except GeometryError as exc:
            raise WireError("range", f"{path}: {exc}") from None

    def dump(self, value: Any) -> dict[str, Any]:
        return {"fx": value.fx, "fy": value.fy, "cx": value.cx, "cy": value.cy,
                "width": value.width, "height": value.height,
                "distortion": list(value.distortion)}


_LAYOUT_KEYS = frozenset({"width", "height", "scales"})


class _LayoutField(_Field):
    """A TileLayout; scales travel as [name, cols, rows, boost]."""

    _side = _Int(1, MAX_IMAGE_SIDE_PX)
    _name = _Str(1, 32)
    _grid = _Int(1, MAX_TILE_GRID)
    _boost = _Float(0.0, 1.0, positive=True)

    def check(self, value: Any, path: str) -> TileLayout:
        if isinstance(value, TileLayout):
            value = self.dump(value)
        data = _exact_map(value, _LAYOUT_KEYS, path)
        scales_raw = data["scales"]
        if not isinstance(scales_raw, list | tuple):
            raise WireError("type", f"{path}.scales must be a list")
        if not 1 <= len(scales_raw) <= MAX_TILE_SCALES:
            raise WireError("range", f"{path}.scales must have 1..{MAX_TILE_SCALES} scales")
        scales = []
        for i, raw in enumerate(scales_raw):
            where = f"{path}.scales[{i}]"
            if not isinstance(raw, list | tuple):
                raise WireError("type", f"{where} must be [name, cols, rows, boost]")
            if len(raw) != 4:
                raise WireError("shape", f"{where} must be [name, cols, rows, boost]")
            try:
                scales.append(TileScale(
                    name=self._name.check(raw[0], f"{where}.name"),
                    cols=self._grid.check(raw[1], f"{where}.cols"),
                    rows=self._grid.check(raw[2], f"{where}.rows"),
                    boost=self._boost.check(raw[3], f"{where}.boost"),
                ))
            except ConfigError as exc:
                raise WireError("range", f"{where}: {exc}") from None
        layout = TileLayout(width=self._side.check(data["width"], f"{path}.width"),
                            height=self._side.check(data["height"], f"{path}.height"),
                            scales=tuple(scales))
        if layout.tile_count > MAX_TILES:
            raise WireError("range", f"{path} has more than {MAX_TILES} tiles")
        return layout

    def dump(self, value: Any) -> dict[str, Any]:
        return {"width": value.width, "height": value.height,
                "scales": [[s.name, s.cols, s.rows, s.boost] for s in value.scales]}


class _Counts(_Field):
    """A small map name -> count (cells per memory, a service's counters)."""

    _key = _Str(1, 64)
    _count = _Int(0, 2**63 - 1)

    def __init__(self, max_entries: int = MAX_MEMORY_COUNTS) -> None:
        self.max_entries = max_entries

    def check(self, value: Any, path: str) -> dict[str, int]:
        if not isinstance(value, dict):
            raise WireError("type", f"{path} must be a map")
        if len(value) > self.max_entries:
            raise WireError("range", f"{path} has more than {self.max_entries} entries")
        return {self._key.check(k, f"{path} key"): self._count.check(v, f"{path}[{k!r}]")
                for k, v in value.items()}

    def dump(self, value: Any) -> dict[str, int]:
        return dict(value)


def _exact_map(value: Any, keys: frozenset[str], path: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise WireError("type", f"{path} must be a map")
    present = set(value)
    if present != keys:
        missing = sorted(keys - present)
        extra = sorted(repr(k)[:40] for k in present - keys)
        raise WireError("fields", f"{path}: missing {missing}, extra {extra}")
    return value


_ROVER_ID = _Str(1, 64, _CHUNK_RE, reason="rover_id")
_ENCODER_ID = _Str(1, 64, _CHUNK_RE)
_MODEL_ID = _Str(1, MAX_ID_CHARS)
_SEQ = _Int(0, 2**63 - 1)
_STREAM_ID = _Int(0, 2**63 - 1)
_STAMP = _Float(0.0, MAX_STAMP_S)
_COUNT = _Int(0, 2**63 - 1)
_DIM = _Int(1, MAX_EMBEDDING_DIM)
_COORD = _Float(-MAX_COORD_M, MAX_COORD_M)
_MEMORY = _OneOf(MEMORIES)


# --------------------------------------------------------------------------------------------
# Records and messages


class _Record:
    """A frozen dataclass whose fields are checked by `SPEC` on construction and on decoding."""

    SPEC: ClassVar[dict[str, _Field]] = {}

    def __post_init__(self) -> None:
        for name, spec in self.SPEC.items():
            object.__setattr__(self, name, spec.check(getattr(self, name), name))
        self._validate()

    def _validate(self) -> None:
        """Checks across fields; records that have some override this."""

    def dump(self) -> dict[str, Any]:
        """The record as msgpack-ready data (lists, bytes, numbers, strings)."""
        return {name: spec.dump(getattr(self, name)) for name, spec in self.SPEC.items()}

    @classmethod
    def load(cls, data: Any, path: str = "") -> Self:
        """Build from decoded msgpack data with exactly this record's fields."""
        checked = _exact_map(data, frozenset(cls.SPEC), path or cls.__name__)
        return cls(**checked)


class Message(_Record):
    """A top-level message: a type name, a byte limit and decoder limits of its own."""

    TYPE: ClassVar[str]
    MAX_BYTES: ClassVar[int] = 64 * 1024
    MAX_ARRAY_LEN: ClassVar[int] = 64
    MAX_ELEMENTS: ClassVar[int] = 256
    """Array items plus map entries allowed in one decoded payload (bounds amplification)."""


MESSAGE_TYPES: dict[str, type[Message]] = {}

R = TypeVar("R", bound=type[_Record])


def _record(cls: R) -> R:
    """Check that a record's SPEC names exactly its dataclass fields; register messages."""
    names = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    if names != set(cls.SPEC) or {"v", "type"} & names:
        raise TypeError(f"{cls.__name__}: SPEC does not match its fields")
    if issubclass(cls, Message):
        if cls.TYPE in MESSAGE_TYPES:
            raise TypeError(f"message type {cls.TYPE} defined twice")
        MESSAGE_TYPES[cls.TYPE] = cls
    return cls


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


@_record
@dataclass(frozen=True)
class Frame(Message):
    """One RGB-D frame from a rover, with its odometry pose at the sensor stamp.

    `odom_T_camera` is the camera optical frame in the rover's odometry frame (16 floats,
    row-major; a 4x4 array is accepted and flattened). Depth is a 16-bit PNG of
    `depth_units_per_m` units per metre, 0 = no reading. `class_png` (16-bit class ids) and
    `class_names` come only from the simulator. Image sizes must equal the intrinsics' size: the
    headers are checked here, the pixels when decoded.
    """

    TYPE: ClassVar[str] = "frame"
    MAX_BYTES: ClassVar[int] = 32 * 1024 * 1024
    MAX_ARRAY_LEN: ClassVar[int] = MAX_CLASS_NAMES
    MAX_ELEMENTS: ClassVar[int] = 2 * MAX_CLASS_NAMES
    SPEC: ClassVar[dict[str, _Field]] = {
        "rover_id": _ROVER_ID,
        "seq": _SEQ,
        "stamp_s": _STAMP,
        "intrinsics": _IntrinsicsField(),
        "depth_units_per_m": _Float(0.0, 1e6, positive=True),
        "odom_T_camera": _Pose(),
        "rgb_jpeg": _Bytes(MAX_BYTES),
        "depth_png": _Bytes(MAX_BYTES),
        "class_png": _Optional(_Bytes(MAX_BYTES)),
        "class_names": _Seq(_Str(1, MAX_CLASS_NAME_CHARS), 0, MAX_CLASS_NAMES),
        "stream_id": _STREAM_ID,
    }

    rover_id: str
    seq: int
    stamp_s: float
    intrinsics: Intrinsics
    depth_units_per_m: float
    odom_T_camera: tuple[float, ...]
    rgb_jpeg: bytes
    depth_png: bytes
    class_png: bytes | None = None
    class_names: tuple[str, ...] = ()
    stream_id: int = 0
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


@_record
@dataclass(frozen=True)
class TileEmbeddings(Message):
    """The encoder's tile embeddings of one frame (seq, stamp_s refer to that frame).

    `embeddings` is T x dim little-endian float16, T = `layout.tile_count`, tiles in layout order.
    """

    TYPE: ClassVar[str] = "tile_embeddings"
    MAX_BYTES: ClassVar[int] = 16 * 1024 * 1024
    SPEC: ClassVar[dict[str, _Field]] = {
        "rover_id": _ROVER_ID,
        "seq": _SEQ,
        "stamp_s": _STAMP,
        "model_id": _MODEL_ID,
        "dim": _DIM,
        "layout": _LayoutField(),
        "embeddings": _Bytes(MAX_BYTES),
        "encoder_id": _ENCODER_ID,
        "encode_ms": _Float(0.0, 1e7),
        "stream_id": _STREAM_ID,
    }

    rover_id: str
    seq: int
    stamp_s: float
    model_id: str
    dim: int
    layout: TileLayout
    embeddings: bytes
    encoder_id: str
    encode_ms: float
    stream_id: int = 0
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
@dataclass(frozen=True)
class MapCorrection(Message):
    """A new map <- odom transform for a rover (a loop closure or relocalisation).

    It applies to the rover's evidence stamped at or after `applies_from_s` (sensor time); None
    means all of that rover's evidence.
    """

    TYPE: ClassVar[str] = "map_correction"
    SPEC: ClassVar[dict[str, _Field]] = {
        "rover_id": _ROVER_ID,
        "stamp_s": _STAMP,
        "map_T_odom": _Pose(),
        "applies_from_s": _Optional(_STAMP),
    }

    rover_id: str
    stamp_s: float
    map_T_odom: tuple[float, ...]
    applies_from_s: float | None = None

    def map_T_odom_matrix(self) -> NDArray[np.float64]:
        return np.asarray(self.map_T_odom, np.float64).reshape(4, 4)


@_record
@dataclass(frozen=True)
class MapUpdate(Message):
    """Published by the mapper after fusing one frame.

    `fused_wall_s` is the mapper's wall clock at fusion; `latency_ms` is fused_wall_s minus the
    frame's stamp, given only when the rover's sensor clock is wall time (None otherwise). It may
    be negative when the rover's clock runs ahead.
    """

    TYPE: ClassVar[str] = "map_update"
    SPEC: ClassVar[dict[str, _Field]] = {
        "rover_id": _ROVER_ID,
        "seq": _SEQ,
        "stamp_s": _STAMP,
        "cells_updated": _COUNT,
        "cells_stm": _COUNT,
        "cells_ltm": _COUNT,
        "fused_wall_s": _STAMP,
        "latency_ms": _Optional(_Float(-1e9, 1e9)),
    }

    rover_id: str
    seq: int
    stamp_s: float
    cells_updated: int
    cells_stm: int
    cells_ltm: int
    fused_wall_s: float
    latency_ms: float | None = None


_TEXT_DTYPES = {"float16": "<f2", "float32": "<f4"}


@_record
@dataclass(frozen=True)
class TextEmbeddingRequest(Message):
    """Texts to embed (1..64 of them, 1..1000 characters each)."""

    TYPE: ClassVar[str] = "text_embedding_request"
    MAX_BYTES: ClassVar[int] = MAX_TEXTS * MAX_STR_BYTES + 1024
    SPEC: ClassVar[dict[str, _Field]] = {
        "texts": _Seq(_Str(1, MAX_TEXT_CHARS), 1, MAX_TEXTS),
    }

    texts: tuple[str, ...]


@_record
@dataclass(frozen=True)
class TextEmbeddingReply(Message):
    """`count` x `dim` unit embeddings, little-endian `dtype` ("float16" or "float32")."""

    TYPE: ClassVar[str] = "text_embedding_reply"
    MAX_BYTES: ClassVar[int] = MAX_TEXTS * MAX_EMBEDDING_DIM * 4 + 1024
    SPEC: ClassVar[dict[str, _Field]] = {
        "model_id": _MODEL_ID,
        "dim": _DIM,
        "dtype": _OneOf(tuple(_TEXT_DTYPES)),
        "count": _Int(1, MAX_TEXTS),
        "embeddings": _Bytes(MAX_BYTES),
    }

    model_id: str
    dim: int
    dtype: str
    count: int
    embeddings: bytes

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
@dataclass(frozen=True)
class ScoreRequest(Message):
    """Score the map against one text embedding (`dim` little-endian float32).

    `region_m` = [x0, y0, x1, y1] in map metres restricts scoring; None scores everything.
    """

    TYPE: ClassVar[str] = "score_request"
    MAX_BYTES: ClassVar[int] = MAX_EMBEDDING_DIM * 4 + 1024
    SPEC: ClassVar[dict[str, _Field]] = {
        "text_embedding": _Bytes(MAX_EMBEDDING_DIM * 4),
        "dim": _DIM,
        "memory": _MEMORY,
        "top_k": _Int(1, MAX_TOP_K),
        "region_m": _Optional(_Box(strict=True)),
        "include_heatmap": _Bool(),
    }

    text_embedding: bytes
    dim: int
    memory: str
    top_k: int
    region_m: tuple[float, ...] | None
    include_heatmap: bool

    def _validate(self) -> None:
        if len(self.text_embedding) != self.dim * 4:
            raise WireError("shape", f"text_embedding holds {len(self.text_embedding)} bytes, "
                                     f"dim {self.dim} float32 needs {self.dim * 4}")
        if not np.all(np.isfinite(np.frombuffer(self.text_embedding, "<f4"))):
            raise WireError("range", "text_embedding must be finite")

    @classmethod
    def build(cls, embedding: NDArray[np.floating], *, memory: str = "fused", top_k: int = 5,
              region_m: Sequence[float] | None = None,
              include_heatmap: bool = False) -> ScoreRequest:
        """From a 1-D float array."""
        vector = np.asarray(embedding)
        if vector.ndim != 1:
            raise WireError("shape", f"text embedding must be 1-D, got {vector.shape}")
        return cls(text_embedding=vector.astype("<f4").tobytes(), dim=int(vector.shape[0]),
                   memory=memory, top_k=top_k,
                   region_m=None if region_m is None else tuple(region_m),
                   include_heatmap=include_heatmap)

    def embedding_array(self) -> NDArray[np.float32]:
        """(dim,) float32."""
        return np.frombuffer(self.text_embedding, "<f4").astype(np.float32)


@_record
@dataclass(frozen=True)
class TextQueryRequest(Message):
    """Ask the query service a question in words; it answers with a `ScoreReply`.

    The same question as `ScoreRequest`, with the text in place of its embedding: the query
    service embeds it (through an encoder) and scores it (through the mapper), so a client needs
    no model. `region_m` = [x0, y0, x1, y1] in map metres, None for the whole map.
    """

    TYPE: ClassVar[str] = "text_query_request"
    MAX_BYTES: ClassVar[int] = MAX_STR_BYTES + 1024
    SPEC: ClassVar[dict[str, _Field]] = {
        "text": _Str(1, MAX_TEXT_CHARS),
        "memory": _MEMORY,
        "top_k": _Int(1, MAX_TOP_K),
        "region_m": _Optional(_Box(strict=True)),
        "include_heatmap": _Bool(),
    }

    text: str
    memory: str = "fused"
    top_k: int = 5
    region_m: tuple[float, ...] | None = None
    include_heatmap: bool = False


@_record
@dataclass(frozen=True)
class Target(_Record):
    """A navigation target: a cell centre in map metres, its score and its confidence."""

    SPEC: ClassVar[dict[str, _Field]] = {
        "x_m": _COORD,
        "y_m": _COORD,
        "score": _Float(-1e6, 1e6),
        "confidence": _Float(0.0, 1.0),
        "memory": _MEMORY,
    }

    x_m: float
    y_m: float
    score: float
    confidence: float
    memory: str


@_record
@dataclass(frozen=True)
class Heatmap(_Record):
    """Scores on a grid: `values` is height x width little-endian float32, row-major, NaN where
    unobserved; values[iy, ix] is the cell whose lower-left corner is
    origin_m + (ix, iy) * resolution_m (nav2's convention)."""

    SPEC: ClassVar[dict[str, _Field]] = {
        "origin_m": _Seq(_COORD, 2, 2),
        "resolution_m": _Float(0.0, 1e4, positive=True),
        "width": _Int(1, MAX_HEATMAP_SIDE),
        "height": _Int(1, MAX_HEATMAP_SIDE),
        "values": _Bytes(MAX_HEATMAP_CELLS * 4),
    }

    origin_m: tuple[float, ...]
    resolution_m: float
    width: int
    height: int
    values: bytes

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
@dataclass(frozen=True)
class ScoreReply(Message):
    """Targets (best first) and optionally a heatmap; map_stamp_s None when the map is empty."""

    TYPE: ClassVar[str] = "score_reply"
    MAX_BYTES: ClassVar[int] = MAX_HEATMAP_CELLS * 4 + 64 * 1024
    MAX_ARRAY_LEN: ClassVar[int] = MAX_TOP_K
    MAX_ELEMENTS: ClassVar[int] = 8 * MAX_TOP_K + 64
    SPEC: ClassVar[dict[str, _Field]] = {
        "memory": _MEMORY,
        "targets": _Seq(_RecordField(Target), 0, MAX_TOP_K),
        "heatmap": _Optional(_RecordField(Heatmap)),
        "cells_scored": _COUNT,
        "map_stamp_s": _Optional(_STAMP),
    }

    memory: str
    targets: tuple[Target, ...]
    heatmap: Heatmap | None
    cells_scored: int
    map_stamp_s: float | None


@_record
@dataclass(frozen=True)
class MapStatsRequest(Message):
    """Ask the mapper for `MapStats`; it has no fields."""

    TYPE: ClassVar[str] = "map_stats_request"
    MAX_BYTES: ClassVar[int] = 1024
    SPEC: ClassVar[dict[str, _Field]] = {}


@_record
@dataclass(frozen=True)
class RoverStats(_Record):
    """What the map holds from one rover; last_stamp_s None before its first fused frame.

    `placed` is False while the rover has no map <- odom (no configuration, no correction):
    its evidence is kept but answers no query. `submaps` counts its submaps not yet settled."""

    SPEC: ClassVar[dict[str, _Field]] = {
        "rover_id": _ROVER_ID,
        "frames_fused": _COUNT,
        "last_stamp_s": _Optional(_STAMP),
        "placed": _Bool(),
        "submaps": _COUNT,
    }

    rover_id: str
    frames_fused: int
    last_stamp_s: float | None
    placed: bool = True
    submaps: int = 1


@_record
@dataclass(frozen=True)
class MapStats(Message):
    """The map's extent (None when empty), cells per memory, rovers and model.

    `model_id` and `dim` are both None until the map has a model.
    """

    TYPE: ClassVar[str] = "map_stats"
    MAX_BYTES: ClassVar[int] = 512 * 1024
    MAX_ARRAY_LEN: ClassVar[int] = MAX_ROVERS
    MAX_ELEMENTS: ClassVar[int] = 4 * MAX_ROVERS + 128
    SPEC: ClassVar[dict[str, _Field]] = {
        "extent_m": _Optional(_Box(strict=False)),
        "cells": _Counts(),
        "rovers": _Seq(_RecordField(RoverStats), 0, MAX_ROVERS),
        "last_update_s": _Optional(_STAMP),
        "model_id": _Optional(_MODEL_ID),
        "dim": _Optional(_DIM),
    }

    extent_m: tuple[float, ...] | None
    cells: dict[str, int]
    rovers: tuple[RoverStats, ...]
    last_update_s: float | None
    model_id: str | None
    dim: int | None

    def _validate(self) -> None:
        if (self.model_id is None) != (self.dim is None):
            raise WireError("fields", "model_id and dim must both be set or both be None")
        ids = [r.rover_id for r in self.rovers]
        if len(set(ids)) != len(ids):
            raise WireError("fields", "a rover is listed twice")


SERVICES = ("bridge", "encoder", "mapper", "query")
MAX_COUNTERS = 128


@_record
@dataclass(frozen=True)
class HealthRequest(Message):
    """Ask a service for its `ServiceHealth`; it has no fields."""

    TYPE: ClassVar[str] = "health_request"
    MAX_BYTES: ClassVar[int] = 1024
    SPEC: ClassVar[dict[str, _Field]] = {}


@_record
@dataclass(frozen=True)
class ServiceHealth(Message):
    """A service's counters: work done and payloads dropped, by reason (e.g. "drop.msgpack")."""

    TYPE: ClassVar[str] = "service_health"
    MAX_ELEMENTS: ClassVar[int] = MAX_COUNTERS + 16
    SPEC: ClassVar[dict[str, _Field]] = {
        "service": _OneOf(SERVICES),
        "instance_id": _ENCODER_ID,
        "uptime_s": _Float(0.0, MAX_STAMP_S),
        "rss_mb": _Float(0.0, 1e7),
        "counters": _Counts(MAX_COUNTERS),
    }

    service: str
    instance_id: str
    uptime_s: float
    rss_mb: float
    counters: dict[str, int]


# --------------------------------------------------------------------------------------------
# Trajectory corrections: a rover's re-optimised path (one self-contained block)

MAX_TRAJECTORY_POSES = 4096
"""Most stamped poses one trajectory correction carries (an optimiser's keyframes; a longer
path goes as its newest poses)."""
_POSE_BYTES = 16 * 8


@_record
@dataclass(frozen=True)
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
    SPEC: ClassVar[dict[str, _Field]] = {
        "rover_id": _ROVER_ID,
        "stamp_s": _STAMP,
        "stamps_s": _Bytes(MAX_TRAJECTORY_POSES * 8),
        "map_T_odom": _Bytes(MAX_TRAJECTORY_POSES * _POSE_BYTES),
    }

    rover_id: str
    stamp_s: float
    stamps_s: bytes
    map_T_odom: bytes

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


def trajectory_key(keys: Keys, rover_id: str) -> str:
    """Where a rover's trajectory corrections go: `<prefix>/rover/<id>/trajectory`."""
    return keys._rover(rover_id, "trajectory")


# --------------------------------------------------------------------------------------------
# Codec

M = TypeVar("M", bound=Message)


class _ElementBudgetError(Exception):
    """Raised inside msgpack's hooks when a payload decodes into too many elements."""


def _refuse_ext(code: int, data: bytes) -> Any:
    raise WireError("msgpack", f"ext type {code} refused")


def encoding_of(message_type: type[Message]) -> str:
    """The Zenoh encoding string of a message type, e.g. "application/msgpack;crossmaps.frame.v1"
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
        return trajectory_key(self, rover_id)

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

    def encoder_text(self) -> str:
        """Queryable: TextEmbeddingRequest -> TextEmbeddingReply."""
        return f"{self.prefix}/encoder/text"

    def encoder_alive(self, encoder_id: str) -> str:
        if encoder_id != ANY:
            _ENCODER_ID.check(encoder_id, "encoder_id")
        return f"{self.prefix}/encoder/{encoder_id}/alive"

    def mapper_alive(self) -> str:
        return f"{self.prefix}/mapper/alive"

    def query(self) -> str:
        """Queryable of the query service: TextQueryRequest -> ScoreReply."""
        return f"{self.prefix}/query"

    def health(self, service: str, instance_id: str) -> str:
        """Queryable: HealthRequest -> ServiceHealth (`ANY` for either part to ask them all)."""
        if service != ANY and service not in SERVICES:
            raise WireError("key", f"unknown service {service!r:.40}")
        if instance_id != ANY:
            _ENCODER_ID.check(instance_id, "instance_id")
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
