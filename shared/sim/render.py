"""Vectorised ray casting of the simulated room: RGB, metric depth and per-pixel class ids.

Every pixel's ray is intersected with the closed room (floor z = 0, four walls on the border of
the floor rectangle, a ceiling at the wall height) and with each object (boxes, yawed about z, by
the slab method; vertical cylinders by the quadratic for the side and a plane test for the caps),
all in numpy over the whole image at once: the only Python loop runs over objects.

The ray of pixel (u, v) in the optical frame (z forward, x right, y down) is
((u - cx) / fx, (v - cy) / fy, 1), so the ray parameter of a hit is its optical-axis depth: the
depth image is exactly what `crossmaps.shared.geometry.back_project` expects.

RGB is the class colour times Lambert shading under a fixed light, times a texture fixed in the
world (5 cm speckle on every surface, tiles on the floor, a skirting board on the walls) so that
views of one surface agree and images are not flat; the sensor model then adds lighting gain,
pixel noise, range-proportional depth noise and depth dropouts.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from crossmaps.shared.geometry import Intrinsics
from crossmaps.shared.sim.scenario import (
    CEILING_ID,
    FLOOR_ID,
    WALL_ID,
    CameraSpec,
    NoiseSpec,
    PlacedObject,
    WorldSpec,
)

logger = logging.getLogger(__name__)

_LIGHT_DIR = np.array([0.35, 0.25, 1.0]) / np.linalg.norm([0.35, 0.25, 1.0])
_AMBIENT = 0.5
_DIFFUSE = 0.5
_SPECKLE_M = 0.05
_FLOOR_TILE_M = 0.5
_GROUT_M = 0.02
_SKIRTING_M = 0.08


@dataclass(frozen=True)
class RenderedView:
    """One rendered image set, all H x W."""

    rgb: NDArray[np.uint8]
    depth_m: NDArray[np.float32]
    class_image: NDArray[np.int32]


def optical_to_body(pitch_deg: float) -> NDArray[np.float64]:
    """Rotation of the camera optical frame into the rover body frame (x forward, y left, z up),
    pitched about the body y axis; negative pitch looks down."""
    axes = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    # Rotating by +theta about y (left) tips the forward axis down, so looking down is -pitch.
    theta = math.radians(-pitch_deg)
    c, s = math.cos(theta), math.sin(theta)
    about_y = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return about_y @ axes


def base_T_camera(camera: CameraSpec) -> NDArray[np.float64]:
    """4x4 camera optical frame -> rover body frame: height_m above the body origin, pitched."""
    pose = np.eye(4)
    pose[:3, :3] = optical_to_body(camera.pitch_deg)
    pose[2, 3] = camera.height_m
    return pose


class Renderer:
    """Renders one camera in one room; built once, called per frame with the camera pose and the
    objects present at that instant."""

    def __init__(self, camera: CameraSpec, world: WorldSpec, class_names: Sequence[str],
                 class_colours: Sequence[tuple[int, int, int]]) -> None:
        if len(class_names) != len(class_colours):
            raise ValueError("one colour per class is needed")
        self.camera = camera
        self.world = world
        self.class_names = tuple(class_names)
        self._class_ids = {name: i for i, name in enumerate(self.class_names)}
        self.intrinsics = Intrinsics.from_fov(camera.width, camera.height, camera.hfov_deg)
        k = self.intrinsics
        u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64),
                           np.arange(camera.height, dtype=np.float64))
        self._rays_cam = np.stack(
            [((u - k.cx) / k.fx).ravel(), ((v - k.cy) / k.fy).ravel(), np.ones(u.size)], axis=1)
        self._palette = np.asarray(class_colours, np.float32) / 255.0
        # A pixel's ray spreads over at most this half-angle (cull objects outside the frustum).
        corner = np.linalg.norm([k.cx / k.fx, k.cy / k.fy])
        self._half_fov_cos = math.cos(math.atan(corner))

    def render(self, map_T_camera: NDArray[np.floating],
               objects: Sequence[PlacedObject]) -> RenderedView:
        """The noise-free view from a camera pose (optical frame -> map) with the present
        objects; depth beyond the camera's max_depth_m is NaN."""
        pose = np.asarray(map_T_camera, np.float64)
        origin = pose[:3, 3]
        rays = self._rays_cam @ pose[:3, :3].T  # N x 3, not normalised: z_cam component is 1
        depth, class_ids, shade = self._room(origin, rays)
        for obj in objects:
            if not obj.present or not self._maybe_visible(obj, pose):
                continue
            class_id = self._class_ids[obj.class_name]
            if obj.shape == "box":
                self._box(obj, class_id, origin, rays, depth, class_ids, shade)
            else:
                self._cylinder(obj, class_id, origin, rays, depth, class_ids, shade)
        points = origin + depth[:, None] * rays
        rgb = self._palette[class_ids] * (shade * self._texture(points, class_ids))[:, None]
        h, w = self.camera.height, self.camera.width
        depth_img = depth.astype(np.float32)
        depth_img[~(depth_img <= self.camera.max_depth_m)] = np.nan
        return RenderedView(
            rgb=np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8).reshape(h, w, 3),
            depth_m=depth_img.reshape(h, w),
            class_image=class_ids.astype(np.int32).reshape(h, w),
        )

    def _room(self, origin: NDArray[np.float64], rays: NDArray[np.float64]
              ) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
        """Exit point of every ray from the closed room box: depth, class id and shading."""
        bounds = (self.world.size_m[0], self.world.size_m[1], self.world.wall_height_m)
        exits = np.empty((rays.shape[0], 3))
        with np.errstate(divide="ignore", invalid="ignore"):
            for axis in range(3):
                d = rays[:, axis]
                exits[:, axis] = np.where(d > 0, (bounds[axis] - origin[axis]) / d,
                                          np.where(d < 0, -origin[axis] / d, np.inf))
        axis = np.argmin(exits, axis=1)
        depth = exits[np.arange(rays.shape[0]), axis]
        going_up = rays[:, 2] > 0
        class_ids = np.where(axis < 2, WALL_ID, np.where(going_up, CEILING_ID, FLOOR_ID))
        # Inward normal: minus the sign of the ray along the axis it leaves by.
        sign = -np.sign(np.take_along_axis(rays, axis[:, None], axis=1)[:, 0])
        cos = sign * _LIGHT_DIR[axis]
        return depth, class_ids, _AMBIENT + _DIFFUSE * np.maximum(cos, 0.0)

    def _maybe_visible(self, obj: PlacedObject, pose: NDArray[np.float64]) -> bool:
        """False when the object's bounding sphere lies wholly outside the view cone."""
        half = np.array([*obj.size_m[:2], obj.size_m[2]]) / 2.0
        centre = np.array([*obj.centre_m, obj.base_z_m + half[2]])
        radius = float(np.linalg.norm(half))
        local = pose[:3, :3].T @ (centre - pose[:3, 3])
        dist = float(np.linalg.norm(local))
        if dist <= radius:
            return True
        # Angle between the optical axis and the centre, widened by the sphere's angular radius.
        angle = math.acos(max(-1.0, min(1.0, local[2] / dist))) - math.asin(radius / dist)
        return angle <= math.acos(self._half_fov_cos)

    def _box(self, obj: PlacedObject, class_id: int, origin: NDArray[np.float64],
             rays: NDArray[np.float64], depth: NDArray[np.float64], class_ids: NDArray[np.int64],
             shade: NDArray[np.float64]) -> None:
        """Slab test in the box's own frame; nearer hits overwrite depth, class and shading."""
        c, s = math.cos(obj.yaw_rad), math.sin(obj.yaw_rad)
        to_local = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        o = to_local @ (origin - np.array([obj.centre_m[0], obj.centre_m[1], 0.0]))
        d = rays @ to_local.T
        lo = np.array([-obj.size_m[0] / 2.0, -obj.size_m[1] / 2.0, obj.base_z_m])
        hi = np.array([obj.size_m[0] / 2.0, obj.size_m[1] / 2.0, obj.top_z_m])
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            t1 = (lo - o) * inv
            t2 = (hi - o) * inv
        near = np.fmin(t1, t2)
        far = np.fmax(t1, t2)
        axis = np.argmax(near, axis=1)
        t_near = np.take_along_axis(near, axis[:, None], axis=1)[:, 0]
        t_far = far.min(axis=1)
        hit = (t_near <= t_far) & (t_near > 0) & (t_near < depth)
        if not hit.any():
            return
        light_local = to_local @ _LIGHT_DIR
        sign = -np.sign(np.take_along_axis(d, axis[:, None], axis=1)[:, 0])
        cos = sign * light_local[axis]
        depth[hit] = t_near[hit]
        class_ids[hit] = class_id
        shade[hit] = _AMBIENT + _DIFFUSE * np.maximum(cos[hit], 0.0)

    def _cylinder(self, obj: PlacedObject, class_id: int, origin: NDArray[np.float64],
                  rays: NDArray[np.float64], depth: NDArray[np.float64],
                  class_ids: NDArray[np.int64], shade: NDArray[np.float64]) -> None:
        """Vertical cylinder: side by the quadratic in x-y, then the cap facing the camera."""
        radius = obj.size_m[0] / 2.0
        ox, oy, oz = origin[0] - obj.centre_m[0], origin[1] - obj.centre_m[1], origin[2]
        dx, dy, dz = rays[:, 0], rays[:, 1], rays[:, 2]
        a = dx * dx + dy * dy
        b = 2.0 * (ox * dx + oy * dy)
        c = ox * ox + oy * oy - radius * radius
        disc = b * b - 4.0 * a * c
        with np.errstate(divide="ignore", invalid="ignore"):
            t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
            z_side = oz + t_side * dz
            side = ((disc >= 0) & (a > 0) & (t_side > 0)
                    & (z_side >= obj.base_z_m) & (z_side <= obj.top_z_m))
            t = np.where(side, t_side, np.inf)
            nx = (ox + t_side * dx) / radius
            ny = (oy + t_side * dy) / radius
            cos = np.where(side, nx * _LIGHT_DIR[0] + ny * _LIGHT_DIR[1], 0.0)
            if oz > obj.top_z_m or oz < obj.base_z_m:
                cap_z, cap_cos = ((obj.top_z_m, _LIGHT_DIR[2]) if oz > obj.top_z_m
                                  else (obj.base_z_m, -_LIGHT_DIR[2]))
                t_cap = (cap_z - oz) / dz
                cx = ox + t_cap * dx
                cy = oy + t_cap * dy
                cap = (t_cap > 0) & (cx * cx + cy * cy <= radius * radius) & (t_cap < t)
                t = np.where(cap, t_cap, t)
                cos = np.where(cap, cap_cos, cos)
        hit = t < depth
        if not hit.any():
            return
        depth[hit] = t[hit]
        class_ids[hit] = class_id
        shade[hit] = _AMBIENT + _DIFFUSE * np.maximum(cos[hit], 0.0)

    @staticmethod
    def _texture(points: NDArray[np.float64], class_ids: NDArray[np.int64]) -> NDArray[np.float64]:
        """Brightness factor fixed in the world: speckle, floor tiles with grout, skirting."""
        cells = np.floor(points / _SPECKLE_M)
        speckle = _hash01(cells[:, 0], cells[:, 1], cells[:, 2])
        factor = 0.85 + 0.15 * speckle
        floor = class_ids == FLOOR_ID
        if floor.any():
            fx = np.mod(points[floor, 0], _FLOOR_TILE_M)
            fy = np.mod(points[floor, 1], _FLOOR_TILE_M)
            tile = 0.9 + 0.15 * _hash01(np.floor(points[floor, 0] / _FLOOR_TILE_M),
                                        np.floor(points[floor, 1] / _FLOOR_TILE_M), 0.0)
            grout = (fx < _GROUT_M) | (fy < _GROUT_M)
            factor[floor] *= np.where(grout, 0.6, tile)
        wall = class_ids == WALL_ID
        factor[wall & (points[:, 2] < _SKIRTING_M)] *= 0.55
        return factor


