"""The open_clip backend: CLIP tile and text embeddings, on CUDA, MPS or the CPU.

Weights come from one of three places, and never from the network behind the caller's back:

- a pretrained tag (`pretrained="openai"`): read from open_clip's download cache; downloaded into
  it (logged) only when `allow_download` is true and the cache does not hold it yet;
- a local checkpoint (`pretrained="/path/ckpt.pt"`, or `checkpoint_path=` together with the tag
  the weights were trained as, so that the tag's QuickGELU and normalisation settings apply);
- nowhere (`pretrained=None`, or one of the words `RANDOM_WEIGHTS_WORDS` as a command line
  gives them: "none", "random", "null" or nothing): random weights from a fixed seed, for tests,
  benchmarks and checking the plumbing without a download. `parse_pretrained` is the one
  reading of the option, for the service, the benches and the tools alike.

On CUDA the model runs with bf16 weights (fp16 where bf16 is unsupported), open_clip's LayerNorms
staying in fp32; elsewhere in fp32. Embeddings are renormalised in fp32 either way.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from crossmaps.services.encoder.embedder import (
    Embedder,
    EmbedderError,
    FrameForEncoding,
    register_embedder,
)
from crossmaps.services.encoder.text import DEFAULT_TEMPLATES, TextConfig, TextEmbedder
from crossmaps.shared.tiles import TileLayout

if TYPE_CHECKING:  # torch and the tiler load with the first embedder, not with the registry
    import torch

    from crossmaps.services.encoder.tiling import FrameTiler, ModelInput

logger = logging.getLogger(__name__)

_PRECISIONS = ("fp32", "bf16", "fp16")
_TILERS_KEPT = 8
_TEXT_BATCH_PROMPTS = 256
RANDOM_WEIGHTS_WORDS = ("", "none", "null", "random")
"""What `pretrained` may say for random weights (any case, surrounding blanks ignored)."""


def parse_pretrained(value: str | None) -> str | None:
    """The `pretrained` option as the backend reads it: None (random weights) for None or one
    of `RANDOM_WEIGHTS_WORDS`, else the tag or checkpoint path unchanged."""
    if value is None or value.strip().lower() in RANDOM_WEIGHTS_WORDS:
        return None
    return value


@dataclass(frozen=True)
class OpenClipConfig:
    """Which CLIP, which weights, where it runs and how tiles and queries are fed to it."""

    model: str = "ViT-L-14"
    """A built-in open_clip architecture name (`open_clip.list_models()`)."""
    pretrained: str | None = "openai"
    """A pretrained tag of that model, a checkpoint file, or None for random weights (the words
    of `RANDOM_WEIGHTS_WORDS` read as None: `parse_pretrained`)."""
    checkpoint_path: str | None = None
    """A local checkpoint (state dict) to load; `pretrained` may then name the tag it holds."""
    cache_dir: str | None = None
    """open_clip's download cache; None = its default (~/.cache/huggingface/hub, ~/.cache/clip)."""
    allow_download: bool = True
    """Whether a tag missing from the cache may be downloaded (needs network)."""
    device: str | None = None
    """"cuda", "cuda:1", "mps", "cpu"; None picks cuda > mps > cpu."""
    precision: str | None = None
    """"fp32", "bf16" or "fp16"; None = bf16 on CUDA (fp16 without bf16 support), else fp32."""
    tile_fit: str = "squash"
    """How non-square tiles meet the square model input: tiling.TileFit, default its
    DEFAULT_TILE_FIT (the module docstring there says why)."""
    max_batch_tiles: int = 320
    """Most tiles per forward pass (bounds activation memory)."""
    prompt_templates: tuple[str, ...] = DEFAULT_TEMPLATES
    text_cache_entries: int = 1024
    seed: int = 0
    """Seed of the random weights when `pretrained` and `checkpoint_path` are both None."""

    def __post_init__(self) -> None:
        if self.pretrained is not None and not isinstance(self.pretrained, str):
            raise EmbedderError(f"pretrained must be a tag, a checkpoint path or none, got "
                                f"{self.pretrained!r}")
        object.__setattr__(self, "pretrained", parse_pretrained(self.pretrained))
        if self.precision is not None and self.precision not in _PRECISIONS:
            raise EmbedderError(f"precision must be one of {_PRECISIONS}, got {self.precision!r}")
        if self.max_batch_tiles < 1:
            raise EmbedderError(f"max_batch_tiles must be >= 1, got {self.max_batch_tiles}")
        from crossmaps.services.encoder.tiling import TileFit

        try:
            TileFit(self.tile_fit)
            TextConfig(tuple(self.prompt_templates), self.text_cache_entries)
        except ValueError as exc:
            raise EmbedderError(str(exc)) from exc


