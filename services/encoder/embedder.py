"""One interface for everything that turns image tiles and text into unit embeddings.

Backends register under a name (`open_clip`, `oracle`, ...) and are built from the registry, so the
encoder service, the evaluation harness and the benchmarks never import a backend directly. Each
backend lives in a module of its own and imports its heavy dependencies lazily.
"""

from __future__ import annotations

import abc
import importlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from crossmaps.shared.tiles import TileLayout


class EmbedderError(RuntimeError):
    """A backend that cannot be built or run (missing weights, missing package, bad input)."""


@dataclass(frozen=True)
class FrameForEncoding:
    """What an embedder may look at for one frame.

    `rgb` is H x W x 3 uint8 (RGB order). `class_image` (H x W int32 class ids, with `class_names`)
    exists only for simulated frames and is read only by the label-oracle evaluation encoder.
    """

    rgb: NDArray[np.uint8]
    class_image: NDArray[np.int32] | None = None
    class_names: tuple[str, ...] = ()
    stamp_s: float = 0.0
    """Sensor time; the oracle seeds its label noise from it so runs are reproducible."""


class Embedder(abc.ABC):
    """Image tiles -> unit embeddings, text -> unit embeddings, in one shared space."""

    @property
    @abc.abstractmethod
    def dim(self) -> int:
        """Embedding width (768 for ViT-L/14, 512 for ViT-B/32, 384 for MiniLM)."""

    @property
    @abc.abstractmethod
    def model_id(self) -> str:
        """What produced the embeddings; maps built with different models must not mix."""

    @abc.abstractmethod
    def embed_tiles(self, frames: list[FrameForEncoding],
                    layout: TileLayout) -> list[NDArray[np.float32]]:
        """For each frame, (layout.tile_count, dim) unit embeddings in layout order."""

    @abc.abstractmethod
    def embed_text(self, texts: list[str]) -> NDArray[np.float32]:
        """(len(texts), dim) unit embeddings of natural-language queries."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release devices and caches."""

    def __enter__(self) -> Embedder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_REGISTRY: dict[str, Callable[..., Embedder]] = {}


def register_embedder(name: str) -> Callable[[Callable[..., Embedder]], Callable[..., Embedder]]:
    def decorate(factory: Callable[..., Embedder]) -> Callable[..., Embedder]:
        _REGISTRY[name] = factory
        return factory

    return decorate


def make_embedder(name: str, **options: object) -> Embedder:
    """Build a registered backend by name (importing its module on first use)."""
    _import_backends()
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise EmbedderError(f"unknown embedder {name!r}; known: {sorted(_REGISTRY)}") from None
    return factory(**options)


def available_embedders() -> list[str]:
    _import_backends()
    return sorted(_REGISTRY)


_BACKEND_MODULES = ("crossmaps.services.encoder.clip", "crossmaps.services.encoder.oracle")


def _import_backends() -> None:
    # Each backend module registers itself on import; the imports are cheap (heavy packages are
    # imported inside the backends' constructors).
    for module in _BACKEND_MODULES:
        importlib.import_module(module)
