"""Label-oracle evaluation encoder: mixtures, label noise, and the real MiniLM text space."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from crossmaps.services.encoder import oracle
from crossmaps.services.encoder.embedder import EmbedderError, FrameForEncoding
from crossmaps.services.encoder.oracle import (
    LabelOracleEmbedder,
    class_embeddings,
    tile_class_fractions,
)
from crossmaps.shared.config import TileScale, TilingConfig
from crossmaps.shared.tiles import TileLayout

CLASSES = ("chair", "floor", "plant", "table", "wall", "lamp")


@pytest.fixture(scope="module")
def embedder() -> LabelOracleEmbedder:
    """One noiseless oracle; the text model loads once for the whole module."""
    return LabelOracleEmbedder()


def _frame(image: NDArray[np.int32], stamp_s: float = 0.0,
           names: tuple[str, ...] = CLASSES) -> FrameForEncoding:
    h, w = image.shape
    return FrameForEncoding(rgb=np.zeros((h, w, 3), np.uint8), class_image=image,
                            class_names=names, stamp_s=stamp_s)


def _blocky_image(rng: np.random.Generator, width: int = 320, height: int = 240,
                  n_classes: int = len(CLASSES)) -> NDArray[np.int32]:
    blocks = rng.integers(0, n_classes, size=(6, 10), dtype=np.int32)
    rows = np.arange(height) * 6 // height
    cols = np.arange(width) * 10 // width
    return blocks[rows[:, None], cols[None, :]]


def _unit(v: NDArray[np.float32]) -> NDArray[np.float32]:
    return v / np.linalg.norm(v)


def test_half_chair_half_floor_is_the_even_mixture(embedder: LabelOracleEmbedder) -> None:
    layout = TileLayout(width=8, height=4, scales=(TileScale("s", cols=2, rows=1, boost=1.0),))
    image = np.zeros((4, 8), np.int32)
    image[:, 2:4] = 1  # tile 0 (columns 0-3): half chair, half floor
    image[:, 4:] = 2  # tile 1: all plant
    names = class_embeddings(CLASSES)
    tiles = embedder.embed_tiles([_frame(image)], layout)[0]
    np.testing.assert_allclose(tiles[0], _unit(0.5 * names[0] + 0.5 * names[1]), atol=1e-6)
    np.testing.assert_allclose(tiles[1], names[2], atol=1e-6)


def test_uneven_mixture_weights_by_area(embedder: LabelOracleEmbedder) -> None:
    layout = TileLayout(width=4, height=4, scales=(TileScale("s", cols=1, rows=1, boost=1.0),))
    image = np.full((4, 4), 3, np.int32)  # table
    image[0, :] = 4  # a quarter wall
    names = class_embeddings(CLASSES)
    tile = embedder.embed_tiles([_frame(image)], layout)[0][0]
    np.testing.assert_allclose(tile, _unit(0.75 * names[3] + 0.25 * names[4]), atol=1e-6)


def test_fractions_match_the_layout_boxes() -> None:
    layout = TileLayout.from_config(TilingConfig(), 150, 97)  # tiles of unequal sizes
    rng = np.random.default_rng(3)
    image = rng.integers(0, len(CLASSES), size=(97, 150), dtype=np.int32)
    fractions = tile_class_fractions(image, len(CLASSES), layout)
    assert fractions.shape == (layout.tile_count, len(CLASSES))
    for t, (x0, y0, x1, y1) in enumerate(layout.boxes()):
        crop = image[y0:y1, x0:x1]
        expected = np.bincount(crop.ravel(), minlength=len(CLASSES)) / crop.size
        np.testing.assert_allclose(fractions[t], expected, atol=1e-6)


def test_shapes_and_unit_norms(embedder: LabelOracleEmbedder) -> None:
    layout = TileLayout.from_config(TilingConfig(), 320, 240)
    rng = np.random.default_rng(0)
    frames = [_frame(_blocky_image(rng), stamp_s=i) for i in range(3)]
    out = embedder.embed_tiles(frames, layout)
    assert len(out) == 3
    for tiles in out:
        assert tiles.shape == (layout.tile_count, 384) == (160, embedder.dim)
        assert tiles.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(tiles, axis=1), 1.0, atol=1e-5)
    assert embedder.embed_tiles([], layout) == []


def test_model_id_says_oracle(embedder: LabelOracleEmbedder) -> None:
    assert embedder.model_id.startswith("oracle:")
    assert embedder.dim == 384


def test_label_noise_fraction_and_wrong_classes(embedder: LabelOracleEmbedder) -> None:
    layout = TileLayout.from_config(TilingConfig(), 320, 240)
    rng = np.random.default_rng(1)
    frames = [_frame(_blocky_image(rng), stamp_s=0.1 * i) for i in range(60)]
    noisy = LabelOracleEmbedder(label_noise=0.2, seed=7)
    names = class_embeddings(CLASSES)
    changed_total, tiles_total = 0, 0
    wrong_counts = np.zeros(len(CLASSES), int)
    for frame, clean, dirty in zip(frames, embedder.embed_tiles(frames, layout),
                                   noisy.embed_tiles(frames, layout), strict=True):
        main_class = tile_class_fractions(frame.class_image, len(CLASSES), layout).argmax(axis=1)
        changed = np.any(np.abs(clean - dirty) > 1e-6, axis=1)
        changed_total += int(changed.sum())
        tiles_total += len(changed)
        for t in np.flatnonzero(changed):
            # A corrupted tile is exactly one wrong class's embedding, never its main class.
            k = int(np.argmax(names @ dirty[t]))
            np.testing.assert_allclose(dirty[t], names[k], atol=1e-6)
            assert k != main_class[t]
            wrong_counts[k] += 1
    # 9600 tiles: the binomial standard deviation of the fraction is 0.004.
    assert abs(changed_total / tiles_total - 0.2) < 0.025
    # Every class serves as a wrong label, none hugely more often than the others.
    assert wrong_counts.min() > 0.5 * wrong_counts.mean()


def test_label_noise_is_reproducible_per_stamp_and_seed() -> None:
    layout = TileLayout.from_config(TilingConfig(), 160, 120)
    image = _blocky_image(np.random.default_rng(2), 160, 120)
    first = LabelOracleEmbedder(label_noise=0.3, seed=5)
    replay = LabelOracleEmbedder(label_noise=0.3, seed=5)
    other_seed = LabelOracleEmbedder(label_noise=0.3, seed=6)
    a = first.embed_tiles([_frame(image, stamp_s=12.5)], layout)[0]
    np.testing.assert_array_equal(a, replay.embed_tiles([_frame(image, stamp_s=12.5)], layout)[0])
    assert not np.array_equal(a, first.embed_tiles([_frame(image, stamp_s=12.6)], layout)[0])
    assert not np.array_equal(a, other_seed.embed_tiles([_frame(image, stamp_s=12.5)], layout)[0])


def test_full_noise_with_one_class_leaves_the_class() -> None:
    layout = TileLayout.from_config(TilingConfig(), 64, 32)
    image = np.zeros((32, 64), np.int32)
    tiles = LabelOracleEmbedder(label_noise=1.0).embed_tiles(
        [_frame(image, names=("chair",))], layout)[0]
    np.testing.assert_allclose(tiles, np.repeat(class_embeddings(["chair"]), len(tiles), 0),
                               atol=1e-6)


def test_a_seat_is_nearest_to_chair(embedder: LabelOracleEmbedder) -> None:
    names = class_embeddings(CLASSES)
    sims = names @ embedder.embed_text(["a seat"])[0]
    chair = sims[CLASSES.index("chair")]
    for other in ("plant", "table", "floor", "wall", "lamp"):
        assert chair > sims[CLASSES.index(other)] + 0.05, (other, sims)


def test_embed_text_shapes_units_and_cache(embedder: LabelOracleEmbedder,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(oracle, "TEXT_CACHE_SIZE", 2)
    texts = ["a seat", "a houseplant", "a seat", "a couch"]
    out = embedder.embed_text(texts)
    assert out.shape == (4, 384) and out.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(out[0], out[2])
    assert not np.allclose(out[0], out[1])
    assert len(embedder._queries) == 2  # bounded LRU
    np.testing.assert_allclose(embedder.embed_text(["a houseplant"])[0], out[1], atol=1e-6)
    assert embedder.embed_text([]).shape == (0, 384)


def test_class_names_are_phrased_by_the_template() -> None:
    assert oracle.class_phrase("potted_plant") == "a potted plant"
    plain = class_embeddings(["chair"], text_template="{}")
    templated = class_embeddings(["chair"])
    assert not np.allclose(plain, templated)
    np.testing.assert_allclose(templated, class_embeddings(["chair"]), atol=0)


def test_frame_without_class_image_is_refused(embedder: LabelOracleEmbedder) -> None:
    layout = TileLayout.from_config(TilingConfig(), 32, 16)
    camera = FrameForEncoding(rgb=np.zeros((16, 32, 3), np.uint8))
    with pytest.raises(EmbedderError, match="class image"):
        embedder.embed_tiles([camera], layout)


@pytest.mark.parametrize("image, names", [
    (np.zeros((16, 30), np.int32), CLASSES),  # wrong size
    (np.full((16, 32), len(CLASSES), np.int32), CLASSES),  # id past the names
    (np.full((16, 32), -1, np.int32), CLASSES),  # negative id
    (np.zeros((16, 32), np.int32), ()),  # no names
])
def test_bad_class_images_are_refused(embedder: LabelOracleEmbedder, image: NDArray[np.int32],
                                      names: tuple[str, ...]) -> None:
    layout = TileLayout.from_config(TilingConfig(), 32, 16)
    with pytest.raises(EmbedderError):
        embedder.embed_tiles([_frame(image, names=names)], layout)


@pytest.mark.parametrize("options", [
    {"label_noise": -0.1}, {"label_noise": 1.5}, {"seed": -1}, {"text_template": "a chair"},
])
def test_bad_options_are_refused(options: dict[str, object]) -> None:
    with pytest.raises(EmbedderError):
        LabelOracleEmbedder(**options)  # type: ignore[arg-type]