@dataclass(frozen=True)
class _Weights:
    path: str | None
    """Checkpoint file to load, None for random weights."""
    tag_cfg: dict[str, Any]
    """open_clip's pretrained config of the tag, {} when there is no tag."""
    label: str
    """The weights' part of model_id."""


@register_embedder("open_clip")
class OpenClipEmbedder(Embedder):
    """CLIP image-tile and text embeddings from any open_clip model.

    Build with a config, keyword options, or both (`OpenClipEmbedder(model="ViT-B-32")`); the
    registry builds it from keyword options.
    """

    def __init__(self, config: OpenClipConfig | None = None, **options: Any) -> None:
        import torch

        from crossmaps.services.encoder.tiling import TileFit

        if options:
            known = {f.name for f in dataclasses.fields(OpenClipConfig)}
            if set(options) - known:
                raise EmbedderError(f"unknown open_clip options {sorted(set(options) - known)}; "
                                    f"known: {sorted(known)}")
            if "prompt_templates" in options:
                options["prompt_templates"] = tuple(options["prompt_templates"])
            config = dataclasses.replace(config or OpenClipConfig(), **options)
        self.config = config = config or OpenClipConfig()
        open_clip = _import_open_clip()
        if open_clip.get_model_config(config.model) is None:
            raise EmbedderError(f"unknown open_clip model {config.model!r}; see "
                                "open_clip.list_models() (hf-hub: and local-dir: names are not "
                                "supported: pass the architecture name and checkpoint_path)")
        self.device = choose_device(config.device)
        self.precision = config.precision or _default_precision(self.device)
        weights = _resolve_weights(open_clip, config)
        self._model: torch.nn.Module | None = _build_model(open_clip, config, weights,
                                                           self.device, self.precision)
        self._input_dtype = open_clip.get_input_dtype(self.precision) or torch.float32
        self._tokenizer = open_clip.get_tokenizer(config.model)
        self.model_input = _model_input(open_clip.get_model_preprocess_cfg(self._model))
        self.tile_fit = TileFit(config.tile_fit)
        visual = self._model.visual
        self._dim = int(getattr(visual, "output_dim", 0)
                        or open_clip.get_model_config(config.model)["embed_dim"])
        self._model_id = f"open_clip:{config.model}:{weights.label}"
        self._text = TextEmbedder(self._encode_prompts,
                                  TextConfig(tuple(config.prompt_templates),
                                             config.text_cache_entries))
        self._tilers: OrderedDict[TileLayout, FrameTiler] = OrderedDict()
        self._tilers_lock = threading.Lock()
        logger.info("open_clip %s ready on %s (%s), dim %d, input %d px, tiles %s",
                    self._model_id, self.device, self.precision, self._dim,
                    self.model_input.size_px, self.tile_fit)

    @property
    def dim(self) -> int:
        return self._dim

    @property
    def model_id(self) -> str:
        return self._model_id

    @property
    def torch_model(self) -> torch.nn.Module:
        """The open_clip module itself (benchmarks and checks time its towers directly)."""
        return self._live_model()

    @property
    def input_dtype(self) -> torch.dtype:
        """The torch dtype the vision tower takes its pixels in."""
        return self._input_dtype

    @property
    def text(self) -> TextEmbedder:
        """The query embedder, with its cache statistics."""
        return self._text

    def tiler(self, layout: TileLayout) -> FrameTiler:
        """The (cached) tiler that prepares frames of this layout for this model."""
        from crossmaps.services.encoder.tiling import FrameTiler

        with self._tilers_lock:
            tiler = self._tilers.get(layout)
            if tiler is None:
                tiler = FrameTiler(layout, self.model_input, self.tile_fit, self.device)
                self._tilers[layout] = tiler
                while len(self._tilers) > _TILERS_KEPT:
                    self._tilers.popitem(last=False)
            self._tilers.move_to_end(layout)
            return tiler

    def embed_tiles(self, frames: list[FrameForEncoding],
                    layout: TileLayout) -> list[NDArray[np.float32]]:
        if not frames:
            return []
        tiler = self.tiler(layout)
        t = layout.tile_count
        frames_per_pass = max(1, self.config.max_batch_tiles // t)
        out: list[NDArray[np.float32]] = []
        for start in range(0, len(frames), frames_per_pass):
            chunk = [f.rgb for f in frames[start:start + frames_per_pass]]
            try:
                pixels = tiler(chunk)
            except ValueError as exc:
                raise EmbedderError(f"cannot tile frames: {exc}") from exc
            vectors = np.concatenate([
                self._encode_images(pixels[i:i + self.config.max_batch_tiles])
                for i in range(0, pixels.shape[0], self.config.max_batch_tiles)])
            out.extend(vectors.reshape(len(chunk), t, self._dim))
        return out

    def embed_text(self, texts: list[str]) -> NDArray[np.float32]:
        try:
            return self._text.embed(list(texts))
        except ValueError as exc:
            raise EmbedderError(str(exc)) from exc

    def _encode_images(self, pixels: torch.Tensor) -> NDArray[np.float32]:
        import torch
        from torch.nn import functional

        with torch.inference_mode():
            features = self._live_model().encode_image(pixels.to(self._input_dtype))
            features = functional.normalize(features.float(), dim=-1)
        return features.cpu().numpy()

    def _encode_prompts(self, prompts: list[str]) -> NDArray[np.float32]:
        import torch
        from torch.nn import functional

        parts = []
        with torch.inference_mode():
            for i in range(0, len(prompts), _TEXT_BATCH_PROMPTS):
                tokens = self._tokenizer(prompts[i:i + _TEXT_BATCH_PROMPTS]).to(self.device)
                features = self._live_model().encode_text(tokens)
                parts.append(functional.normalize(features.float(), dim=-1).cpu().numpy())
        return np.concatenate(parts)

    def close(self) -> None:
        """Drop the model, tilers and text cache; later calls raise EmbedderError."""
        import torch

        with self._tilers_lock:
            self._tilers.clear()
        self._text.clear()
        self._model = None
        if self.device.type == "cuda":
            torch.cuda.empty_cache()

    def _live_model(self) -> torch.nn.Module:
        if self._model is None:
            raise EmbedderError(f"{self._model_id} is closed")
        return self._model


def choose_device(requested: str | None) -> torch.device:
    """The torch.device to run on: the one requested (checked), else cuda > mps > cpu."""
    import torch

    if requested:
        device = torch.device(requested)
        if device.type == "cuda" and not torch.cuda.is_available():
            raise EmbedderError(f"device {requested!r} requested but CUDA is not available")
        if device.type == "mps" and not torch.backends.mps.is_available():
            raise EmbedderError(f"device {requested!r} requested but MPS is not available")
        return device
    if torch.cuda.is_available():
        return torch.device("cuda")
    if torch.backends.mps.is_available():
        return torch.device("mps")
    return torch.device("cpu")


def _default_precision(device: torch.device) -> str:
    import torch

    if device.type != "cuda":
        return "fp32"
    return "bf16" if torch.cuda.is_bf16_supported() else "fp16"


def _import_open_clip() -> Any:
    try:
        import open_clip
    except ImportError as exc:
        raise EmbedderError("the open_clip backend needs the server extra: "
                            "pip install 'crossmaps[server]'") from exc
    return open_clip


def _resolve_weights(open_clip: Any, config: OpenClipConfig) -> _Weights:
    """Decide which file to load, touching the network only for an allowed download."""
    pretrained, checkpoint = config.pretrained, config.checkpoint_path
    tag_cfg = open_clip.get_pretrained_cfg(config.model, pretrained) if pretrained else {}
    if pretrained and not tag_cfg:
        if checkpoint is not None and Path(checkpoint) != Path(pretrained):
            raise EmbedderError(f"pretrained={pretrained!r} is not a tag of {config.model} "
                                f"(tags: {open_clip.list_pretrained_tags_by_model(config.model)})"
                                f" and checkpoint_path={checkpoint!r} is given too")
        if not Path(pretrained).is_file() and not _looks_like_path(pretrained):
            raise EmbedderError(
                f"pretrained={pretrained!r} is neither a tag of {config.model} (tags: "
                f"{open_clip.list_pretrained_tags_by_model(config.model)}) nor a checkpoint file")
        checkpoint = pretrained
        pretrained = None
    if checkpoint is not None:
        path = Path(checkpoint).expanduser()
        if not path.is_file():
            raise EmbedderError(f"checkpoint {str(path)!r} not found: give the path of a "
                                f"state-dict file (.pt, .bin or .safetensors) for {config.model}")
        label = pretrained or f"file:{path.name}@{_fingerprint(path)}"
        return _Weights(str(path), tag_cfg, label)
    if pretrained is None:
        return _Weights(None, {}, f"random:{config.seed}")
    cached = _cached_checkpoint(tag_cfg, config.cache_dir)
    if cached is not None:
        return _Weights(cached, tag_cfg, pretrained)
    where = _cache_location(tag_cfg, config.cache_dir)
    advice = (f"Provide the weights of {config.model}/{pretrained} one of two ways: pass "
              f"checkpoint_path='/path/to/open_clip_pytorch_model.bin' (with pretrained="
              f"{pretrained!r} so its settings apply), or run once on a machine with network "
              f"access so open_clip downloads them into its cache ({where}) and copy that "
              "cache here; set cache_dir to use another cache directory.")
    if not config.allow_download:
        raise EmbedderError(f"weights {config.model}/{pretrained} are not in the cache and "
                            f"allow_download is off. {advice}")
    logger.info("downloading %s/%s into %s", config.model, pretrained, where)
    try:
        path_str = open_clip.download_pretrained(tag_cfg, cache_dir=config.cache_dir)
    except Exception as exc:  # network, auth and hub errors all mean the same here
        raise EmbedderError(f"could not download weights {config.model}/{pretrained}: {exc}. "
                            f"{advice}") from exc
    if not path_str:
        raise EmbedderError(f"open_clip has no download source for {config.model}/{pretrained}")
    return _Weights(str(path_str), tag_cfg, pretrained)


def _looks_like_path(text: str) -> bool:
    return os.sep in text or text.endswith((".pt", ".pth", ".bin", ".safetensors", ".ckpt"))


def _hf_candidates(tag_cfg: dict[str, Any]) -> tuple[str, list[str]]:
    from open_clip.constants import HF_SAFE_WEIGHTS_NAME, HF_WEIGHTS_NAME

    repo_id, filename = os.path.split(tag_cfg["hf_hub"])
    filename = filename or HF_WEIGHTS_NAME
    names = [filename]
    if filename == HF_WEIGHTS_NAME:
        names.insert(0, HF_SAFE_WEIGHTS_NAME)
    elif filename.endswith((".bin", ".pth")):
        names.insert(0, filename[:-4] + ".safetensors")
    return repo_id, names


def _cached_checkpoint(tag_cfg: dict[str, Any], cache_dir: str | None) -> str | None:
    """The tag's file if open_clip's cache already holds it (no network)."""
    if tag_cfg.get("file"):
        return str(tag_cfg["file"]) if Path(tag_cfg["file"]).is_file() else None
    if tag_cfg.get("hf_hub"):
        from huggingface_hub import try_to_load_from_cache

        repo_id, names = _hf_candidates(tag_cfg)
        for name in names:
            found = try_to_load_from_cache(repo_id, name, cache_dir=cache_dir)
            if isinstance(found, str) and Path(found).is_file():
                return found
        return None
    if tag_cfg.get("url"):
        path = Path(cache_dir or "~/.cache/clip").expanduser() / os.path.basename(tag_cfg["url"])
        return str(path) if path.is_file() else None
    return None


def _cache_location(tag_cfg: dict[str, Any], cache_dir: str | None) -> str:
    if tag_cfg.get("hf_hub"):
        from huggingface_hub import constants

        repo_id, names = _hf_candidates(tag_cfg)
        root = cache_dir or constants.HF_HUB_CACHE
        return f"{root}, Hugging Face repo {repo_id}, file {names[-1]}"
    if tag_cfg.get("url"):
        return str(Path(cache_dir or "~/.cache/clip").expanduser()
                   / os.path.basename(tag_cfg["url"]))
    return cache_dir or "open_clip's default cache"


def _fingerprint(path: Path) -> str:
    """A cheap content fingerprint (size, first and last MiB) so model ids tell files apart."""
    digest = hashlib.sha256()
    size = path.stat().st_size
    digest.update(str(size).encode())
    with path.open("rb") as handle:
        digest.update(handle.read(1 << 20))
        if size > 2 << 20:
            handle.seek(-(1 << 20), os.SEEK_END)
            digest.update(handle.read(1 << 20))
    return digest.hexdigest()[:10]


def _build_model(open_clip: Any, config: OpenClipConfig, weights: _Weights,
                 device: torch.device, precision: str) -> torch.nn.Module:
    import torch

    preprocess = {key: weights.tag_cfg[key] for key in ("mean", "std", "interpolation",
                                                          "resize_mode")
                  if key in weights.tag_cfg}
    kwargs: dict[str, Any] = {
        "precision": precision,
        "device": device,
        "force_quick_gelu": bool(weights.tag_cfg.get("quick_gelu", False)),
        "force_preprocess_cfg": preprocess,
        "cache_dir": config.cache_dir,
        # CLIP weights come whole from one checkpoint or not at all: no per-tower downloads.
        "pretrained_image": False,
        "pretrained_text": False,
    }
    try:
        if weights.path is None:
            logger.warning("open_clip %s with RANDOM weights (seed %d): embeddings carry no "
                           "meaning", config.model, config.seed)
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(config.seed)
                model = open_clip.create_model(config.model, pretrained=None, **kwargs)
        else:
            model = open_clip.create_model(config.model, pretrained=weights.path, **kwargs)
    except (RuntimeError, ValueError, OSError, KeyError) as exc:
        raise EmbedderError(f"cannot build open_clip {config.model} from "
                            f"{weights.path or 'random weights'}: {exc}") from exc
    return model.eval()


def _model_input(preprocess: dict[str, Any]) -> ModelInput:
    from crossmaps.services.encoder.tiling import ModelInput

    size = preprocess.get("size", 224)
    if isinstance(size, (tuple, list)):
        if len(set(size)) != 1:
            raise EmbedderError(f"non-square model input {tuple(size)} is not supported")
        size = size[0]
    interpolation = preprocess.get("interpolation", "bicubic")
    if interpolation not in ("bilinear", "bicubic"):
        interpolation = "bicubic"
    return ModelInput(size_px=int(size), mean=tuple(preprocess["mean"]),
                      std=tuple(preprocess["std"]), interpolation=interpolation)
