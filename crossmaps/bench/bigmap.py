"""Big maps on one host: a synthetic site shaped like a real map, its exact targets found
without scoring every cell (`services/mapper/pruning.py`), and what that costs beside the
exhaustive pass on the same map in the same run; and XYZ heatmap tiles near the site's centre
as the services make them (a pass over the chunks that meet the tile, pooled to its pixels and
drawn: `tile_cold_ms_p50` the first time a tile is drawn, `tile_ms_p50` a new question on a
tile drawn before, its box's state kept).

The site (`room_site`) is a square of rooms 6 m a side at the map's resolution: each room has
a floor of one of `FLOOR_KINDS` kinds, walls two cells thick, and two to four objects (discs of
0.3 to 1 m radius) of `OBJECT_KINDS` kinds; a cell's direction is its kind's prototype (edges
of an object blend it with the floor, as a tile straddling both does), plus noise of norm
`noise`, normalised. Prototypes share a common direction (cosine 0.36 between kinds, as text
and image embeddings of unrelated things are far from orthogonal). Two rovers cover it, the
second offset by whole cells, with `overlap` of the site seen by both: there the layers
compose. Questions are the object kinds' prototypes with noise (a text embedding near what it
names) and, separately, random directions (what no bound can prune: `uniform_*`).
"""

from __future__ import annotations

import gc
import math
import resource
import time

import numpy as np
import torch
from numpy.typing import NDArray

from crossmaps.bench.probe import machine_probe_ms
from crossmaps.services.mapper import pruning, scoring
from crossmaps.services.mapper.cells import CellLayer
from crossmaps.services.query.config import QuerySettings
from crossmaps.services.query.routes import render_heatmap_png
from crossmaps.services.query.tiles import TILE_PX, tile_grid
from crossmaps.shared import wire
from crossmaps.shared.config import MappingConfig
from crossmaps.shared.geometry import se2_matrix

FLOOR_KINDS = 6
WALL_KINDS = 2
OBJECT_KINDS = 18
ROOM_M = 6.0


def prototypes(dim: int, rng: np.random.Generator) -> NDArray[np.float32]:
    """Unit directions of the floor, wall and object kinds (in that order), cosine ~0.36."""
    kinds = FLOOR_KINDS + WALL_KINDS + OBJECT_KINDS
    common = rng.normal(size=dim)
    common /= np.linalg.norm(common)
    own = rng.normal(size=(kinds, dim))
    own /= np.linalg.norm(own, axis=1, keepdims=True)
    protos = 0.6 * common + 0.8 * own
    return (protos / np.linalg.norm(protos, axis=1, keepdims=True)).astype(np.float32)


def _room_objects(room: int, seed: int, room_cells: int) -> NDArray[np.float64]:
    """(m, 4) objects of one room: centre x, y (cells, room-local), radius (cells), kind."""
    rng = np.random.default_rng((seed, room))
    m = int(rng.integers(2, 5))
    centre = rng.uniform(0.2 * room_cells, 0.8 * room_cells, size=(m, 2))
    radius = rng.uniform(0.3, 1.0, m) * room_cells / ROOM_M
    kind = rng.integers(0, OBJECT_KINDS, m) + FLOOR_KINDS + WALL_KINDS
    return np.column_stack([centre, radius, kind])


def site_directions(cells: NDArray[np.int64], protos: NDArray[np.float32], resolution_m: float,
                    noise: float, seed: int, rng: np.random.Generator) -> NDArray[np.float32]:
    """The unit direction of each (N, 2) site cell (see the module docstring)."""
    room_cells = max(4, round(ROOM_M / resolution_m))
    room_xy = cells // room_cells
    local = cells - room_xy * room_cells
    room = room_xy[:, 0] * 100_003 + room_xy[:, 1]
    floor = (room_xy[:, 0] * 7 + room_xy[:, 1] * 3) % FLOOR_KINDS
    kind = floor.copy()
    wall = (local.min(axis=1) < 2) | (local.max(axis=1) >= room_cells - 2)
    kind[wall] = FLOOR_KINDS + (room_xy[wall, 0] + room_xy[wall, 1]) % WALL_KINDS
    vectors = protos[kind].copy()
    for r in np.unique(room).tolist():
        at = np.flatnonzero(room == r)
        for cx, cy, radius, k in _room_objects(r, seed, room_cells):
            d = np.hypot(local[at, 0] + 0.5 - cx, local[at, 1] + 0.5 - cy)
            share = np.clip(radius + 0.5 - d, 0.0, 1.0)  # a cell wide blend at the edge
            hit = at[share > 0]
            s = share[share > 0, None].astype(np.float32)
            vectors[hit] = (1.0 - s) * vectors[hit] + s * protos[int(k)]
    # Noise drawn from a pool of 4,096 directions: 10 M cells' own would take minutes to draw.
    pool = rng.standard_normal((4096, protos.shape[1]), dtype=np.float32)
    pool *= np.float32(noise / np.sqrt(protos.shape[1]))
    vectors += pool[rng.integers(0, pool.shape[0], vectors.shape[0])]
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    return vectors


