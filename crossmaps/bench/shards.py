"""One map on one mapper against the same map split across mapper shards, each a process:
the same questions asked of both, back to back, and their answers compared.

The map is `bigmap.room_site` (rooms, walls and objects; two rovers' LTM layers overlapping on a
tenth of the site), committed once whole to a map file and once per shard to a file of the
cells the shard owns (`shared/shards.py`: regions of `region_chunks` chunks, rendezvous
hashing); a mapper process restores each (`crossmaps mapper --store`, and `--shard-id` for the
shards), on one router. Each question (an object kind's prototype with noise, a new one each
time, so no process has its products cached) goes to the whole mapper (`map/score`, one pass)
and to the shards through the query service's own fan-out (`services/query/fanout.py`: the
background phase, then the answer phase, every shard at once), alternating, so both see the
same machine. `query_ms_p50_single` and `query_ms_p50_sharded` are the medians, `speedup`
their ratio, `shard_background_ms_mean` and `shard_answer_ms_mean` what a shard spent on each
phase of a question (its pass is the first), `answers_equal` whether every question got the
same targets (position, score and confidence) from both. The background quantile is taken
over every cell here (the mappers' `target_contrast_cells` above the map's size), so that the
shards' merged background is the one map's exactly; with the default sample of 100,000 cells
a split map's background is the quantile of its shards' samples, close but not the same.

Then one shard is killed (SIGKILL) and a question asked: `partial_answers_flagged` counts the
answers that came back within the deadline flagged partial with the missing shard named
(`partial_answer_ms`). Then a shard is killed under a stream and restarted from its file
(`shard_kill_under_stream`: its own stack, as the big map's model is no encoder's, with the
same number of site cells at the oracle's width in its files, so that it restores as long):
`frames_lost_on_shard_kill` and `frames_doubled_on_shard_kill` compare its file with a whole
mapper's that never died, `killed_shard_cells_unlike_whole` its cells with the whole map's,
bit for bit.

Between the two, a correction moves one rover's layer (`MIGRATION_SHIFT_M` east and north, a
few degrees of yaw) across region borders: every mapper applies it, each shard hands the cells
that left its regions over to their new owners (`services/mapper/migration.py`), and once
every shard's outbox is empty the questions are asked again: `migrated_cells` the cells the
shards received (and acknowledged), `migration_s` how long from the correction until the
last was acknowledged, `answers_equal_after_migration` whether the targets of both are the
same places, with their scores and confidences within float32 rounding (a moved cell's
accumulations sum in another order in another chunk), `handover_answers_flagged` the
answers, asked while the outboxes were not empty, that named regions in hand-over.
"""

from __future__ import annotations

import gc
import math
import signal
import statistics
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from crossmaps.bench.bigmap import FLOOR_KINDS, OBJECT_KINDS, WALL_KINDS, room_site
from crossmaps.bench.probe import machine_probe_ms
from crossmaps.tools.procs import free_port, services, sim_bridge_argv

MODEL_ID = "bench:shards"
MIGRATION_SHIFT_M = (3.3, 1.7, 4.0)
"""The correction that moves a rover's layer across borders: metres east, north, degrees."""
DEADLINE_S = 120.0
"""A question's deadline: a pass over millions of cells on a busy 2-core VM takes seconds."""


def _split_layers(placed: list, ownership, shard: str, config):
    """The rovers' layers holding only the cells whose map cells `shard` owns (exact copies
    of their arrays, in chunks of their own)."""
    from crossmaps.services.mapper.cells import CellLayer, Chunk
    from crossmaps.services.mapper.scoring import place_cells

    out = []
    for p in placed:
        layer = CellLayer(p.layer.dim, config.fusion.resolution_m, config.fusion.chunk_cells,
                          config.fusion.embedding_dtype)
        for chunk in p.layer:
            if chunk.size == 0:
                continue
            cells = place_cells(chunk.cells(), config.fusion.resolution_m, p.map_T_layer)
            chosen = np.flatnonzero(ownership.mask(cells, shard))
            if chosen.size:
                arrays = chunk.arrays()
                layer.chunks[chunk.key] = Chunk.from_arrays(
                    chunk.key, chunk.chunk_cells, {k: v[chosen] for k, v in arrays.items()})
        out.append((layer, p.map_T_layer))
    return out


