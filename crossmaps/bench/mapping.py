"""Benchmarks of the mapping core: fusion per frame and queries per map (figures, not tests)."""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np
import torch

from crossmaps.bench.probe import machine_probe_ms
from crossmaps.services.mapper.cells import CellLayer
from crossmaps.services.mapper.fleet import FleetMap
from crossmaps.services.mapper.reference import ReferenceMap
from crossmaps.services.mapper.submaps import Piece, Submap
from crossmaps.shared.config import MappingConfig
from crossmaps.shared.geometry import (
    TUM_DEPTH_UNITS_PER_M,
    Intrinsics,
    decode_depth,
    pose_matrix,
    se2_matrix,
)
from crossmaps.shared.tiles import TileLayout

DEFAULT_TUM = Path(__file__).resolve().parent / "data" / "tum-fr1-xyz-30"
"""The TUM RGB-D frames shipped with the package (30 depth frames of fr1/xyz, CC BY 4.0)."""


def tum_root(tum_dir: str | None) -> Path:
    """The TUM folder a bench reads (`DEFAULT_TUM` by default), or FileNotFoundError that says
    what is missing."""
    root = Path(tum_dir) if tum_dir else DEFAULT_TUM
    for name in ("depth.txt", "groundtruth.txt"):
        if not (root / name).is_file():
            raise FileNotFoundError(f"{root}: not a TUM RGB-D folder (no {name})")
    return root


def _tum_frames(root: Path, count: int) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """(stamp, depth_m, camera pose) of the first `count` depth frames with their nearest pose."""
    import cv2

    def table(name: str) -> list[list[str]]:
        lines = (root / name).read_text().splitlines()
        return [ln.split() for ln in lines if ln and not ln.startswith("#")]

    poses = np.array([[float(x) for x in row] for row in table("groundtruth.txt")])
    frames = []
    for stamp, rel in table("depth.txt")[:count]:
        raw = cv2.imread(str(root / rel), cv2.IMREAD_UNCHANGED)
        row = poses[np.argmin(np.abs(poses[:, 0] - float(stamp)))]
        frames.append((float(stamp), decode_depth(raw, TUM_DEPTH_UNITS_PER_M),
                       pose_matrix(row[1:4], row[4:8])))
    return frames


def bench_fusion(dim: int = 768, frames: int = 10, reference_frames: int | None = None,
                 tum_dir: str | None = None, threads: int = 1, rounds: int = 3) -> dict:
    """Median ms to fuse one 640x480 frame (stride 8, 160 tiles) into the STM and promote, and
    the speedup over the per-point reference on the same frames (the first
    `reference_frames` of them; all by default).

    Each of `rounds` rounds fuses the frames into a fresh map, then runs the reference over
    them into a fresh one; each side's figure is its best round's median. On a shared machine
    whose speed drifts by tens of percent from one minute to the next, one slow phase would
    otherwise decide the ratio (timeit takes the best of its repeats for the same reason)."""
    if rounds < 1:
        raise ValueError("rounds >= 1")
    torch.set_num_threads(threads)
    config = MappingConfig()
    root = tum_root(tum_dir)
    rng = np.random.default_rng(0)
    intrinsics = Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480)
    data = _tum_frames(root, frames)
    source = f"tum:{root.name}"
    layout = TileLayout.from_config(config.tiling, 640, 480)
    frames_data = [(stamp, depth, pose,
                    rng.normal(size=(layout.tile_count, dim)).astype(np.float32))
                   for stamp, depth, pose in data]
    checked = frames_data[:reference_frames]
    # Medians leave the first frame (a warm-up for both) out; the speedup is over the same frames.
    same = slice(1, len(checked)) if len(checked) > 1 else slice(0, 1)
    fast, fast_same, reference, points = [], [], [], []
    for _ in range(rounds):
        # One pass each (interleaving them frame by frame would let the reference's dicts of
        # float64 vectors evict the fast path's working set from the caches between frames).
        fleet = FleetMap(config, dim)
        times, points = [], []
        for stamp, depth, pose, emb in frames_data:
            start = time.perf_counter()
            points.append(fleet.integrate("bench", stamp, depth, intrinsics, pose, emb, layout))
            times.append((time.perf_counter() - start) * 1e3)
        ref_map = ReferenceMap(config, dim)
        ref_times = []
        for stamp, depth, pose, emb in checked:
            start = time.perf_counter()
            ref_map.integrate(depth, intrinsics, pose, emb, layout, stamp)
            ref_times.append((time.perf_counter() - start) * 1e3)
        fast.append(statistics.median(times[1:] if len(times) > 1 else times))
        fast_same.append(statistics.median(times[same]))
        reference.append(statistics.median(ref_times[same]))
    return {
        "ms_per_frame": round(min(fast), 3),
        "points_per_frame": int(statistics.median(points)),
        "tiles": layout.tile_count,
        "dim": dim,
        "ref_ms_per_frame": round(min(reference), 1),
        "speedup": round(min(reference) / min(fast_same), 1),
        "speedup_frames": len(checked[same]),
        "round_speedups": [round(r / f, 1) for r, f in zip(reference, fast_same, strict=True)],
        "rounds": rounds,
        "frames": len(data),
        "source": source,
        "threads": threads,
        "machine_probe_ms": machine_probe_ms(),
    }