def room_site(cells: int, dim: int, config: MappingConfig, rng: np.random.Generator,
              overlap: float = 0.1, noise: float = 0.05,
              seed: int = 0) -> tuple[list[scoring.PlacedLayer], NDArray[np.float32]]:
    """About `cells` map cells of the site as two rovers' layers (placed) and the kinds'
    prototypes. The second rover's layer sits `overlap` of the site's width into the first's."""
    fusion = config.fusion
    side = int(np.ceil(np.sqrt(cells)))
    seen_by_both = round(overlap * side)
    split = (side + seen_by_both) // 2
    protos = prototypes(dim, rng)
    placed = []
    for x0, x1 in ((0, split), (split - seen_by_both, side)):
        layer = CellLayer(dim, fusion.resolution_m, fusion.chunk_cells, fusion.embedding_dtype)
        xs = np.arange(x0, x1, dtype=np.int64)
        for y0 in range(0, side, 64):  # in strips: a 10 M-cell site's indices are 160 MB
            ys = np.arange(y0, min(side, y0 + 64), dtype=np.int64)
            grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
            site = grid.copy()
            grid[:, 0] -= x0  # the rover's frame starts where it does
            _fill_at(layer, grid, site, protos, noise, seed, rng)
        pose = se2_matrix(x0 * fusion.resolution_m, 0.0, 0.0)
        placed.append(scoring.PlacedLayer(layer, pose, decays=False))
    return placed, protos


def _fill_at(layer: CellLayer, frame_cells: NDArray[np.int64], site_cells: NDArray[np.int64],
             protos: NDArray[np.float32], noise: float, seed: int,
             rng: np.random.Generator) -> None:
    """Store the site's cells `site_cells` at the layer's cells `frame_cells`."""
    refs = layer.locate(frame_cells, create=True, stamp_s=0.0)
    vectors = site_directions(site_cells, protos, layer.resolution_m, noise, seed, rng)
    for key, members, slots in zip(refs.chunk_keys, refs.groups, refs.slots, strict=True):
        chunk = layer.chunks[key]
        n = members.size
        chunk.set_vectors(slots, vectors[members])
        chunk.s_norm[slots] = rng.uniform(0.5, 5.0, n)
        chunk.weight[slots] = rng.uniform(0.5, 10.0, n)
        chunk.coherence_weight[slots] = chunk.weight[slots] * rng.uniform(1.0, 3.0, n)
        chunk.viewpoints[slots] = rng.integers(0, 256, n)
        chunk.count[slots] = 10
        chunk.touch()


def _questions(protos: NDArray[np.float32], count: int,
               rng: np.random.Generator) -> NDArray[np.float32]:
    """Questions about object kinds: a kind's prototype with noise (a text near what it names)."""
    dim = protos.shape[1]
    kinds = rng.integers(FLOOR_KINDS + WALL_KINDS, protos.shape[0], count)
    return (protos[kinds] + 0.3 * rng.normal(size=(count, dim)) / np.sqrt(dim)).astype(np.float32)


def _p(values: list[float], q: float) -> float:
    return round(float(np.percentile(values, q)), 3)


TILE_QUESTIONS = 5