def _commit(path: Path, layers: list, config, dim: int, model_id: str = MODEL_ID,
            rover: str = "rover") -> int:
    """A map file of the rovers' LTM layers (rover0, rover1 by default, placed by their
    poses)."""
    from crossmaps.services.mapper.fleet import FleetMap
    from crossmaps.services.mapper.store import MapStore, snapshot_dirty

    fleet = FleetMap(config, dim)
    for i, (layer, pose) in enumerate(layers):
        fleet.rover(f"{rover}{i}").ltm = layer
        fleet.set_map_T_odom(f"{rover}{i}", pose)
        layer.mark_dirty(list(layer.chunks))
    with MapStore(path, config, dim, model_id) as store:
        chunks, rovers = snapshot_dirty(fleet)
        store.commit(chunks, rovers)
    return sum(fleet.cell_counts().values())


def _load(path: Path, config):
    """The map a map file holds (a FleetMap)."""
    from crossmaps.services.mapper.fleet import FleetMap
    from crossmaps.services.mapper.store import MapStore, read_map_meta

    meta = read_map_meta(path)
    if meta is None:
        raise RuntimeError(f"{path}: no map file")
    fleet = FleetMap(config, int(meta["dim"]), default_map_T_odom=None)
    with MapStore(path, config, int(meta["dim"]), meta["model_id"], read_only=True) as store:
        store.load_into(fleet)
    return fleet


def map_chunks(fleet) -> Iterator[tuple[tuple, object]]:
    """Every occupied chunk of a map, keyed (rover, piece, memory, chunk key): each rover's
    pieces and its settled layers, the whole state fusion writes."""
    for rover_id, rover in fleet.rovers.items():
        owned = [(p.piece_id, p.layers) for p in rover.track.pieces]
        owned.append(("settled", rover.track.settled))
        for piece_id, layers in owned:
            for memory in ("stm", "ltm"):
                for key, chunk in layers[memory].chunks.items():
                    if chunk.size:
                        yield (rover_id, piece_id, memory, key), chunk


def _per_cell(path: Path, config, rovers: tuple[str, ...] | None
              ) -> dict[tuple, dict[str, np.ndarray]]:
    """A map file's cells (of `rovers`, None: all), by (rover, piece, memory, cell), each
    with its values."""
    out = {}
    for (rover_id, piece_id, memory, _), chunk in map_chunks(_load(path, config)):
        if rovers is not None and rover_id not in rovers:
            continue
        arrays = chunk.arrays()
        for i, cell in enumerate(chunk.cells().tolist()):
            out[(rover_id, piece_id, memory, tuple(cell))] = {
                name: values[i] for name, values in arrays.items()}
    return out


def cells_unlike_whole(shard_path: Path, whole_path: Path, config,
                       rovers: tuple[str, ...] | None = None) -> tuple[int, int]:
    """(cells in a shard's map file, of `rovers` or all, those not bit for bit the whole
    map's same cell): a shard holds exactly the one map's cells in its regions
    (`sharding.py`), so a shard that lost a frame, or fused one twice, differs from the whole
    map in the cells it touched."""
    shard = _per_cell(shard_path, config, rovers)
    whole = _per_cell(whole_path, config, rovers)
    unlike = 0
    for key, values in shard.items():
        other = whole.get(key)
        unlike += other is None or any(
            v.dtype != other[name].dtype or not np.array_equal(v, other[name], equal_nan=True)
            for name, v in values.items())
    return len(shard), unlike


STREAM_KILL_AFTER = 20
"""Frames of the stream the whole mapper fuses before a shard is killed under it."""
STREAM_RESTART_S = 1.0
"""How long the killed shard stays down before it is started again (its start-up adds more)."""


