"""What every bridge source yields, the source interface, and the registry by URI scheme.

A source turns a recording or a simulator into `SourceFrame`s: colour, metric depth, intrinsics
and the camera's odometry pose at the sensor stamp. Frames that cannot be paired with depth or a
pose within the configured gaps are counted in `stats()` and skipped, never guessed.

Sources open by URI, `open_source("tum:/data/fr1_xyz", max_pose_gap_s=0.01)`: the scheme picks the
backend (one module each, imported only when asked for, so the rover installs only what it uses),
the rest is the backend's target, and keyword options fill the backend's config dataclass.
"""

from __future__ import annotations

import abc
import bisect
import dataclasses
import importlib
import logging
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Self

import numpy as np
from numpy.typing import NDArray

from crossmaps.shared import wire
from crossmaps.shared.geometry import Intrinsics, matrix_to_quaternion, quaternion_to_matrix, slerp

logger = logging.getLogger(__name__)


class SourceError(RuntimeError):
    """A source that cannot be opened or read (missing files, ambiguous topics, bad options)."""


@dataclass(frozen=True)
class SourceFrame:
    """One RGB-D frame as a source delivers it.

    `depth_units_per_m` is the depth PNG scale to use on the wire (the recording's own scale where
    it has one, so no precision is lost). `map_T_odom`, when set, is a map <- odom correction to
    publish with this frame (simulated loop closures, SLAM's map -> odom, the configured initial
    placement), made at `correction_stamp_s` (the frame's stamp when None) and valid for the
    evidence stamped from `applies_from_s` on (None: all of the rover's evidence).
    `trajectory`, when set, is a corrected trajectory to publish with this frame: the map <- odom
    at increasing stamps (a re-optimised path), made at `trajectory_stamp_s` (the frame's stamp
    when None).
    """

    seq: int
    stamp_s: float
    rgb: NDArray[np.uint8]
    """H x W x 3, RGB order."""
    depth_m: NDArray[np.float32]
    """H x W metres along the optical axis, NaN where there is no reading."""
    intrinsics: Intrinsics
    odom_T_camera: NDArray[np.float64]
    """4x4 camera optical frame (z forward, x right, y down) -> the rover's odom frame."""
    depth_units_per_m: float
    class_image: NDArray[np.int32] | None = None
    class_names: tuple[str, ...] = ()
    map_T_odom: NDArray[np.float64] | None = None
    applies_from_s: float | None = None
    correction_stamp_s: float | None = None
    trajectory: tuple[tuple[float, NDArray[np.float64]], ...] | None = None
    trajectory_stamp_s: float | None = None

    def to_wire(self, rover_id: str, jpeg_quality: int = 90, stream_id: int = 0) -> wire.Frame:
        """The frame as a wire message (JPEG colour, 16-bit PNG depth)."""
        images = wire.encode_frame_images(self.rgb, self.depth_m, self.depth_units_per_m,
                                          self.class_image, jpeg_quality)
        return wire.Frame(
            rover_id=rover_id, seq=self.seq, stamp_s=self.stamp_s, intrinsics=self.intrinsics,
            depth_units_per_m=self.depth_units_per_m,
            odom_T_camera=tuple(float(v) for v in self.odom_T_camera.reshape(-1)),
            rgb_jpeg=images.rgb_jpeg, depth_png=images.depth_png, class_png=images.class_png,
            class_names=self.class_names if images.class_png is not None else (),
            stream_id=stream_id,
        )

    def correction_message(self, rover_id: str) -> wire.MapCorrection | None:
        """The map <- odom correction carried by this frame as a wire message (None when it
        carries none)."""
        if self.map_T_odom is None:
            return None
        return wire.MapCorrection(
            rover_id=rover_id,
            stamp_s=self.stamp_s if self.correction_stamp_s is None else self.correction_stamp_s,
            map_T_odom=tuple(float(v) for v in self.map_T_odom.reshape(-1)),
            applies_from_s=self.applies_from_s,
        )

    def trajectory_message(self, rover_id: str) -> wire.TrajectoryCorrection | None:
        """The corrected trajectory carried by this frame as a wire message (its newest
        `wire.MAX_TRAJECTORY_POSES` poses; None when it carries none)."""
        if not self.trajectory:
            return None
        newest = self.trajectory[-wire.MAX_TRAJECTORY_POSES:]
        return wire.TrajectoryCorrection.build(
            rover_id=rover_id,
            stamp_s=self.stamp_s if self.trajectory_stamp_s is None else self.trajectory_stamp_s,
            stamps_s=[stamp for stamp, _ in newest], map_T_odom=[pose for _, pose in newest])