def _tile_ms(placed: list[scoring.PlacedLayer], config: MappingConfig,
             questions: list[NDArray[np.float32]], map_cells: NDArray[np.int64],
             map_cache: scoring.ScoringCache) -> tuple[list[float], list[float]]:
    """Milliseconds per XYZ tile as the mapper and the query service make it: the pass over
    the chunks that meet the tile (with the tile's own `ScoringCache`, as `FleetMap` keeps
    one per box, reusing the pair cosines of the map's cache `map_cache`), its cells pooled
    to its pixels and drawn as a PNG. The tiles are a row of
    them from the site's centre at the zoom of one pixel per cell of the default tiling
    square, one per question: each drawn first for its question (cold: the box's state made),
    then for the next question (warm: a new question on a tile already drawn)."""
    tiling = QuerySettings()
    resolution_m = config.fusion.resolution_m
    zoom = max(0, round(math.log2(tiling.tile_world_side_m / (TILE_PX * resolution_m))))
    centre = (map_cells.mean(axis=0) + 0.5) * resolution_m
    tile_m = tiling.tile_world_side_m / (1 << zoom)
    column = int((centre[0] - tiling.tile_world_origin_m[0]) // tile_m)
    row = int((tiling.tile_world_origin_m[1] + tiling.tile_world_side_m - centre[1]) // tile_m)

    def draw(grid, q: NDArray[np.float32], cache: scoring.ScoringCache) -> float:
        start = time.perf_counter()
        scores = scoring.score_layers_many(placed, q[None, :], 0.0, config, cache=cache,
                                           region_m=grid.box_m())[0]
        inside = scoring.restrict(scores, grid.box_m())
        raster = scoring.pooled_heatmap(inside, grid.origin_m, grid.cell_m, grid.width,
                                        grid.height)
        render_heatmap_png(wire.Heatmap.build(raster.origin_m, raster.resolution_m,
                                              raster.values))
        return (time.perf_counter() - start) * 1e3

    # The row kept inside the tiling (a 10 M-cell site reaches 316 m east of the origin).
    first = min(max(column - len(questions) // 2, 0), (1 << zoom) - len(questions))
    cold, warm = [], []
    for i, q in enumerate(questions):
        grid = tile_grid(zoom, first + i, min(max(row, 0), (1 << zoom) - 1),
                         tiling.tile_world_origin_m, tiling.tile_world_side_m)
        cache = scoring.ScoringCache(cosines_from=map_cache)
        cold.append(draw(grid, q, cache))
        warm.append(draw(grid, questions[(i + 1) % len(questions)], cache))
    return cold, warm


def bench_bigmap(cells: int = 10_000_000, dim: int = 768, queries: int = 20, top_k: int = 5,
                 uniform_queries: int = 3, embedding_dtype: str = "int8",
                 threads: int = 1) -> dict:
    """Exact targets on a big room site (`room_site`), pruned and exhaustive in the same run.

    `targets_ms_*` is `pruning.pruned_targets`, `full_scan_ms` the exhaustive pass
    (`score_layers_many` then `top_targets`) for the same questions on the same map, both after
    the map's query-independent state is made (it is kept while the map is unchanged, as a
    server keeps it between questions); `targets_equal_exhaustive` whether every question got
    the same targets from both. `uniform_*`: questions in random directions, which the bounds
    cannot prune (every group may hold the best cell). `bytes_per_cell`: the layers' bytes and
    the chunk bounds' per stored cell; `rss_mb`: the process's peak resident memory."""
    torch.set_num_threads(threads)
    config = MappingConfig().replace(fusion={"embedding_dtype": embedding_dtype})
    rng = np.random.default_rng(1)
    start = time.perf_counter()
    placed, protos = room_site(cells, dim, config, rng)
    build_s = time.perf_counter() - start
    stored = sum(len(p.layer) for p in placed)
    cache, index = scoring.ScoringCache(), pruning.BoundIndex()
    start = time.perf_counter()
    cache.prepare(placed, 0.0, config)
    state_s = time.perf_counter() - start
    start = time.perf_counter()
    index.rows([chunk for p in placed for chunk in p.layer if chunk.size])
    bounds_s = time.perf_counter() - start
    separation = config.query.target_separation_m

    def both(q: NDArray[np.float32], cache: scoring.ScoringCache,
             index: pruning.BoundIndex) -> tuple[float, float, bool, pruning.PruneStats]:
        stats = pruning.PruneStats()
        t0 = time.perf_counter()
        pruned = pruning.pruned_targets(placed, q, 0.0, config, cache, index, top_k,
                                        separation, "ltm", stats)
        t1 = time.perf_counter()
        scores = scoring.score_layers_many(placed, q[None, :], 0.0, config, None, cache)[0]
        full = scoring.top_targets(scores, top_k, separation, "ltm")
        t2 = time.perf_counter()
        del scores
        return (t1 - t0) * 1e3, (t2 - t1) * 1e3, pruned == full, stats

    pruned_ms, full_ms, equal, scored = [], [], True, []
    for q in _questions(protos, queries, rng):
        a, b, same, stats = both(q, cache, index)
        pruned_ms.append(a)
        full_ms.append(b)
        equal &= same
        scored.append(stats.cells_scored / stats.cells)
    uniform_ms, uniform_full_ms, uniform_scored = [], [], []
    for _ in range(uniform_queries):
        a, b, same, stats = both(rng.normal(size=dim).astype(np.float32), cache, index)
        uniform_ms.append(a)
        uniform_full_ms.append(b)
        equal &= same
        uniform_scored.append(stats.cells_scored / stats.cells)
    map_cell_array = cache.state(scoring._occupied(placed), 0.0, config).cells["cells"]
    tile_cold_ms, tile_ms = _tile_ms(placed, config, _questions(protos, TILE_QUESTIONS, rng),
                                     map_cell_array, cache)
    layer_bytes = sum(p.layer.nbytes() for p in placed)
    map_cells = int(map_cell_array.shape[0])
    bound_bytes = index.nbytes
    del cache, index  # the restart measures a map loaded alone
    gc.collect()
    restart = _restart(placed, config, dim, top_k)
    out = {
        "cells": stored,
        "map_cells": map_cells,
        "dim": dim,
        "embedding_dtype": embedding_dtype,
        "bytes_per_cell": round((layer_bytes + bound_bytes) / stored, 1),
        "bound_bytes_per_cell": round(bound_bytes / stored, 1),
        "rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "targets_ms_p50": _p(pruned_ms, 50),
        "targets_ms_p99": _p(pruned_ms, 99),
        "full_scan_ms": _p(full_ms, 50),
        "targets_over_full_scan": round(float(np.median(pruned_ms) / np.median(full_ms)), 4),
        "targets_equal_exhaustive": bool(equal),
        "cells_scored_fraction_p50": round(float(np.median(scored)), 4),
        "tile_ms_p50": _p(tile_ms, 50),
        "tile_cold_ms_p50": _p(tile_cold_ms, 50),
        "uniform_targets_ms_p50": _p(uniform_ms, 50) if uniform_ms else None,
        "uniform_full_scan_ms": _p(uniform_full_ms, 50) if uniform_ms else None,
        "uniform_cells_scored_fraction": (round(float(np.median(uniform_scored)), 4)
                                          if uniform_ms else None),
        **restart,
        "build_s": round(build_s, 1),
        "state_s": round(state_s, 2),
        "bounds_s": round(bounds_s, 2),
        "queries": queries,
        "top_k": top_k,
        "threads": threads,
    }
    out["machine_probe_ms"] = machine_probe_ms()
    return out


STORAGE_DTYPES = ("float32", "float16", "int8")


def bench_int8(frames: int | None = 120, scenarios: tuple[str, ...] | None = None) -> dict:
    """int8 storage against float16 on the shipped scenarios: each storage fuses the same
    encoded frames (oracle encoder, the scenario's first `frames`), then every class of the
    scenario is asked of every memory. `top1_agreement`: the share of (scenario, memory, class)
    whose top-1 target is the same cell; `top1_within_separation`: within target_separation_m;
    `top1_as_good`: the share whose int8 top-1 ranks, in the float16 map, within 1 % of the
    float16 top-1 (an equally good place: an oracle map holds many cells of one score, and
    rounding breaks their ties otherwise); `heatmap_max_error`: the largest
    |H_int8 - H_float16| over the cells both hold; `bytes_per_cell` of each storage.
    `top1_same_object`: the share whose two top-1 targets send a robot to the same object (the
    same instance of the asked class within the eval's top-1 radius, or, both off every
    instance, within target_separation_m of each other): the eval's top-1 asks exactly this of
    one map, so it is the agreement a user of the answers sees; `float16_vs_float32` gives the
    same figures for float16 against float32 storage: how far a finer storage's own rounding
    moves the answers (the ceiling of these metrics)."""
    from crossmaps.services.encoder.oracle import class_phrase
    from crossmaps.services.mapper.fleet import FleetMap
    from crossmaps.shared.sim.scenario import load_scenario, shipped_scenarios
    from crossmaps.shared.sim.world import SimWorld
    from crossmaps.shared.tiles import TileLayout
    from crossmaps.tools.evaluation import _embedders, apply_corrections, encode_stream

    separation = MappingConfig().query.target_separation_m
    pairs = {"int8": ("float16", "int8"), "float16_vs_float32": ("float32", "float16")}
    tallies = {pair: _Agreement() for pair in pairs}
    per_scenario = {}
    nbytes = {dtype: [0, 0] for dtype in STORAGE_DTYPES}
    for name in scenarios or shipped_scenarios():
        spec = load_scenario(name)
        stream = encode_stream(spec, max_frames=frames)
        embedder = _embedders(spec, 1)[0]
        fleets = {}
        for dtype in STORAGE_DTYPES:
            config = MappingConfig().replace(fusion={"embedding_dtype": dtype})
            layout = TileLayout.from_config(config.tiling, spec.camera.width, spec.camera.height)
            fleet = FleetMap(config, embedder.dim)
            fleet.set_map_T_odom("rover0", SimWorld(spec, 0, 1).initial_map_T_odom)
            for step in stream.steps:
                for frame in step:
                    apply_corrections(fleet, "rover0", frame)
                    fleet.integrate("rover0", frame.stamp_s, frame.depth_m, frame.intrinsics,
                                    frame.odom_T_camera, frame.tiles, layout)
            fleets[dtype] = fleet
            counts = fleet.cell_counts()
            nbytes[dtype][0] += fleet.nbytes()
            nbytes[dtype][1] += counts["stm"] + counts["ltm"]
        texts = {q.class_name: q.text for q in spec.queries}
        questions = [embedder.embed_text([texts.get(cls, class_phrase(cls))])[0]
                     for cls in spec.class_names]
        objects = spec.placed_objects(stream.steps[-1][-1].stamp_s)
        instances = [[o for o in objects if o.present and o.class_name == cls]
                     for cls in spec.class_names]
        for pair, (finer, coarser) in pairs.items():
            same_before = tallies[pair].same
            asked_before = tallies[pair].asked
            tallies[pair].compare(fleets[finer], fleets[coarser], questions, instances,
                                  separation)
            if pair == "int8":
                per_scenario[name] = {"asked": tallies[pair].asked - asked_before,
                                      "top1_same_cell": tallies[pair].same - same_before}
    return {
        "scenarios": per_scenario,
        "frames": frames,
        **tallies["int8"].figures(),
        "float16_vs_float32": tallies["float16_vs_float32"].figures(),
        **{f"bytes_per_cell_{dtype}": round(nbytes[dtype][0] / max(nbytes[dtype][1], 1), 1)
           for dtype in ("float16", "int8")},
    }


class _Agreement:
    """How often a coarser storage's answers agree with a finer one's (see `bench_int8`)."""

    def __init__(self) -> None:
        self.asked = self.same = self.near = self.good = self.same_object = 0
        self.worst = 0.0

    def compare(self, finer, coarser, questions: list[NDArray[np.float32]],
                instances: list[list], separation_m: float) -> None:
        """Tally one scenario: `questions[i]` asks for the class whose present objects are
        `instances[i]`."""
        from crossmaps.shared.geometry import cell_of

        for q, objects in zip(questions, instances, strict=True):
            for memory in ("stm", "ltm"):
                a, b = (fleet.query(q, memory, top_k=1) for fleet in (finer, coarser))
                if not a.targets and not b.targets:
                    continue
                self.asked += 1
                if a.targets and b.targets:
                    ta, tb = a.targets[0], b.targets[0]
                    distance = math.hypot(ta.x_m - tb.x_m, ta.y_m - tb.y_m)
                    self.same += distance < 1e-9
                    self.near += distance < separation_m
                    self.same_object += same_object(ta, tb, objects, separation_m)
                    pick = np.flatnonzero((a.scores.cells == cell_of(
                        np.array([[tb.x_m, tb.y_m]]), a.scores.resolution_m)).all(axis=1))
                    best = float(a.scores.rank.max())
                    self.good += bool(pick.size) and float(a.scores.rank[pick[0]]) >= 0.99 * best
                heat_a = {tuple(c): h for c, h in zip(a.scores.cells.tolist(),
                                                      a.scores.heat.tolist(), strict=True)}
                for c, h in zip(b.scores.cells.tolist(), b.scores.heat.tolist(), strict=True):
                    if tuple(c) in heat_a:
                        self.worst = max(self.worst, abs(h - heat_a[tuple(c)]))

    def figures(self) -> dict:
        asked = max(self.asked, 1)
        return {"asked": self.asked, "top1_agreement": round(self.same / asked, 4),
                "top1_within_separation": round(self.near / asked, 4),
                "top1_same_object": round(self.same_object / asked, 4),
                "top1_as_good": round(self.good / asked, 4),
                "heatmap_max_error": round(self.worst, 5)}


def same_object(a: scoring.Target, b: scoring.Target, objects: list,
                separation_m: float) -> bool:
    """Whether two top-1 targets send a robot to the same place as the eval judges one: onto
    the same one of `objects` (the nearest footprint within the eval's top-1 radius), or, both
    onto none of them, within `separation_m` of each other."""
    from crossmaps.tools.evaluation import TOP1_RADIUS_M, footprint_distance_m

    def under(target: scoring.Target) -> int | None:
        distances = [footprint_distance_m(o, target.x_m, target.y_m) for o in objects]
        if not distances or min(distances) > TOP1_RADIUS_M:
            return None
        return int(np.argmin(distances))

    which = under(a)
    if which != under(b):
        return False
    return which is not None or math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) < separation_m


COMMIT_CHUNKS = 1024
"""Chunks the restart bench writes to the map file in one transaction (~1 M cells)."""


def _restart(placed: list[scoring.PlacedLayer], config: MappingConfig, dim: int,
             top_k: int) -> dict:
    """Commit the site to a map file (a row per chunk), drop it, and time a restart: opening
    the file (its integrity check reads all of it) and loading every chunk (`restart_s`),
    then what the first question after it needs (the pass state, the chunk bounds and the
    pruned pass: `first_targets_after_restart_s`). The layers in `placed` are emptied."""
    import tempfile
    from pathlib import Path

    from crossmaps.services.mapper.fleet import FleetMap
    from crossmaps.services.mapper.store import MapStore, snapshot_dirty

    fleet = FleetMap(config, dim)
    for i, p in enumerate(placed):
        rover = f"rover{i}"
        fleet.rover(rover).ltm = p.layer
        fleet.set_map_T_odom(rover, p.map_T_layer)
    q = placed[0].layer.chunks[next(iter(placed[0].layer.chunks))].vectors(slice(0, 1))[0]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bigmap.sqlite"
        start = time.perf_counter()
        with MapStore(path, config, dim, "bench:bigmap") as store:
            # COMMIT_CHUNKS at a time, each dropped once written: a snapshot of the whole
            # map at once is a second copy of it (9 GB at 10 M cells).
            for p in placed:
                keys = list(p.layer.chunks)
                for lo in range(0, len(keys), COMMIT_CHUNKS):
                    p.layer.mark_dirty(keys[lo:lo + COMMIT_CHUNKS])
                    chunks, rovers = snapshot_dirty(fleet)
                    store.commit(chunks, rovers)
                    del chunks
                    for key in keys[lo:lo + COMMIT_CHUNKS]:
                        del p.layer.chunks[key]
        commit_s = time.perf_counter() - start
        file_mb = path.stat().st_size / 2**20
        del fleet
        gc.collect()
        start = time.perf_counter()
        restored = FleetMap(config, dim)
        with MapStore(path, config, dim, "bench:bigmap") as store:
            store.load_into(restored)
        restart_s = time.perf_counter() - start
        start = time.perf_counter()
        pruning.pruned_targets(restored.placed_layers("ltm"), q, 0.0, config,
                               scoring.ScoringCache(), pruning.BoundIndex(), top_k,
                               config.query.target_separation_m, "ltm")
        first_s = time.perf_counter() - start
        cells = sum(restored.cell_counts().values())
    return {"restart_s": round(restart_s, 2), "restored_cells": cells,
            "commit_s": round(commit_s, 1), "file_mb": round(file_mb, 1),
            "first_targets_after_restart_s": round(first_s, 2)}