def shard_kill_under_stream(root: Path, shards: int, history_frames: int | None = None,
                            site_cells: int = 0, timeout_s: float = 900.0) -> dict:
    """A rover streams (sim:small-clean, rover 1 of 2, in real time: 47 s) through an oracle
    encoder into a whole mapper and `shards` mapper shards (regions of one chunk), each with
    a map file; after STREAM_KILL_AFTER frames the last shard is SIGKILLed, and started
    again from its file STREAM_RESTART_S later while the stream goes on. Once the stream has
    ended and every mapper has fused what it will, every process commits as it stops and the
    killed shard's file is compared with the whole mapper's: `frames_lost_on_shard_kill` and
    `frames_doubled_on_shard_kill` from the rover's frames in each (the file's record, the
    frames restored included), `killed_shard_cells_unlike_whole` the cells of the killed
    shard not bit for bit the whole map's (0: it holds exactly the one map's cells in its
    regions, as a shard that never died), `killed_shard_frames_missed` its own count of the
    frames it knows it never fused, and `killed_shard_frames_held` the frames of the
    replayed histories its file already held. `history_frames` sets the shards'
    `shard_history_frames` (None: the default), to see what a short history loses.
    `site_cells` puts a room site of that many cells (`bigmap.room_site`, two other rovers'
    LTM at the oracle's width, int8) in every map file first, split by the shards' regions,
    so that the killed shard's restore takes as long as a big map's (`shard_restore_s`);
    the comparison is over the streamed rover's cells."""
    from crossmaps.shared.config import MappingConfig
    from crossmaps.shared.transport import ZenohFlags, open_session

    ids = tuple(f"shard{i}" for i in range(shards))
    killed = ids[-1]
    toml = root / "stream.toml"
    history = "" if history_frames is None else f"shard_history_frames = {history_frames}\n"
    toml.write_text(f"{history}[mapping.fusion]\nembedding_dtype = \"int8\"\n"
                    f"[shards]\nshard_ids = [{', '.join(f'{i!r}' for i in ids)}]\n"
                    "region_chunks = 1\n".replace("'", '"'))
    config = MappingConfig().replace(fusion={"embedding_dtype": "int8"})
    if site_cells:
        _commit_site(root, site_cells, ids, config)
    endpoint = f"tcp/127.0.0.1:{free_port()}"

    def shard_argv(shard: str) -> list[str]:
        return ["mapper", "--connect", endpoint, "--store", str(root / f"stream-{shard}.sqlite"),
                "--shard-id", shard, "--mapper-config", str(toml)]

    with services(root / "stream-logs") as procs:
        procs.spawn("router", "router", "--listen", endpoint)
        procs.spawn("encoder", "encoder", "--connect", endpoint, "--encoder", "oracle")
        procs.spawn("whole", "mapper", "--connect", endpoint, "--store",
                    str(root / "stream-whole.sqlite"), "--mapper-config", str(toml))
        for shard in ids:
            procs.spawn(shard, *shard_argv(shard))
        for name in ("encoder", "whole", *ids):
            procs.wait_log(name, "mapper ready" if name != "encoder" else "ready", timeout_s)
        with open_session(ZenohFlags(connect=(endpoint,))) as session:
            after, restore_s = _stream_and_kill(procs, session, endpoint, killed, shard_argv,
                                                timeout_s)
        for name in (killed, "whole"):  # each commits as it stops
            procs.running[name].send_signal(signal.SIGTERM)
            procs.running[name].wait(60)

    def frames(path: Path) -> int:
        rover = _load(path, config).rovers.get("rover1")
        return 0 if rover is None else rover.frames_fused

    whole, shard = frames(root / "stream-whole.sqlite"), frames(root / f"stream-{killed}.sqlite")
    cells, unlike = cells_unlike_whole(root / f"stream-{killed}.sqlite",
                                       root / "stream-whole.sqlite", config, ("rover1",))
    return {"stream_frames": whole, "shard_restore_s": round(restore_s, 1),
            "stream_site_cells": site_cells, "frames_lost_on_shard_kill": max(0, whole - shard),
            "frames_doubled_on_shard_kill": max(0, shard - whole),
            "killed_shard_cells": cells, "killed_shard_cells_unlike_whole": unlike,
            "killed_shard_frames_missed": after.get("shard.frames_missed", -1),
            "killed_shard_frames_held": after.get("shard.frames_held", -1),
            "killed_shard_frames_fused_after_restart": after.get("frames_fused", -1)}