def synthetic_layer(cells: int, dim: int, config: MappingConfig,
                    rng: np.random.Generator) -> CellLayer:
    """A layer of `cells` random cells packed into a square region."""
    fusion = config.fusion
    layer = CellLayer(dim, fusion.resolution_m, fusion.chunk_cells, fusion.embedding_dtype)
    side = int(np.ceil(np.sqrt(cells)))
    idx = np.arange(cells)
    grid = np.stack([idx % side, idx // side], axis=1).astype(np.int64)
    refs = layer.locate(grid, create=True, stamp_s=0.0)
    for key, members, slots in zip(refs.chunk_keys, refs.groups, refs.slots, strict=True):
        chunk = layer.chunks[key]
        vec = rng.normal(size=(members.size, dim)).astype(np.float32)
        vec /= np.linalg.norm(vec, axis=1, keepdims=True)
        chunk.set_vectors(slots, vec)
        chunk.s_norm[slots] = rng.uniform(0.5, 5.0, members.size)
        chunk.weight[slots] = rng.uniform(0.5, 10.0, members.size)
        chunk.coherence_weight[slots] = chunk.weight[slots] * rng.uniform(1.0, 3.0, members.size)
        chunk.viewpoints[slots] = rng.integers(0, 256, members.size)
        chunk.count[slots] = 10
    return layer


def submap_pieces(cells: int, count: int, dim: int, config: MappingConfig,
                  rng: np.random.Generator) -> list[tuple[CellLayer, np.ndarray]]:
    """`cells` random cells spread over `count` overlapping submaps: square patches laid in two
    tilings of one area, the second offset by half a patch, so that most map cells hold two
    entries; each patch turned by up to 2 degrees about its centre and moved by up to 0.1 m,
    as a trajectory correction leaves neighbouring submaps. Returns (layer, map <- layer)."""
    fusion = config.fusion
    res = fusion.resolution_m
    per = max(1, cells // count)
    side = int(np.ceil(np.sqrt(per)))
    across = int(np.ceil(np.sqrt(count / 2)))
    pieces = []
    for i in range(count):
        tiling, k = divmod(i, int(np.ceil(count / 2)))
        row, col = divmod(k, across)
        origin = (np.array([col, row]) * side + tiling * side / 2) * res
        layer = synthetic_layer(per, dim, config, rng)
        # map <- patch: turned about the patch's centre, which lands at its place (+ jitter).
        pose = se2_matrix(0.0, 0.0, np.radians(rng.uniform(-2.0, 2.0)))
        centre = np.full(2, side * res / 2)
        pose[:2, 3] = origin + rng.uniform(-0.1, 0.1, 2) + centre - pose[:2, :2] @ centre
        pieces.append((layer, pose))
    return pieces


def _timed_queries(fleet: FleetMap, touch: list, dim: int, rng: np.random.Generator,
                   queries: int, top_k: int) -> dict[bool, list[float]]:
    """ms per query (cosine, raster, top-k) on a map that changed since the last query (one
    chunk written before it, as fusion leaves it) and on one that did not."""
    from crossmaps.services.mapper.scoring import heatmap

    times: dict[bool, list[float]] = {True: [], False: []}
    for i in range(2 * queries):
        changed = i % 2 == 0
        if changed:
            touch[i // 2 % len(touch)].touch()  # as a block written by fusion leaves it
        q = rng.normal(size=dim).astype(np.float32)
        start = time.perf_counter()
        result = fleet.query(q, "stm", top_k=top_k)
        heatmap(result.scores)
        times[changed].append((time.perf_counter() - start) * 1e3)
    return times


def bench_query(cells: int = 100_000, dim: int = 768, queries: int = 20, top_k: int = 5,
                threads: int = 1, submaps: int = 0) -> dict:
    """Median ms for one query (cosine, heatmap raster and top-k targets) over an STM map that
    changed since the last query (`ms_per_query`: one chunk is written before each, so the
    pass redoes its query-independent part for what changed, as it does while rovers stream),
    and over an unchanged map (`ms_per_query_unchanged_map`: that part is reused). With
    `submaps`, the same figures for the same number of cells spread over that many overlapping
    submaps of one rover, each placed by its own transform (`submap_pieces`), measured in turn
    with the single layer in the same run: `submaps_cost_ratio` is theirs over its."""
    torch.set_num_threads(threads)
    config = MappingConfig()
    rng = np.random.default_rng(1)
    fleet = FleetMap(config, dim)
    rover = fleet.rover("bench")
    rover.stm = synthetic_layer(cells, dim, config, rng)
    fleet.last_update_s = 0.0
    touch_single = [next(iter(rover.stm))]
    split = None
    if submaps:
        split = FleetMap(config, dim)
        track = split.rover("bench").track
        pieces = submap_pieces(cells, submaps, dim, config, rng)
        layers = split.layer_ops
        track.pieces = [
            Piece(i, {"stm": layer, "ltm": layers.new_layer()},
                  [Submap(float(i), pose, 0.0)], pose) for i, (layer, pose) in enumerate(pieces)]
        split.last_update_s = 0.0
        touch_split = [next(iter(layer)) for layer, _ in pieces[::max(1, submaps // 10)]]
    times = {True: [], False: []}
    split_times = {True: [], False: []}
    rounds = 4
    for _ in range(rounds):  # in turns: the machine's speed drifts between them
        part = _timed_queries(fleet, touch_single, dim, rng, max(1, queries // rounds), top_k)
        for changed in (True, False):
            times[changed] += part[changed]
        if split is not None:
            part = _timed_queries(split, touch_split, dim, rng, max(1, queries // rounds), top_k)
            for changed in (True, False):
                split_times[changed] += part[changed]
    stored = len(rover.stm)
    out = {
        "ms_per_query": round(statistics.median(times[True][1:]), 3),
        "ms_per_query_unchanged_map": round(statistics.median(times[False][1:]), 3),
        "cells": stored,
        "dim": dim,
        "bytes_per_cell": round(rover.stm.nbytes() / stored, 1),
        "embedding_dtype": config.fusion.embedding_dtype,
        "threads": threads,
    }
    if split is not None:
        composed = len(split.scores(rng.normal(size=dim), "stm"))
        out.update({
            "submaps": submaps,
            "submap_cells": split.cell_counts()["stm"],
            "map_cells_of_submaps": composed,
            "entries_per_map_cell": round(split.cell_counts()["stm"] / composed, 2),
            "ms_per_query_submaps": round(statistics.median(split_times[True][1:]), 3),
            "ms_per_query_submaps_unchanged_map": round(
                statistics.median(split_times[False][1:]), 3),
        })
        out["submaps_cost_ratio"] = round(out["ms_per_query_submaps"] / out["ms_per_query"], 3)
    out["machine_probe_ms"] = machine_probe_ms()
    return out


def bench_persistence(cells: int = 100_000, dim: int = 768, frames: int = 30,
                      kills: int = 5, tum_dir: str | None = None) -> dict:
    """Cost of incremental commits per fused frame, restart time of a 100,000-cell map, and the
    worst loss over SIGKILL trials of a real mapper process during a stream."""
    import tempfile

    from crossmaps.services.mapper.store import BackgroundCommitter, MapStore, snapshot_dirty

    config = MappingConfig()
    rng = np.random.default_rng(2)
    intrinsics = Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480)
    data = _tum_frames(tum_root(tum_dir), frames)
    layout = TileLayout.from_config(config.tiling, 640, 480)
    with tempfile.TemporaryDirectory() as tmp:
        fleet = FleetMap(config, dim)
        fuse_ms, commit_ms = [], []
        writer = BackgroundCommitter(MapStore(Path(tmp) / "frames.sqlite", config, dim, "bench"))
        for i, (stamp, depth, pose) in enumerate(data):
            emb = rng.normal(size=(layout.tile_count, dim)).astype(np.float32)
            start = time.perf_counter()
            fleet.integrate("bench", stamp, depth, intrinsics, pose, emb, layout)
            fuse_ms.append((time.perf_counter() - start) * 1e3)
            if i % 5 == 4:  # 10 fps with a commit every 0.5 s, as the mapper does
                writer.flush()
                start = time.perf_counter()
                writer.submit(*snapshot_dirty(fleet))  # what the fusion thread pays
                commit_ms.append((time.perf_counter() - start) * 1e3)
        writer.close()
        big = FleetMap(config, dim)
        big.rover("bench").stm = synthetic_layer(cells, dim, config, rng)
        big.rover("bench").stm.mark_dirty(list(big.rover("bench").stm.chunks))
        path = Path(tmp) / "big.sqlite"
        with MapStore(path, config, dim, "bench") as store:
            store.commit(*snapshot_dirty(big))
        start = time.perf_counter()
        restored = FleetMap(config, dim)
        with MapStore(path, config, dim, "bench") as store:
            store.load_into(restored)
        restart_s = time.perf_counter() - start
        file_mb = path.stat().st_size / 2**20
    lost = _kill_trials(kills) if kills else []
    frame_ms = statistics.median(fuse_ms[1:])
    per_frame_commit = sum(commit_ms) / len(fuse_ms)
    return {
        "commit_ms_per_frame": round(per_frame_commit, 3),
        "sqlite_commit_ms": round(writer.commit_ms_total / max(1, writer.commits), 2),
        "fuse_ms_per_frame": round(frame_ms, 3),
        "persistence_overhead_percent": round(100 * per_frame_commit / frame_ms, 1),
        "restart_s": round(restart_s, 3),
        "restart_cells": len(restored.rovers["bench"].stm),
        "store_mb": round(file_mb, 1),
        "kill_trials": len(lost),
        "max_lost_s": round(max(lost), 3) if lost else None,
        "lost_s": [round(v, 3) for v in lost],
    }


def _kill_trials(kills: int) -> list[float]:
    """SIGKILL a real mapper at random moments of a real-time stream; sensor seconds lost each."""
    import os
    import random
    import signal
    import tempfile

    from crossmaps.shared.client import MapClient, ServiceError
    from crossmaps.shared.transport import ZenohFlags, open_session
    from crossmaps.tools.procs import free_port
    from crossmaps.tools.stack import Stack

    rng = random.Random(11)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stack = Stack(endpoint)
    lost: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        mapper = ["mapper", "--connect", endpoint, "--store", str(Path(tmp) / "map.sqlite")]
        try:
            stack.spawn("router", ["router", "--listen", endpoint])
            stack.spawn("mapper", mapper)
            stack.spawn("encoder", ["encoder", "--connect", endpoint, "--encoder", "oracle"])
            with open_session(ZenohFlags(connect=(endpoint,))) as session:
                client = MapClient(session, timeout_s=5.0)
                client.wait_until_alive(120.0)
                stack.spawn("bridge", ["bridge", "--connect", endpoint, "--source",
                                       "sim:office-noisy", "--rover-id", "r0", "--speed", "1"])
                for _ in range(kills):
                    time.sleep(rng.uniform(1.0, 4.0))
                    before = {r.rover_id: r.last_stamp_s for r in client.stats().rovers}
                    os.kill(stack.processes["mapper"].pid, signal.SIGKILL)
                    stack.processes["mapper"].wait()
                    stack.spawn("mapper", mapper)
                    restored = None
                    while restored is None:
                        try:
                            counters = client.health("mapper")[0].counters
                            restored = counters.get("restored_stamp_ms.r0", 0) / 1e3
                        except (ServiceError, IndexError):
                            time.sleep(0.1)
                    lost.append((before.get("r0") or 0.0) - restored)
        finally:
            stack.stop()
    return lost
