"""`crossmaps map export`: npz grids, a coloured PNG and a nav2 map_server map from a map file."""

import math

import cv2
import numpy as np
import pytest

from crossmaps.services.mapper.fleet import FleetMap
from crossmaps.services.mapper.store import MapStore, snapshot_dirty
from crossmaps.shared.config import MappingConfig
from crossmaps.tools.export import export, load_map


@pytest.fixture(scope="module")
def map_file(tmp_path_factory):
    """A tiny map of two landmarks built from oracle class embeddings, committed to a file."""
    from crossmaps.services.encoder.oracle import LabelOracleEmbedder, class_embeddings

    oracle = LabelOracleEmbedder()
    config = MappingConfig()
    fleet = FleetMap(config, oracle.dim)
    layer = fleet.rover("r0").ltm
    chair, floor = class_embeddings(["chair", "floor"])
    cells = np.array([[10, 20], [11, 20], [30, 25]])
    refs = layer.locate(cells, create=True)
    for key, members, slots in zip(refs.chunk_keys, refs.groups, refs.slots, strict=True):
        chunk = layer.chunks[key]
        for m, slot in zip(members, slots, strict=True):
            chunk.direction[slot] = chair if m < 2 else floor
            chunk.s_norm[slot] = chunk.weight[slot] = chunk.coherence_weight[slot] = 5.0
            chunk.viewpoints[slot] = 0b11
    layer.mark_dirty(refs.chunk_keys)
    fleet.rover("r0").frames_fused = 1
    path = tmp_path_factory.mktemp("map") / "map.sqlite"
    with MapStore(path, config, oracle.dim, oracle.model_id) as store:
        store.commit(*snapshot_dirty(fleet))
    return path


def test_npz_grids(map_file, tmp_path):
    (path,) = export(map_file, "a chair", "ltm", "npz", tmp_path / "out")
    data = np.load(path)
    assert data["heat"].shape == (6, 21)  # iy 20..25, ix 10..30
    np.testing.assert_allclose(data["origin_m"], [1.0, 2.0])
    assert float(data["resolution_m"]) == pytest.approx(0.1)
    assert data["heat"][0, 0] > data["heat"][5, 20]  # the chair cell beats the floor cell
    assert np.isnan(data["heat"][3, 3])  # unobserved
    assert np.isfinite(data["confidence"][0, 0])


def test_png_is_transparent_where_unobserved(map_file, tmp_path):
    (path,) = export(map_file, "a chair", "ltm", "png", tmp_path / "out")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image.shape == (6, 21, 4)
    assert image[5, 0, 3] == 255  # cell (10, 20): bottom row in an image with +y up
    assert image[0, 20, 3] == 255  # cell (30, 25): top row
    assert image[2, 3, 3] == 0


def test_nav2_map_server_files(map_file, tmp_path):
    yaml_path, png_path = export(map_file, "a chair", "ltm", "nav2", tmp_path / "nav")
    fields = dict(line.split(": ", 1) for line in yaml_path.read_text().splitlines())
    assert fields["image"] == png_path.name
    assert fields["mode"] == "scale"
    assert float(fields["resolution"]) == pytest.approx(0.1)
    # origin: the pose of the lower-left pixel = the lower-left corner of cell (10, 20)
    assert [float(v) for v in fields["origin"].strip("[]").split(",")] == pytest.approx(
        [1.0, 2.0, 0.0])
    image = cv2.imread(str(png_path), cv2.IMREAD_UNCHANGED)
    data = np.load(export(map_file, "a chair", "ltm", "npz", tmp_path / "g")[0])
    # map_server reads p = (255 - value) / 255; the bottom-left pixel is cell (10, 20)
    p = (255 - int(image[-1, 0, 0])) / 255
    assert p == pytest.approx(min(1.0, max(0.0, float(data["heat"][0, 0]))), abs=1 / 255)
    assert image[2, 3, 3] == 0  # unknown
    assert not math.isnan(p)


def test_load_map_is_read_only(map_file):
    before = map_file.read_bytes()
    fleet, model_id = load_map(map_file)
    assert model_id.startswith("oracle:")
    assert len(fleet.rovers["r0"].ltm) == 3
    assert map_file.read_bytes() == before



