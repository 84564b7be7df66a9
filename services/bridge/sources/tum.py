"""`tum:DIR`: a TUM RGB-D benchmark sequence in its published layout.

DIR holds `rgb.txt` and `depth.txt` (`timestamp filename` per line, `#` comments), the images
they name (8-bit colour PNG; 16-bit depth PNG, 5000 units per metre, 0 = no reading) and
`groundtruth.txt` (`timestamp tx ty tz qx qy qz qw`, the colour camera's optical centre in the
motion-capture frame, which serves as the odometry frame: a drift-free odometry).

Each colour frame is paired with the nearest depth stamp within `max_depth_gap_s` and with the
ground-truth pose at its stamp (interpolated between the samples either side, or the nearest one,
within `max_pose_gap_s`). Frames without either are counted in `stats()`, never guessed. The frame
stamp is the colour stamp.

Intrinsics, in order of precedence: the options fx, fy, cx, cy (all four, with `distortion`
optional, default none); an intrinsics file (`intrinsics_file`, TOML or JSON) holding the keys
`fx`, `fy`, `cx`, `cy` and optionally `distortion` (a list, OpenCV order k1 k2 p1 p2 k3), e.g.

    fx = 517.3
    fy = 516.5
    cx = 318.6
    cy = 255.3
    distortion = [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]

and otherwise TUM's published freiburg1 calibration (the values above). Width and height come
from the images.
"""

from __future__ import annotations

import bisect
import collections
import json
import logging
import math
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from crossmaps.services.bridge.sources.base import (
    FrameSource,
    PoseTrack,
    SourceError,
    SourceFrame,
    check_gap_s,
    register_source,
)
from crossmaps.shared.geometry import TUM_DEPTH_UNITS_PER_M, Intrinsics, decode_depth

logger = logging.getLogger(__name__)

TUM_FR1_INTRINSICS = {"fx": 517.3, "fy": 516.5, "cx": 318.6, "cy": 255.3,
                      "distortion": (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)}
"""TUM's published calibration of the freiburg1 colour camera."""

_INTRINSICS_KEYS = frozenset({"fx", "fy", "cx", "cy", "distortion"})


@dataclass(frozen=True)
class TumSourceConfig:
    """Options of `tum:DIR`."""

    max_depth_gap_s: float = 0.02
    """Largest colour-to-depth stamp difference of a pair."""
    max_pose_gap_s: float = 0.02
    """Largest distance from the colour stamp to the ground-truth samples used for its pose."""
    interpolate_pose: bool = True
    """Interpolate between the ground-truth samples either side (else take the nearest)."""
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    distortion: tuple[float, ...] | None = None
    """With fx..cy: their distortion (OpenCV order); default none."""
    intrinsics_file: str | None = None
    depth_units_per_m: float = TUM_DEPTH_UNITS_PER_M
    """Scale of the depth PNGs (TUM: 5000); also used on the wire, so depth travels losslessly."""

    def __post_init__(self) -> None:
        check_gap_s(self.max_depth_gap_s, "max_depth_gap_s")
        check_gap_s(self.max_pose_gap_s, "max_pose_gap_s")
        given = [v is not None for v in (self.fx, self.fy, self.cx, self.cy)]
        if any(given) and not all(given):
            raise SourceError("tum source: give all of fx, fy, cx, cy or none of them")
        if all(given) and self.intrinsics_file is not None:
            raise SourceError("tum source: give fx..cy or intrinsics_file, not both")
        if self.distortion is not None and not all(given):
            raise SourceError("tum source: distortion goes with fx, fy, cx, cy")
        if not (math.isfinite(self.depth_units_per_m) and self.depth_units_per_m > 0):
            raise SourceError("tum source: depth_units_per_m must be positive")


def _read_index(path: Path) -> list[tuple[float, str]]:
    """`timestamp filename` lines of rgb.txt / depth.txt, in stamp order."""
    entries = []
    for number, fields in _data_lines(path):
        if len(fields) != 2:
            raise SourceError(f"{path}:{number}: expected 'timestamp filename'")
        entries.append((_stamp(fields[0], path, number), fields[1]))
    entries.sort(key=lambda e: e[0])
    return entries


def _read_groundtruth(path: Path) -> PoseTrack:
    stamps, translations, quats = [], [], []
    for number, fields in _data_lines(path):
        if len(fields) != 8:
            raise SourceError(f"{path}:{number}: expected 'timestamp tx ty tz qx qy qz qw'")
        try:
            values = [float(v) for v in fields]
        except ValueError:
            raise SourceError(f"{path}:{number}: not numbers") from None
        stamps.append(values[0])
        translations.append(values[1:4])
        quats.append(values[4:8])
    try:
        return PoseTrack(stamps, np.array(translations, np.float64).reshape(-1, 3),
                         np.array(quats, np.float64).reshape(-1, 4))
    except SourceError as exc:
        raise SourceError(f"{path}: {exc}") from None


def _data_lines(path: Path) -> Iterator[tuple[int, list[str]]]:
    try:
        text = path.read_text("utf-8")
    except OSError as exc:
        raise SourceError(f"cannot read {path}: {exc}") from exc
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            yield number, stripped.split()