def _hash01(x: NDArray[np.float64], y: NDArray[np.float64],
            z: NDArray[np.float64] | float) -> NDArray[np.float64]:
    """A deterministic pseudo-random value in [0, 1) per integer lattice cell."""
    h = np.sin(x * 12.9898 + y * 78.233 + np.asarray(z) * 37.719) * 43758.5453
    return h - np.floor(h)


def apply_sensor_model(view: RenderedView, noise: NoiseSpec, rgb_gain: Sequence[float],
                       rng: np.random.Generator) -> RenderedView:
    """What a real RGB-D sensor would report: lighting gain and pixel noise on RGB, Gaussian
    depth noise with sigma proportional to depth, and random dropouts (NaN)."""
    rgb = view.rgb.astype(np.float32) * np.asarray(rgb_gain, np.float32)
    if noise.rgb_sigma > 0:
        rgb += rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(noise.rgb_sigma)
    depth = view.depth_m.copy()
    if noise.depth_sigma_per_m > 0:
        sigma = np.float32(noise.depth_sigma_per_m) * depth
        depth += rng.standard_normal(depth.shape, dtype=np.float32) * sigma
        depth[~(depth > 0)] = np.nan  # a sample pushed through the lens is no reading
    if noise.depth_dropout > 0:
        depth[rng.random(depth.shape, dtype=np.float32) < noise.depth_dropout] = np.nan
    return RenderedView(rgb=np.clip(rgb + 0.5, 0, 255).astype(np.uint8), depth_m=depth,
                        class_image=view.class_image)