@pytest.fixture(scope="module")
def room_file(tmp_path_factory):
    """Two rovers' LTMs: a chair in a room of floor cells, rover r1 placed 0.7 m east."""
    from crossmaps.services.encoder.oracle import LabelOracleEmbedder, class_embeddings

    oracle = LabelOracleEmbedder()
    config = MappingConfig()
    fleet = FleetMap(config, oracle.dim)
    chair, floor = class_embeddings(["chair", "floor"])
    for rover, cells in (("r0", [(x, y) for x in range(10) for y in range(6)]),
                         ("r1", [(x, y) for x in range(4) for y in range(6)])):
        layer = fleet.rover(rover).ltm
        refs = layer.locate(np.array(cells), create=True)
        for key, members, slots in zip(refs.chunk_keys, refs.groups, refs.slots, strict=True):
            chunk = layer.chunks[key]
            for m, slot in zip(members, slots, strict=True):
                is_chair = rover == "r0" and cells[m] in ((2, 2), (2, 3))
                chunk.direction[slot] = chair if is_chair else floor
                chunk.s_norm[slot] = chunk.weight[slot] = chunk.coherence_weight[slot] = 5.0
                chunk.viewpoints[slot] = 0b11
        layer.mark_dirty(refs.chunk_keys)
        fleet.rover(rover).frames_fused = 1
    fleet.set_map_T_odom("r1", np.array([[1, 0, 0, 0.7], [0, 1, 0, 0], [0, 0, 1, 0],
                                         [0, 0, 0, 1]], float))
    path = tmp_path_factory.mktemp("room") / "room.sqlite"
    tracks = [("r0", 1.0, 0.1, 0.1, 0.0), ("r0", 2.0, 0.5, 0.1, 0.0), ("r0", 3.0, 0.5, 0.4, 1.5),
              ("r1", 2.0, 0.2, 0.3, 3.0)]
    with MapStore(path, config, oracle.dim, oracle.model_id) as store:
        store.commit(*snapshot_dirty(fleet), tracks)
    return path


def test_rrd_recording_loads_back_with_every_entity(room_file, tmp_path):
    from crossmaps.services.encoder.oracle import LabelOracleEmbedder
    from crossmaps.services.mapper.overview import landmarks
    from crossmaps.tools.export import export_rrd
    from crossmaps.tools.recording import read_entities

    texts = ["a chair", "a plant"]
    path = export_rrd(room_file, texts, "ltm", tmp_path / "map")
    assert path.suffix == ".rrd"
    entities = read_entities(path)
    fleet, _ = load_map(room_file)
    with LabelOracleEmbedder() as oracle:
        queries = oracle.embed_text(texts)
    expected_targets = [len(fleet.query(q, "ltm").targets) for q in queries]
    assert expected_targets[0] >= 1
    assert set(entities) == {
        "/__properties", "/map", "/map/landmarks", "/map/confidence/ltm",
        "/map/heatmap/ltm/a\\ chair", "/map/heatmap/ltm/a\\ plant",
        "/map/targets/ltm/a\\ chair", "/map/targets/ltm/a\\ plant",
        "/map/rovers/r0/track", "/map/rovers/r0/pose", "/map/rovers/r1/track",
        "/map/rovers/r1/pose"}
    assert entities["/map"]["Transform3D:scale"] == 1
    # Every LTM cell, the rovers' overlap composed: 10 x 6 + 4 x 6 cells, 3 x 6 of them shared.
    assert len(landmarks(fleet)) == 10 * 6 + 6 == entities["/map/landmarks"]["Points2D:positions"]
    for text, count in zip(texts, expected_targets, strict=True):
        name = text.replace(" ", "\\ ")
        assert entities[f"/map/targets/ltm/{name}"]["Points2D:positions"] == count
        heat = entities[f"/map/heatmap/ltm/{name}"]
        assert heat["Image:buffer"] == heat["Image:format"] == 1  # one image
        assert heat["Transform3D:translation"] == heat["Transform3D:scale"] == 1
    assert entities["/map/confidence/ltm"]["Image:buffer"] == 1
    # The images are the grids: read back the heatmap's pixels and placement.
    from rerun.chunk import RrdReader

    batch = next(c for c in RrdReader(str(path)).stream()
                 if c.entity_path == "/map/heatmap/ltm/a\\ chair").to_record_batch()
    image_format = batch.column("Image:format").to_pylist()[0][0]
    assert (image_format["width"], image_format["height"]) == (11, 6)
    assert batch.column("Transform3D:translation").to_pylist()[0][0] == pytest.approx(
        [0.0, 0.0, 0.0])
    assert batch.column("Transform3D:scale").to_pylist()[0][0] == pytest.approx([0.1, 0.1, 1])
    # The tracks as the map file kept them, r1's placed 0.7 m east by its map <- odom.
    def column(entity, name):
        chunk = next(c for c in RrdReader(str(path)).stream() if c.entity_path == entity)
        return chunk.to_record_batch().column(name).to_pylist()[0]

    np.testing.assert_allclose(column("/map/rovers/r0/track", "LineStrips2D:strips")[0],
                               [[0.1, 0.1], [0.5, 0.1], [0.5, 0.4]], atol=1e-6)
    assert column("/map/rovers/r1/pose", "Points2D:positions")[0] == pytest.approx([0.9, 0.3])
