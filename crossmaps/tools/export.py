"""`crossmaps map export`: a query's heatmap and confidence grids out of a map file.

Formats:
- `npz`: float32 grids `heat`, `confidence`, `cosine`, `coherence` (NaN where unobserved), with
  `origin_m` (lower-left corner of cell [0, 0]), `resolution_m`, `memory`, `text`, `model_id`;
  row iy, column ix is the cell origin + (ix, iy) * resolution (+y is row order, as nav2 grids).
- `png`: the heatmap coloured (turbo), transparent where unobserved, +y up in the image.
- `nav2`: a map_server YAML and its PNG (mode `scale`: heat as occupancy probability, transparent
  = unknown; origin = the pose of the lower-left pixel, so the image is flipped vertically).
- `rrd`: a Rerun recording (`crossmaps/tools/recording.py`): the heatmap and targets of every
  `--text`, the STM's and the LTM's confidence, the LTM's landmarks and each rover's track (as
  the map file kept it, placed through the rover's map <- odom), in map metres.
The query text is embedded by the model that built the map, loaded locally.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from crossmaps.services.mapper import scoring
from crossmaps.services.mapper.fleet import FleetMap
from crossmaps.services.mapper.store import MapStore, StoreError, read_map_meta
from crossmaps.shared.config import MappingConfig

logger = logging.getLogger(__name__)


def load_map(path: Path, config: MappingConfig | None = None) -> tuple[FleetMap, str]:
    """A map file as a FleetMap (read-only), and the id of the model that built it."""
    meta = read_map_meta(path)
    if meta is None:
        raise StoreError(f"{path}: no map file")
    config = config or MappingConfig.from_dict(json.loads(meta["config"]))
    fleet = FleetMap(config, int(meta["dim"]))
    with MapStore(path, config, fleet.dim, meta["model_id"], read_only=True) as store:
        store.load_into(fleet)
    return fleet, meta["model_id"]


def embedder_for(model_id: str, **options: object):
    """The embedder that produced `model_id` ("oracle:..." or "open_clip:MODEL:TAG")."""
    from crossmaps.services.encoder.embedder import EmbedderError, make_embedder

    kind, _, rest = model_id.partition(":")
    if kind == "oracle":
        return make_embedder("oracle", **options)
    if kind == "open_clip":
        model, _, tag = rest.partition(":")
        if tag.startswith(("file", "random")) and "pretrained" not in options:
            raise EmbedderError(f"the map was built with {model_id}: pass the same weights "
                                f"with --embedder-option pretrained=PATH")
        return make_embedder("open_clip", model=model, **({"pretrained": tag} | options))
    raise EmbedderError(f"no embedder known for model {model_id!r}")


def grids(scores: scoring.CellScores) -> dict[str, NDArray[np.float32]]:
    """Dense float32 rasters of every per-cell score over the scored extent."""
    heat = scoring.heatmap(scores)
    out = {"heat": heat.values}
    if len(scores) == 0:
        return out | {k: heat.values for k in ("confidence", "cosine", "coherence")}
    lo = np.array([scores.cells[:, 0].min(), scores.cells[:, 1].min()])
    rel = scores.cells - lo
    for name in ("confidence", "cosine", "coherence"):
        grid = np.full(heat.values.shape, np.nan, np.float32)
        grid[rel[:, 1], rel[:, 0]] = getattr(scores, name)
        out[name] = grid
    return out


def colour_png(heat: NDArray[np.float32]) -> NDArray[np.uint8]:
    """RGBA turbo colours of heat (scaled to its own range), transparent where NaN, +y up."""
    observed = np.isfinite(heat)
    values = np.where(observed, heat, 0.0)
    lo, hi = (float(values[observed].min()), float(values[observed].max())) if observed.any() \
        else (0.0, 1.0)
    scaled = np.clip((values - lo) / max(hi - lo, 1e-9) * 255, 0, 255).astype(np.uint8)
    bgr = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)
    rgba = np.dstack([bgr, np.where(observed, 255, 0).astype(np.uint8)])
    return np.flipud(rgba)


def export(store_path: Path, text: str, memory: str, fmt: str, out: Path,
           embedder_options: dict | None = None) -> list[Path]:
    from crossmaps.shared.progress import progress

    with progress(total=3, desc=f"export {fmt}", unit="step") as bar:
        fleet, model_id = load_map(store_path)
        bar.update()
        with embedder_for(model_id, **(embedder_options or {})) as embedder:
            query = embedder.embed_text([text])[0]
        bar.update()
        scores = fleet.scores(query, memory)
        layers = grids(scores)
        bar.update()
    res = fleet.config.fusion.resolution_m
    origin = ((float(scores.cells[:, 0].min()) * res, float(scores.cells[:, 1].min()) * res)
              if len(scores) else (0.0, 0.0))
    out.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "npz":
        path = out.with_suffix(".npz")
        np.savez_compressed(path, **layers, origin_m=np.array(origin), resolution_m=res,
                            memory=memory, text=text, model_id=model_id)
        return [path]
    if fmt == "png":
        path = out.with_suffix(".png")
        cv2.imwrite(str(path), cv2.cvtColor(colour_png(layers["heat"]), cv2.COLOR_RGBA2BGRA))
        return [path]
    if fmt == "nav2":
        return write_nav2(layers["heat"], origin, res, out)
    raise ValueError(f"unknown format {fmt!r}")


def write_nav2(heat: NDArray[np.float32], origin_m: tuple[float, float], resolution_m: float,
               out: Path) -> list[Path]:
    """map_server YAML + PNG: occupancy = heat clipped to [0, 1], unknown where unobserved."""
    observed = np.isfinite(heat)
    occupancy = np.clip(np.where(observed, heat, 0.0), 0.0, 1.0)
    # map_server (negate 0): p = (255 - value) / 255, so value = 255 * (1 - p).
    grey = np.round(255 * (1.0 - occupancy)).astype(np.uint8)
    alpha = np.where(observed, 255, 0).astype(np.uint8)
    image = np.flipud(np.dstack([grey, grey, grey, alpha]))  # row 0 = the top (max y)
    png = out.with_suffix(".png")
    yaml = out.with_suffix(".yaml")
    cv2.imwrite(str(png), image)
    yaml.write_text(
        f"image: {png.name}\n"
        f"mode: scale\n"
        f"resolution: {resolution_m}\n"
        f"origin: [{origin_m[0]}, {origin_m[1]}, 0.0]\n"
        f"negate: 0\n"
        f"occupied_thresh: 0.65\n"
        f"free_thresh: 0.25\n")
    return [yaml, png]


def export_rrd(store_path: Path, texts: list[str], memory: str, out: Path,
               embedder_options: dict | None = None) -> Path:
    """A Rerun recording of the map file: each text's heatmap and targets (in `memory`), the
    STM's and LTM's confidence and the LTM's landmarks, at the map's last sensor time."""
    from crossmaps.services.mapper.overview import Trajectories, landmarks
    from crossmaps.shared.progress import progress
    from crossmaps.tools.recording import MapRecording

    fleet, model_id = load_map(store_path)
    tracks = Trajectories()
    with MapStore(store_path, fleet.config, fleet.dim, model_id, read_only=True) as store:
        for rover_id, points in store.load_tracks(tracks.max_points).items():
            tracks.restore(rover_id, points)
    res = fleet.config.fusion.resolution_m
    path = out.with_suffix(".rrd")
    with progress(total=len(texts) + 3, desc="export rrd", unit="step") as bar:
        with embedder_for(model_id, **(embedder_options or {})) as embedder:
            queries = embedder.embed_text(list(texts))
        bar.update()
        with MapRecording(path, recording_name=f"{store_path.name}") as recording:
            recording.at(fleet.last_update_s if np.isfinite(fleet.last_update_s) else 0.0)
            for text, query in zip(texts, queries, strict=True):
                scores = fleet.scores(query, memory)
                if len(scores):
                    heat = scoring.heatmap(scores)
                    recording.heatmap(memory, text, heat.values, heat.origin_m, res)
                result = fleet.targets(scores, memory)
                recording.targets(memory, text, np.array([(t.x_m, t.y_m)
                                                          for t in result.targets]))
                bar.update()
            for part in ("stm", "ltm"):
                scores = fleet.scores(queries[0], part)
                if len(scores):
                    origin = (float(scores.cells[:, 0].min()) * res,
                              float(scores.cells[:, 1].min()) * res)
                    recording.confidence(part, grids(scores)["confidence"], origin, res)
            bar.update()
            marks = landmarks(fleet)
            recording.landmarks(marks.centres_m(), marks.confidence, res)
            for rover_id in tracks.rovers():
                placement = (fleet.rovers[rover_id].track.map_T_odom_at
                             if rover_id in fleet.rovers else np.eye(4))
                track = tracks.placed(rover_id, placement, tracks.max_points)
                recording.rover(rover_id, track.x_m, track.y_m, track.yaw_rad, track.points_m)
            bar.update()
    return path


def run_export(args: argparse.Namespace, options: dict) -> int:
    texts = list(args.text)
    if args.format == "rrd":
        print(export_rrd(Path(args.store), texts, args.memory, Path(args.out), options))
        return 0
    if len(texts) != 1:
        raise SystemExit(f"--format {args.format} takes one --text (rrd takes several)")
    paths = export(Path(args.store), texts[0], args.memory, args.format, Path(args.out), options)
    for path in paths:
        print(path)
    return 0