class FrameSource(abc.ABC):
    """A context manager; iterating yields `SourceFrame`s in stamp order from the beginning.

    Subclasses set `scheme`, `config_type` (a dataclass of keyword options) and take
    `(target, config)` in their constructor.
    """

    scheme: ClassVar[str]
    config_type: ClassVar[type[Any]]

    @classmethod
    def from_options(cls, target: str, **options: Any) -> Self:
        """Build from a URI target and keyword options (the fields of `config_type`)."""
        names = {f.name for f in dataclasses.fields(cls.config_type)}
        unknown = sorted(set(options) - names)
        if unknown:
            raise SourceError(f"{cls.scheme} source: unknown options {unknown} "
                              f"(known: {sorted(names)})")
        try:
            config = cls.config_type(**options)
        except (TypeError, ValueError) as exc:  # e.g. a number given as text
            raise SourceError(f"{cls.scheme} source: bad option value: {exc}") from exc
        return cls(target, config)

    @abc.abstractmethod
    def __iter__(self) -> Iterator[SourceFrame]:
        """Every usable frame, from the first, counting the rest in `stats()`."""

    @abc.abstractmethod
    def stats(self) -> dict[str, int]:
        """Counts of the current or last pass: frames yielded and frames skipped by cause."""

    def close(self) -> None:  # noqa: B027 - optional hook: most sources hold no resources
        """Release files and readers."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_REGISTRY: dict[str, type[FrameSource]] = {}
_BUILTIN_MODULES = {
    "tum": "crossmaps.services.bridge.sources.tum",
    "rosbag": "crossmaps.services.bridge.sources.rosbag",
    "sim": "crossmaps.services.bridge.sources.sim",
    "ros2": "crossmaps.services.bridge.sources.ros2",
}


def register_source(scheme: str) -> Callable[[type[FrameSource]], type[FrameSource]]:
    """Class decorator: make a FrameSource openable as `scheme:TARGET`."""

    def decorate(cls: type[FrameSource]) -> type[FrameSource]:
        cls.scheme = scheme
        _REGISTRY[scheme] = cls
        return cls

    return decorate


def available_schemes() -> tuple[str, ...]:
    """Schemes `open_source` knows (built-in ones are imported only when opened)."""
    return tuple(sorted(set(_REGISTRY) | set(_BUILTIN_MODULES)))


def open_source(uri: str, **options: Any) -> FrameSource:
    """Open `scheme:TARGET` (e.g. "tum:DIR", "rosbag:PATH", "sim:small-clean") with options."""
    scheme, sep, target = uri.partition(":")
    if scheme == "ros2" and not target:
        target = "-"  # a live source: the endpoint comes from its `connect` option
    elif not sep or not target:
        raise SourceError(f"source must be SCHEME:TARGET, got {uri!r} "
                          f"(schemes: {', '.join(available_schemes())})")
    if scheme not in _REGISTRY and scheme in _BUILTIN_MODULES:
        importlib.import_module(_BUILTIN_MODULES[scheme])
    if scheme not in _REGISTRY:
        raise SourceError(f"unknown source scheme {scheme!r} "
                          f"(schemes: {', '.join(available_schemes())})")
    return _REGISTRY[scheme].from_options(target, **options)


def check_gap_s(value: float, name: str) -> None:
    """Config validation shared by sources: a gap or slop is a finite, non-negative time."""
    if not (math.isfinite(value) and value >= 0.0):
        raise SourceError(f"{name} must be a finite number of seconds >= 0")


class PoseTrack:
    """Stamped rigid poses; the pose at any stamp by interpolation or nearest sample, within a
    maximum gap, or None (a pose is never extrapolated or guessed)."""

    def __init__(self, stamps_s: Sequence[float], translations_m: NDArray[np.floating],
                 quaternions_xyzw: NDArray[np.floating]) -> None:
        stamps = np.asarray(stamps_s, np.float64)
        translations = np.asarray(translations_m, np.float64).reshape(-1, 3)
        quats = np.asarray(quaternions_xyzw, np.float64).reshape(-1, 4)
        if not len(stamps) == len(translations) == len(quats):
            raise SourceError("pose track: stamps, translations and quaternions differ in length")
        norms = np.linalg.norm(quats, axis=1)
        if not (np.all(np.isfinite(stamps)) and np.all(np.isfinite(translations))
                and np.all(np.isfinite(quats)) and np.all(norms > 1e-9)):
            raise SourceError("pose track: stamps and poses must be finite, quaternions non-zero")
        order = np.argsort(stamps, kind="stable")
        self.stamps_s = stamps[order]
        self.translations_m = translations[order]
        self.quaternions_xyzw = quats[order] / norms[order, None]

    @classmethod
    def from_matrices(cls, stamps_s: Sequence[float],
                      poses: Sequence[NDArray[np.floating]]) -> PoseTrack:
        translations = np.array([np.asarray(p)[:3, 3] for p in poses]).reshape(-1, 3)
        quats = np.array([matrix_to_quaternion(np.asarray(p)[:3, :3]) for p in poses])
        return cls(stamps_s, translations, quats.reshape(-1, 4))

    def __len__(self) -> int:
        return len(self.stamps_s)

    def at(self, stamp_s: float, max_gap_s: float,
           interpolate: bool = True) -> NDArray[np.float64] | None:
        """The 4x4 pose at `stamp_s`: interpolated between the samples either side when both lie
        within `max_gap_s` (and `interpolate`), else the nearest sample within `max_gap_s`."""
        n = len(self.stamps_s)
        if n == 0:
            return None
        hi = bisect.bisect_left(self.stamps_s, stamp_s)
        if hi < n and self.stamps_s[hi] == stamp_s:
            return self._matrix(self.translations_m[hi], self.quaternions_xyzw[hi])
        lo = hi - 1
        gap_lo = stamp_s - self.stamps_s[lo] if lo >= 0 else math.inf
        gap_hi = self.stamps_s[hi] - stamp_s if hi < n else math.inf
        if interpolate and gap_lo <= max_gap_s and gap_hi <= max_gap_s:
            f = gap_lo / (gap_lo + gap_hi)
            translation = (1.0 - f) * self.translations_m[lo] + f * self.translations_m[hi]
            quat = slerp(self.quaternions_xyzw[lo], self.quaternions_xyzw[hi], f)
            return self._matrix(translation, quat)
        nearest = lo if gap_lo <= gap_hi else hi
        if min(gap_lo, gap_hi) <= max_gap_s:
            return self._matrix(self.translations_m[nearest], self.quaternions_xyzw[nearest])
        return None

    @staticmethod
    def _matrix(translation: NDArray[np.float64], quat: NDArray[np.float64]) -> NDArray[np.float64]:
        pose = np.eye(4)
        pose[:3, :3] = quaternion_to_matrix(quat)
        pose[:3, 3] = translation
        return pose