def _stream_and_kill(procs, session, endpoint: str, killed: str, shard_argv,
                     timeout_s: float) -> tuple[dict[str, int], float]:
    """Stream, kill `killed` after STREAM_KILL_AFTER frames, restart it, wait for the stream's
    end and for every mapper to settle (2 s with nothing new anywhere); the killed shard's
    counters then, and how long its second start took (to "mapper ready")."""
    from crossmaps.shared.client import MapClient

    client = MapClient(session)

    def counters() -> dict[str, dict[str, int]]:
        return {h.instance_id: dict(h.counters) for h in client.health("mapper")}

    procs.spawn("bridge", *sim_bridge_argv(["--connect", endpoint], "small-clean", 1, 2, "1"))
    deadline = time.monotonic() + timeout_s
    while counters().get("mapper", {}).get("rover_frames.rover1", 0) < STREAM_KILL_AFTER:
        if time.monotonic() > deadline or procs.exited("bridge"):
            raise RuntimeError(f"the stream never reached the mappers\n{procs.logs()}")
        time.sleep(0.1)
    procs.kill(killed)
    time.sleep(STREAM_RESTART_S)
    procs.spawn(killed, *shard_argv(killed))
    began = time.monotonic()
    log = procs.log_dir / f"{killed}.log"
    while log.read_text(errors="replace").count("mapper ready") < 2:  # the log appends
        if time.monotonic() > deadline or procs.exited(killed):
            raise RuntimeError(f"{killed} did not start again\n{procs.logs()}")
        time.sleep(0.1)
    restore_s = time.monotonic() - began
    while not procs.exited("bridge"):
        if time.monotonic() > deadline:
            raise RuntimeError(f"the stream did not end\n{procs.logs()}")
        time.sleep(0.5)
    settled, last, now = 0, None, counters()
    while settled < 4 and time.monotonic() < deadline:
        now = counters()
        seen = {k: (c.get("frames_fused"), c.get("queue")) for k, c in now.items()}
        settled = settled + 1 if seen == last and all(q == 0 for _, q in seen.values()) else 0
        last = seen
        time.sleep(0.5)
    return now.get(killed, {}), restore_s


def _commit_site(root: Path, cells: int, ids: tuple[str, ...], config) -> None:
    """A room site of about `cells` cells (rovers site0 and site1, at the oracle's width) in
    the stream's whole map file and, split by regions of one chunk, in each shard's."""
    from crossmaps.services.encoder.oracle import TEXT_DIM, TEXT_MODEL_NAME
    from crossmaps.shared.shards import Ownership, ShardConfig

    ownership = Ownership.from_config(ShardConfig(shard_ids=ids, region_chunks=1),
                                      config.fusion.chunk_cells)
    placed, _ = room_site(cells, TEXT_DIM, config, np.random.default_rng(2))
    model = f"oracle:{TEXT_MODEL_NAME}"
    for shard in ids:
        _commit(root / f"stream-{shard}.sqlite", _split_layers(placed, ownership, shard, config),
                config, TEXT_DIM, model, "site")
    _commit(root / "stream-whole.sqlite", [(p.layer, p.map_T_layer) for p in placed], config,
            TEXT_DIM, model, "site")


def _shifted(pose: np.ndarray) -> np.ndarray:
    """`MIGRATION_SHIFT_M` applied to a placement (in the map frame)."""
    dx, dy, yaw = MIGRATION_SHIFT_M
    c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
    shift = np.array([[c, -s, 0, dx], [s, c, 0, dy], [0, 0, 1, 0], [0, 0, 0, 1]], float)
    return shift @ np.asarray(pose, float)


def _migrate(session, client, ids: tuple[str, ...], pose: np.ndarray, ask,
             timeout_s: float = DEADLINE_S) -> dict:
    """Publish a correction of rover0 to `pose` (all of its evidence), ask while the shards
    hand over, and wait until every mapper applied it and every outbox is empty."""
    import zenoh

    from crossmaps.shared import wire

    keys = wire.Keys()
    correction = wire.MapCorrection(rover_id="rover0", stamp_s=1.0, map_T_odom=pose)
    began = time.perf_counter()
    session.put(keys.correction("rover0"), wire.encode(correction),
                encoding=zenoh.Encoding(wire.encoding_of(wire.MapCorrection)))
    deadline = time.monotonic() + timeout_s
    flagged = asked = 0
    while True:
        counters = {h.instance_id: dict(h.counters) for h in client.health("mapper")}
        applied = all(counters.get(n, {}).get("corrections", 0) >= 1 for n in ("mapper", *ids))
        pending = sum(counters.get(n, {}).get("migrations_pending", 0) for n in ids)
        if applied and pending == 0:
            break
        if time.monotonic() > deadline:
            raise RuntimeError(f"the hand-over did not end: {counters}")
        if applied and asked < 3:  # an answer meanwhile names the regions in hand-over
            asked += 1
            flagged += bool(ask().handover_regions)
        time.sleep(0.05)
    return {"migrated_cells": sum(counters[n].get("shard.migrated_cells_in", 0) for n in ids),
            "migration_s": round(time.perf_counter() - began, 2),
            "migrations_duplicate": sum(counters[n].get("shard.migrations_duplicate", 0)
                                        for n in ids),
            "handover_answers_flagged": flagged}


