"""The open_clip backend with a small random-weight model loaded from a checkpoint we write.

Nothing here touches the network: the weights are ViT-S-32 with a seeded random init, saved to
tmp_path and loaded through the local-checkpoint route; the missing-weights error is provoked
with an empty cache directory and downloads off.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from crossmaps.services.encoder.clip import OpenClipConfig, OpenClipEmbedder
from crossmaps.services.encoder.embedder import EmbedderError, FrameForEncoding
from crossmaps.services.encoder.text import TextConfig, TextConfigError, TextEmbedder
from crossmaps.shared.config import TileScale, TilingConfig
from crossmaps.shared.tiles import TileLayout

MODEL = "ViT-S-32"
DIM = 384
LAYOUT = TileLayout(64, 48, (TileScale("coarse", 2, 1, 0.6), TileScale("fine", 4, 2, 1.0)))


def frames(count: int, seed: int = 0) -> list[FrameForEncoding]:
    rng = np.random.default_rng(seed)
    return [FrameForEncoding(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), stamp_s=i)
            for i in range(count)]


@pytest.fixture(scope="module")
def random_model() -> OpenClipEmbedder:
    return OpenClipEmbedder(model=MODEL, pretrained=None, seed=0)


@pytest.fixture(scope="module")
def checkpoint(random_model: OpenClipEmbedder, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("weights") / "vit-s-32-random.pt"
    torch.save(random_model.torch_model.state_dict(), path)
    return path


@pytest.fixture(scope="module")
def embedder(checkpoint: Path) -> OpenClipEmbedder:
    return OpenClipEmbedder(OpenClipConfig(model=MODEL, pretrained=None,
                                           checkpoint_path=str(checkpoint), device="cpu"))


def test_identity_and_shapes(embedder: OpenClipEmbedder) -> None:
    assert embedder.dim == DIM
    assert embedder.model_id.startswith(f"open_clip:{MODEL}:file:vit-s-32-random.pt@")
    assert embedder.device.type == "cpu" and embedder.precision == "fp32"
    assert embedder.model_input.size_px == 224
    out = embedder.embed_tiles(frames(2), LAYOUT)
    assert len(out) == 2
    for tiles in out:
        assert tiles.shape == (LAYOUT.tile_count, DIM) and tiles.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(tiles, axis=1), 1.0, atol=1e-5)
    assert embedder.embed_tiles([], LAYOUT) == []


def test_checkpoint_reproduces_the_model_it_came_from(random_model: OpenClipEmbedder,
                                                      embedder: OpenClipEmbedder) -> None:
    batch = frames(1)
    np.testing.assert_array_equal(embedder.embed_tiles(batch, LAYOUT)[0],
                                  random_model.embed_tiles(batch, LAYOUT)[0])


def test_deterministic_and_tiles_differ(embedder: OpenClipEmbedder) -> None:
    batch = frames(1)
    first = embedder.embed_tiles(batch, LAYOUT)[0]
    again = embedder.embed_tiles(batch, LAYOUT)[0]
    np.testing.assert_array_equal(first, again)
    cos = first @ first.T
    assert np.max(cos[~np.eye(len(cos), dtype=bool)]) < 0.9999, "tiles see different pixels"


def test_batch_size_does_not_change_embeddings(embedder: OpenClipEmbedder,
                                               checkpoint: Path) -> None:
    batch = frames(3, seed=1)
    together = embedder.embed_tiles(batch, LAYOUT)
    alone = embedder.embed_tiles(batch[1:2], LAYOUT)[0]
    np.testing.assert_allclose(together[1], alone, atol=2e-5)
    # 4 tiles per forward pass: each 10-tile frame is split over three passes
    small_passes = OpenClipEmbedder(model=MODEL, pretrained=str(checkpoint), max_batch_tiles=4)
    assert small_passes.model_id == embedder.model_id, "same file, same id, by either route"
    for got, want in zip(small_passes.embed_tiles(batch, LAYOUT), together, strict=True):
        np.testing.assert_allclose(got, want, atol=2e-5)
    assert not np.allclose(together[0], together[1], atol=1e-3)


def test_text_embeddings_and_cache(embedder: OpenClipEmbedder) -> None:
    before = embedder.text.stats()
    vectors = embedder.embed_text(["a red chair", "a potted plant"])
    assert vectors.shape == (2, DIM) and vectors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0, atol=1e-5)
    assert float(vectors[0] @ vectors[1]) < 0.9999
    again = embedder.embed_text(["a potted plant", "a red chair", "a red chair"])
    np.testing.assert_allclose(again[0], vectors[1], atol=1e-6)
    np.testing.assert_allclose(again[2], vectors[0], atol=1e-6)
    stats = embedder.text.stats()
    assert stats.misses - before.misses == 2 and stats.hits - before.hits == 2
    # a cached query embeds as it would alone
    embedder.text.clear()
    np.testing.assert_allclose(embedder.embed_text(["a red chair"])[0], vectors[0], atol=2e-5)


def test_seeded_random_weights_are_reproducible(random_model: OpenClipEmbedder) -> None:
    torch.manual_seed(1234)  # the global RNG must not matter
    same = OpenClipEmbedder(model=MODEL, pretrained=None, seed=0)
    other = OpenClipEmbedder(model=MODEL, pretrained=None, seed=1)
    assert same.model_id == random_model.model_id == f"open_clip:{MODEL}:random:0"
    query = ["a door"]
    np.testing.assert_array_equal(same.embed_text(query), random_model.embed_text(query))
    assert float(other.embed_text(query)[0] @ random_model.embed_text(query)[0]) < 0.999


@pytest.mark.parametrize("word", ["none", "None", " random ", "null", ""])
def test_random_weight_words_read_as_none(word: str) -> None:
    from crossmaps.services.encoder.clip import parse_pretrained

    assert parse_pretrained(word) is None and parse_pretrained(None) is None
    assert parse_pretrained("openai") == "openai"
    assert parse_pretrained("/w/none.pt") == "/w/none.pt"
    assert OpenClipConfig(model=MODEL, pretrained=word).pretrained is None


def test_the_service_and_the_bench_read_pretrained_alike(random_model: OpenClipEmbedder) -> None:
    # The encoder service builds its backend from its parsed --embedder-option words; the
    # bench from its --pretrained: both are random weights of seed 0, the same model.
    from crossmaps.bench.encoder import bench_encoder
    from crossmaps.cli import _parse_option
    from crossmaps.services.encoder.embedder import make_embedder

    options = dict(map(_parse_option, [f"model={MODEL}", "pretrained=none"]))
    with make_embedder("open_clip", **options) as service:
        assert service.model_id == random_model.model_id
        np.testing.assert_array_equal(service.embed_text(["a door"]),
                                      random_model.embed_text(["a door"]))
    tiling = TilingConfig(coarse=LAYOUT.scales[0], fine=LAYOUT.scales[1])
    bench = bench_encoder(model=MODEL, pretrained="none", batch=4, frames=1, width=64, height=32,
                          tiling=tiling)
    assert bench["model_id"] == random_model.model_id


def test_registry_builds_the_backend(checkpoint: Path) -> None:
    from crossmaps.services.encoder.embedder import available_embedders, make_embedder

    assert "open_clip" in available_embedders()
    with make_embedder("open_clip", model=MODEL, pretrained=str(checkpoint),
                       prompt_templates=["{}"]) as built:
        assert isinstance(built, OpenClipEmbedder) and built.dim == DIM


def test_missing_tag_weights_say_how_to_provide_them(tmp_path: Path) -> None:
    with pytest.raises(EmbedderError) as info:
        OpenClipEmbedder(model="ViT-B-32", pretrained="openai", cache_dir=str(tmp_path),
                         allow_download=False)
    message = str(info.value)
    assert str(tmp_path) in message and "checkpoint_path" in message and "network" in message


@pytest.mark.parametrize("options", [
    {"model": "ViT-Nope-99", "pretrained": None},
    {"model": MODEL, "pretrained": "no-such-tag"},
    {"model": MODEL, "pretrained": None, "checkpoint_path": "/nonexistent/weights.pt"},
    {"model": MODEL, "pretrained": "/nonexistent/weights.pt"},
    {"model": MODEL, "pretrained": None, "precision": "fp8"},
    {"model": MODEL, "pretrained": None, "tile_fit": "stretch"},
    {"model": MODEL, "pretrained": None, "prompt_templates": ("no placeholder",)},
    {"model": MODEL, "pretrained": None, "colour": "blue"},
    {"model": MODEL, "pretrained": 3},
    {"model": MODEL, "pretrained": None, "device": "cuda:7"}
    if not torch.cuda.is_available() else {"model": MODEL, "pretrained": None, "device": "tpu"},
])
def test_bad_options_are_embedder_errors(options: dict) -> None:
    with pytest.raises(EmbedderError):
        OpenClipEmbedder(**options)


def test_closed_embedder_refuses_work(checkpoint: Path) -> None:
    closing = OpenClipEmbedder(model=MODEL, pretrained=str(checkpoint))
    closing.embed_text(["a lamp"])
    closing.close()
    with pytest.raises(EmbedderError, match="closed"):
        closing.embed_tiles(frames(1), LAYOUT)
    with pytest.raises(EmbedderError, match="closed"):
        closing.embed_text(["a lamp"])


def test_registry_import_needs_no_torch() -> None:
    code = ("import sys; import crossmaps.services.encoder.clip; "
            "assert 'torch' not in sys.modules and 'open_clip' not in sys.modules; "
            "from crossmaps.services.encoder.clip import OpenClipConfig; "
            "from crossmaps.services.encoder.tiling import DEFAULT_TILE_FIT; "
            "assert OpenClipConfig().tile_fit == DEFAULT_TILE_FIT.value")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_checkpoint_of_another_model_is_an_embedder_error(tmp_path: Path) -> None:
    path = tmp_path / "wrong.pt"
    torch.save({"visual.proj": torch.zeros(3, 3)}, path)
    with pytest.raises(EmbedderError, match="cannot build"):
        OpenClipEmbedder(model=MODEL, pretrained=None, checkpoint_path=str(path))


def test_wrong_frame_size_is_an_embedder_error(embedder: OpenClipEmbedder) -> None:
    wrong = FrameForEncoding(np.zeros((40, 64, 3), np.uint8))
    with pytest.raises(EmbedderError, match="tile"):
        embedder.embed_tiles([wrong], LAYOUT)


class CountingPrompts:
    """A fake text tower: each prompt embeds as a fixed random direction; counts the prompts."""

    def __init__(self, dim: int = 8) -> None:
        self.prompts: list[str] = []
        self.dim = dim

    def __call__(self, prompts: list[str]) -> np.ndarray:
        self.prompts.extend(prompts)
        return np.stack([self.vector(p) for p in prompts])

    def vector(self, prompt: str) -> np.ndarray:
        rng = np.random.default_rng(sum(map(ord, prompt)) * 7919 + len(prompt))
        v = rng.normal(size=self.dim).astype(np.float32)
        return v / np.linalg.norm(v)


def test_template_ensemble_averages_then_renormalises() -> None:
    tower = CountingPrompts()
    templates = ("a photo of a {}", "a {} in a room", "{}")
    text = TextEmbedder(tower, TextConfig(templates=templates))
    got = text.embed(["sofa"])[0]
    mean = np.mean([tower.vector(t.format("sofa")) for t in templates], axis=0)
    np.testing.assert_allclose(got, mean / np.linalg.norm(mean), atol=1e-6)
    assert tower.prompts == [t.format("sofa") for t in templates]


def test_lru_cache_evicts_the_least_recently_used() -> None:
    tower = CountingPrompts()
    text = TextEmbedder(tower, TextConfig(templates=("{}",), cache_entries=2))
    text.embed(["a", "b"])
    text.embed(["a"])  # a is now the most recent
    text.embed(["c"])  # evicts b
    tower.prompts.clear()
    text.embed(["a", "c", "b"])
    assert tower.prompts == ["b"]
    stats = text.stats()
    assert (stats.hits, stats.misses, stats.entries, stats.capacity) == (3, 4, 2, 2)


def test_cache_can_be_disabled_and_templates_are_checked() -> None:
    tower = CountingPrompts()
    text = TextEmbedder(tower, TextConfig(cache_entries=0))
    text.embed(["x"])
    text.embed(["x"])
    assert tower.prompts == ["a photo of a x"] * 2
    with pytest.raises(TextConfigError):
        TextConfig(templates=())
    with pytest.raises(TextConfigError):
        TextConfig(templates=("{} and {}",))
    with pytest.raises(TextConfigError):
        text.embed([])


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_gpu_matches_cpu(checkpoint: Path, embedder: OpenClipEmbedder) -> None:
    gpu = OpenClipEmbedder(model=MODEL, pretrained=str(checkpoint))
    assert gpu.device.type == "cuda" and gpu.precision in ("bf16", "fp16")
    batch = frames(3)
    for got, want in zip(gpu.embed_tiles(batch, LAYOUT), embedder.embed_tiles(batch, LAYOUT),
                         strict=True):
        np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-5)
        assert np.min(np.sum(got * want, axis=1)) > 0.98
    query = ["a fire extinguisher"]
    assert float(gpu.embed_text(query)[0] @ embedder.embed_text(query)[0]) > 0.98
    gpu.close()


def test_bench_reports_its_figures() -> None:
    from crossmaps.bench.encoder import bench_encoder

    tiling = TilingConfig(coarse=LAYOUT.scales[0], fine=LAYOUT.scales[1])
    result = bench_encoder(MODEL, "none", batch=16, frames=2, device="cpu", width=64,
                           height=48, tiling=tiling)
    assert result["model_id"] == f"open_clip:{MODEL}:random:0"
    assert result["device"] == "cpu" and result["dtype"] == "fp32"
    assert result["tiles_per_frame"] == LAYOUT.tile_count and result["batch"] == 16
    for key in ("preprocess_tiles_per_s", "tiles_per_s", "ms_per_frame"):
        assert result[key] > 0.0
    assert result["ms_per_frame"] == pytest.approx(
        LAYOUT.tile_count / result["tiles_per_s"] * 1000.0)
    assert set(result["tile_fit_coverage"]) == {"squash", "pad", "crop"}