def _stamp(text: str, path: Path, number: int) -> float:
    try:
        value = float(text)
    except ValueError:
        raise SourceError(f"{path}:{number}: bad timestamp {text!r}") from None
    if not math.isfinite(value):
        raise SourceError(f"{path}:{number}: bad timestamp {text!r}")
    return value


def _load_intrinsics_file(path: Path) -> dict[str, Any]:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SourceError(f"cannot read intrinsics file {path}: {exc}") from exc
    try:
        data = json.loads(raw) if path.suffix == ".json" else tomllib.loads(raw.decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise SourceError(f"intrinsics file {path}: {exc}") from exc
    if not isinstance(data, dict) or not {"fx", "fy", "cx", "cy"} <= set(data) <= _INTRINSICS_KEYS:
        raise SourceError(f"intrinsics file {path}: keys must be fx, fy, cx, cy "
                          f"and optionally distortion")
    return {"fx": data["fx"], "fy": data["fy"], "cx": data["cx"], "cy": data["cy"],
            "distortion": tuple(data.get("distortion", ()))}


@register_source("tum")
class TumSource(FrameSource):
    """Frames of a TUM RGB-D sequence directory."""

    config_type = TumSourceConfig

    def __init__(self, target: str, config: TumSourceConfig) -> None:
        self.root = Path(target)
        self.config = config
        if not self.root.is_dir():
            raise SourceError(f"tum source: {self.root} is not a directory")
        self._rgb = _read_index(self.root / "rgb.txt")
        self._depth = _read_index(self.root / "depth.txt")
        self._depth_stamps = [stamp for stamp, _ in self._depth]
        groundtruth = self.root / "groundtruth.txt"
        if not groundtruth.is_file():
            raise SourceError(f"tum source: {groundtruth} is missing; frames have no pose")
        self._poses = _read_groundtruth(groundtruth)
        if config.fx is not None:
            self._camera: dict[str, Any] = {"fx": config.fx, "fy": config.fy, "cx": config.cx,
                                            "cy": config.cy,
                                            "distortion": tuple(config.distortion or ())}
        elif config.intrinsics_file is not None:
            self._camera = _load_intrinsics_file(Path(config.intrinsics_file))
        else:
            self._camera = dict(TUM_FR1_INTRINSICS)
        self._stats: collections.Counter[str] = collections.Counter()
        logger.info("tum source %s: %d colour, %d depth, %d ground-truth poses", self.root,
                    len(self._rgb), len(self._depth), len(self._poses))

    def _nearest_depth(self, stamp_s: float) -> str | None:
        i = bisect.bisect_left(self._depth_stamps, stamp_s)
        best: tuple[float, str] | None = None
        for j in (i - 1, i):
            if 0 <= j < len(self._depth):
                gap = abs(self._depth[j][0] - stamp_s)
                if gap <= self.config.max_depth_gap_s and (best is None or gap < best[0]):
                    best = (gap, self._depth[j][1])
        return None if best is None else best[1]

    def _intrinsics(self, width: int, height: int) -> Intrinsics:
        try:
            return Intrinsics(width=width, height=height, **self._camera)
        except (TypeError, ValueError) as exc:
            raise SourceError(f"tum source: bad intrinsics {self._camera}: {exc}") from exc

    def __iter__(self) -> Iterator[SourceFrame]:
        self._stats = collections.Counter(rgb_frames=len(self._rgb), frames=0)
        intrinsics: Intrinsics | None = None
        for stamp, rgb_name in self._rgb:
            depth_name = self._nearest_depth(stamp)
            if depth_name is None:
                self._stats["no_depth"] += 1
                continue
            pose = self._poses.at(stamp, self.config.max_pose_gap_s, self.config.interpolate_pose)
            if pose is None:
                self._stats["no_pose"] += 1
                continue
            bgr = cv2.imread(str(self.root / rgb_name), cv2.IMREAD_COLOR)
            raw = cv2.imread(str(self.root / depth_name), cv2.IMREAD_UNCHANGED)
            if bgr is None or raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
                logger.warning("tum source: unreadable %s or %s", rgb_name, depth_name)
                self._stats["unreadable"] += 1
                continue
            height, width = bgr.shape[:2]
            if raw.shape != (height, width) or (
                    intrinsics is not None and (intrinsics.width, intrinsics.height)
                    != (width, height)):
                self._stats["size_mismatch"] += 1
                continue
            if intrinsics is None:
                intrinsics = self._intrinsics(width, height)
            self._stats["frames"] += 1
            yield SourceFrame(
                seq=self._stats["frames"] - 1, stamp_s=stamp,
                rgb=np.ascontiguousarray(bgr[:, :, ::-1]),
                depth_m=decode_depth(raw, self.config.depth_units_per_m),
                intrinsics=intrinsics, odom_T_camera=pose,
                depth_units_per_m=self.config.depth_units_per_m,
            )

    def stats(self) -> dict[str, int]:
        """rgb_frames, frames (yielded), and no_depth, no_pose, unreadable, size_mismatch."""
        out = {"rgb_frames": len(self._rgb), "frames": 0, "no_depth": 0, "no_pose": 0,
               "unreadable": 0, "size_mismatch": 0}
        out.update(self._stats)
        return out