def _same_targets(a, b) -> bool:
    """The same places, their scores and confidences within float32 rounding."""
    return bool(a) and len(a) == len(b) and all(
        (x.x_m, x.y_m) == (y.x_m, y.y_m) and math.isclose(x.score, y.score, rel_tol=1e-6,
                                                          abs_tol=1e-7)
        and math.isclose(x.confidence, y.confidence, rel_tol=1e-6, abs_tol=1e-7)
        for x, y in zip(a, b, strict=True))


def _questions(protos: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    kinds = FLOOR_KINDS + WALL_KINDS + rng.integers(0, OBJECT_KINDS, count)
    dim = protos.shape[1]
    return (protos[kinds] + 0.3 * rng.normal(size=(count, dim)) / np.sqrt(dim)).astype(
        np.float32)


def bench_shards(cells: int = 2_000_000, shards: int = 2, dim: int = 768, queries: int = 9,
                 top_k: int = 5, region_chunks: int = 4, embedding_dtype: str = "int8") -> dict:
    from crossmaps.services.query.fanout import ShardFanOut
    from crossmaps.shared import wire
    from crossmaps.shared.client import MapClient
    from crossmaps.shared.config import MappingConfig
    from crossmaps.shared.shards import Ownership, ShardConfig
    from crossmaps.shared.transport import ZenohFlags, open_session

    probe_before = machine_probe_ms()
    contrast_cells = 4 * cells + 1000  # every cell: the merged background is exact
    config = MappingConfig().replace(fusion={"embedding_dtype": embedding_dtype},
                                     query={"target_contrast_cells": contrast_cells})
    ids = tuple(f"shard{i}" for i in range(shards))
    shard_config = ShardConfig(shard_ids=ids, region_chunks=region_chunks)
    ownership = Ownership.from_config(shard_config, config.fusion.chunk_cells)
    rng = np.random.default_rng(1)
    start = time.perf_counter()
    placed, protos = room_site(cells, dim, config, rng)
    build_s = time.perf_counter() - start
    with tempfile.TemporaryDirectory(prefix="crossmaps-bench-shards-") as tmp:
        root = Path(tmp)
        toml = (f'[mapping.fusion]\nembedding_dtype = "{embedding_dtype}"\n'
                f"[mapping.query]\ntarget_contrast_cells = {contrast_cells}\n"
                f"[shards]\nshard_ids = [{', '.join(repr(i) for i in ids)}]\n"
                f"region_chunks = {region_chunks}\n").replace("'", '"')
        (root / "mapper.toml").write_text(toml)
        start = time.perf_counter()
        shard_cells = {}
        for shard in ids:
            shard_cells[shard] = _commit(root / f"{shard}.sqlite",
                                         _split_layers(placed, ownership, shard, config),
                                         config, dim)
        whole_cells = _commit(root / "whole.sqlite",
                              [(p.layer, p.map_T_layer) for p in placed], config, dim)
        commit_s = time.perf_counter() - start
        moved_pose = _shifted(placed[0].map_T_layer)
        del placed
        gc.collect()
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        with services(root / "logs") as procs:
            procs.spawn("router", "router", "--listen", endpoint)
            procs.spawn("whole", "mapper", "--connect", endpoint, "--store",
                        str(root / "whole.sqlite"), "--mapper-config", str(root / "mapper.toml"))
            for shard in ids:
                procs.spawn(shard, "mapper", "--connect", endpoint, "--store",
                            str(root / f"{shard}.sqlite"), "--shard-id", shard,
                            "--mapper-config", str(root / "mapper.toml"))
            start = time.perf_counter()
            for name in ("whole", *ids):
                procs.wait_log(name, "mapper ready", 600)
            restart_s = time.perf_counter() - start
            with open_session(ZenohFlags(connect=(endpoint,))) as session:
                client = MapClient(session, timeout_s=DEADLINE_S)
                fanout = ShardFanOut(wire.Keys(), shard_config, config.fusion.chunk_cells,
                                     config.fusion.resolution_m)

                def single(q: np.ndarray) -> tuple[wire.ScoreReply, float]:
                    begun = time.perf_counter()
                    reply = client.score(q, memory="ltm", top_k=top_k)
                    return reply, (time.perf_counter() - begun) * 1e3

                def sharded(q: np.ndarray):
                    request = wire.TextQueryRequest("bench", memory="ltm", top_k=top_k)
                    begun = time.perf_counter()
                    answer = fanout.ask(session, q, request, DEADLINE_S)
                    return answer, (time.perf_counter() - begun) * 1e3

                warm = _questions(protos, 1, rng)[0]
                single(warm)  # the first pass builds each process's pass state
                sharded(warm)

                def phase_ms() -> dict[str, float]:
                    spent = {h.instance_id: h.counters for h in client.health("mapper")}
                    return {name: sum(spent.get(shard, {}).get(f"shard.{name}_ms", 0)
                                      for shard in ids) for name in ("background", "answer")}

                warmed = phase_ms()
                single_ms, sharded_ms, equal, complete, exact = [], [], True, True, True
                for q in _questions(protos, queries, rng):
                    one, t1 = single(q)
                    split, t2 = sharded(q)
                    single_ms.append(t1)
                    sharded_ms.append(t2)
                    complete &= not split.partial
                    exact &= split.background_exact
                    equal &= ([(t.x_m, t.y_m, t.score, t.confidence) for t in one.targets]
                              == [(t.x_m, t.y_m, t.score, t.confidence)
                                  for t in split.reply.targets]) and bool(one.targets)
                done = phase_ms()
                phases = {name: round((done[name] - warmed[name]) / (len(ids) * queries), 1)
                          for name in done}
                probe = _questions(protos, 1, rng)[0]
                migration = _migrate(session, client, ids, moved_pose,
                                     lambda: sharded(probe)[0], timeout_s=600.0)
                equal_after = True
                for q in _questions(protos, queries, rng):
                    one, split = single(q)[0], sharded(q)[0]
                    equal_after &= _same_targets(one.targets, split.reply.targets)
                    equal_after &= not split.partial and not split.handover_regions
                migration["answers_equal_after_migration"] = bool(equal_after)
                procs.kill(ids[-1])
                partial, partial_ms = sharded(_questions(protos, 1, rng)[0])
                flagged = int(partial.partial and partial.missing_shards == (ids[-1],)
                              and bool(partial.missing_regions))
        kill = shard_kill_under_stream(root, shards, site_cells=cells)
        p50_single, p50_sharded = statistics.median(single_ms), statistics.median(sharded_ms)
    return {
        "cells": whole_cells, "shards": shards, "shard_cells": list(shard_cells.values()),
        "dim": dim, "embedding_dtype": embedding_dtype, "region_chunks": region_chunks,
        "queries": queries,
        "answers_equal": bool(equal and complete and exact),
        "background_exact": bool(exact),
        "query_ms_p50_single": round(p50_single, 1),
        "query_ms_p50_sharded": round(p50_sharded, 1),
        "query_ms_single": [round(t, 1) for t in single_ms],
        "query_ms_sharded": [round(t, 1) for t in sharded_ms],
        "speedup": round(p50_single / p50_sharded, 2),
        "shard_background_ms_mean": phases["background"],
        "shard_answer_ms_mean": phases["answer"],
        **migration,
        "partial_answers_flagged": flagged, "partial_answer_ms": round(partial_ms, 1),
        **kill,
        "build_s": round(build_s, 1), "commit_s": round(commit_s, 1),
        "restart_s": round(restart_s, 1),
        "machine_probe_ms": round((probe_before + machine_probe_ms()) / 2, 1),
    }
