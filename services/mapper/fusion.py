"""Frame-at-a-time fusion of tile embeddings into a cell layer, and STM -> LTM promotion.

The rules of one frame at sensor time t (the reference implementation in `reference.py` applies the
very same rules point by point):

1. Every valid depth sample p becomes a point in the layer's frame, in cell C(p), with the
   embedding e_p = normalise(w * coarse tile + (1 - w) * fine tile) and the confidence
   c_p = max(floor, exp(-z / d0)) * (w * coarse boost + (1 - w) * fine boost).
2. Each touched cell first decays to t: W <- lambda W (and S, coherence weight too when
   `decay_embedding`), lambda = 2 ** (-(t - last_seen) / half_life).
3. Each point is gated against the cell's embedding as it stood before this frame (an empty cell
   gates nothing): c'_p = g(cos(e_p, e_C)) c_p.
4. S <- S + sum c'_p e_p, W <- W + sum c'_p, coherence weight <- + sum c'_p, count <- + points.
5. If W exceeds the cap, S, W and the coherence weight are scaled down together.
6. The bin of the bearing from the cell centre to the camera is set in the viewpoint mask;
   last_seen <- max(last_seen, t).

The work grows with the frame's distinct (cell, tile pair) groups, not with points x D: all points
of a group share one embedding, so the group's confidences are summed before touching vectors.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray

from crossmaps.services.mapper import rules
from crossmaps.services.mapper.cells import CellLayer
from crossmaps.shared.config import FusionConfig, MappingConfig, PromotionConfig
from crossmaps.shared.geometry import (
    Intrinsics,
    SampledPoints,
    back_project,
    cell_centre,
    cell_of,
    sample_grid,
    sampling_grid,
    transform_points,
)
from crossmaps.shared.tiles import TileLayout

# Fusion uses only CSR x dense products, stable for years; the beta notice would fill the logs.
warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta",
                        category=UserWarning)


class FrameError(ValueError):
    """A frame whose parts do not fit together (shapes, layout, embedding width)."""


@dataclass(frozen=True)
class ProjectedFrame:
    """One frame reduced to what fusion needs: per point a cell, a tile pair and a confidence."""

    stamp_s: float
    cells: NDArray[np.int64]
    """(N, 2) cell of each point in the layer's frame."""
    pair: NDArray[np.int64]
    """(N,) index of each point's (coarse, fine) tile pair into `pair_embeddings`."""
    confidence: NDArray[np.float64]
    """(N,) geometric point confidence."""
    pair_embeddings: NDArray[np.float32]
    """(P, D) unit point embedding of each (coarse, fine) tile pair of the sampling grid."""
    camera_xy_m: NDArray[np.float64]
    """Camera position in the layer's frame (for the viewpoint bins)."""

    def __len__(self) -> int:
        return int(self.pair.shape[0])


@dataclass(frozen=True)
class _PixelGrid:
    """What never changes between frames of one camera: per sample of the strided grid, its
    ray (camera frame, z = 1) and its (coarse, fine) tile pair. At most one pair per fine tile
    when the grids nest."""

    rays: NDArray[np.float64]
    """(G, 3) back-projection of each grid pixel at unit depth."""
    pair: NDArray[np.int64]
    """(G,) index of each grid pixel's tile pair into `coarse` and `fine`."""
    coarse: NDArray[np.int64]
    fine: NDArray[np.int64]
    columns: NDArray[np.int64]
    """(2P,) coarse and fine tile of each pair, interleaved: the mixing matrix's columns."""

    def mix(self, tiles: NDArray[np.float32], coarse_weight: float) -> NDArray[np.float32]:
        """(P, D) w * unit(coarse tile) + (1 - w) * unit(fine tile) for every pair: one sparse
        product (two entries a row) that folds the tiles' normalisation into its weights."""
        inverse_norm = _inverse(np.sqrt(np.vecdot(tiles, tiles)))
        weights = np.stack([coarse_weight * inverse_norm[self.coarse],
                            (1.0 - coarse_weight) * inverse_norm[self.fine]], axis=1)
        pairs = self.coarse.size
        matrix = torch.sparse_csr_tensor(
            torch.arange(0, 2 * pairs + 1, 2), torch.from_numpy(self.columns),
            torch.from_numpy(weights.ravel().astype(np.float32)), (pairs, tiles.shape[0]),
            check_invariants=False)
        return (matrix @ torch.from_numpy(tiles)).numpy()


@functools.lru_cache(maxsize=32)
def _pixel_grid(intrinsics: Intrinsics, layout: TileLayout, stride_px: int) -> _PixelGrid:
    u, v = sampling_grid(intrinsics.height, intrinsics.width, stride_px)
    rays = back_project(SampledPoints(u, v, np.ones(u.shape, np.float32)), intrinsics)
    tiles = layout.tiles_of_pixels(u, v)
    keys, pair = np.unique(tiles[:, 0] * layout.tile_count + tiles[:, 1], return_inverse=True)
    coarse, fine = np.divmod(keys, layout.tile_count)
    return _PixelGrid(rays, pair.astype(np.int64), coarse, fine,
                      np.stack([coarse, fine], axis=1).ravel())


def project_frame(
    depth_m: NDArray[np.float32],
    intrinsics: Intrinsics,
    layer_T_camera: NDArray[np.float64],
    tile_embeddings: NDArray[np.floating],
    layout: TileLayout,
    config: MappingConfig,
    stamp_s: float,
) -> ProjectedFrame:
    """Sample depth, back-project into the layer's frame and attach tile-pair embeddings."""
    if depth_m.shape != (intrinsics.height, intrinsics.width):
        raise FrameError(f"depth {depth_m.shape} does not match intrinsics "
                         f"{intrinsics.height}x{intrinsics.width}")
    if (layout.width, layout.height) != (intrinsics.width, intrinsics.height):
        raise FrameError("tile layout was made for another image size")
    if len(layout.scales) != 2:
        raise FrameError("the point embedding mixes exactly two scales (coarse, fine)")
    embeddings = np.asarray(tile_embeddings, np.float32)
    if embeddings.ndim != 2 or embeddings.shape[0] != layout.tile_count:
        raise FrameError(f"expected {layout.tile_count} tile embeddings, got {embeddings.shape}")
    if not np.all(np.isfinite(embeddings)):
        raise FrameError("tile embeddings must be finite")

    grid = _pixel_grid(intrinsics, layout, config.depth.stride_px)
    index, z = sample_grid(depth_m, config.depth)
    points = transform_points(layer_T_camera, grid.rays[index] * z[:, None])
    cells = cell_of(points, config.fusion.resolution_m)
    w = config.tiling.coarse_weight
    mixed = rules.normalise_rows(grid.mix(embeddings, w))
    coarse, fine = layout.scales
    boost = w * coarse.boost + (1.0 - w) * fine.boost
    confidence = rules.point_confidence(z, boost, config.fusion)
    return ProjectedFrame(
        stamp_s=float(stamp_s),
        cells=cells,
        pair=grid.pair[index],
        confidence=confidence,
        pair_embeddings=mixed,
        camera_xy_m=np.asarray(layer_T_camera[:2, 3], np.float64),
    )


@dataclass(frozen=True)
class FusionResult:
    """What a fused frame touched, and those cells' state right after the update."""

    cells: NDArray[np.int64]
    """(C, 2) distinct cells updated."""
    points: int
    state: dict[str, NDArray[np.generic]]
    """Per touched cell, every stored field as of the frame's stamp (what promotion reads)."""


def fuse_frame(layer: CellLayer, frame: ProjectedFrame, fusion: FusionConfig) -> FusionResult:
    """Fuse one projected frame into an STM layer (rules 2-6 of the module docstring)."""
    if len(frame) == 0:
        return FusionResult(np.zeros((0, 2), np.int64), 0, {})
    if frame.pair_embeddings.shape[1] != layer.dim:
        raise FrameError(f"embedding width {frame.pair_embeddings.shape[1]} != map's {layer.dim}")
    t = frame.stamp_s
    block, cell_of_point = layer.block_of_points(frame.cells, t)
    cells = block.cells
    n_cells, n_pairs = cells.shape[0], frame.pair_embeddings.shape[0]
    # Every point of a (cell, tile pair) group shares one embedding: sum the group's
    # confidences first, then touch vectors once per group (G x D work, G ~ 2 C, not C x P x D).
    summed = np.bincount(cell_of_point * n_pairs + frame.pair, weights=frame.confidence,
                         minlength=n_cells * n_pairs)
    groups = _CellPairGroups(summed.reshape(n_cells, n_pairs))
    points_per_cell = np.bincount(cell_of_point, minlength=n_cells)

    state = block.state()
    lam = rules.decay_factor(t - state["last_seen_s"], fusion.stm_half_life_s)
    lam_s = lam if fusion.decay_embedding else np.ones_like(lam)
    direction = torch.from_numpy(state["direction"])
    pair_emb = torch.from_numpy(frame.pair_embeddings)
    occupied = state["s_norm"][groups.cell] > 0
    if np.any(occupied):
        cos = groups.sampled_products(direction, pair_emb)
        groups.weight[occupied] *= rules.gate_multiplier(cos[occupied], fusion)
    added_weight = groups.row_sums()
    s_vec = direction * torch.from_numpy((state["s_norm"] * lam_s).astype(np.float32))[:, None]
    s_vec += groups.weighted_sums(pair_emb)
    s_vec = s_vec.numpy()
    weight = state["weight"] * lam + added_weight
    coh_weight = state["coherence_weight"] * lam_s + added_weight
    scale = np.where(weight > fusion.stm_weight_cap, fusion.stm_weight_cap / weight, 1.0)
    weight *= scale
    coh_weight *= scale

    s_norm = np.sqrt(np.vecdot(s_vec, s_vec))
    s_vec *= _inverse(s_norm)[:, None]
    centres = cell_centre(cells, layer.resolution_m)
    view_bit = np.left_shift(1, rules.viewpoint_bin(centres, frame.camera_xy_m,
                                                    fusion.viewpoint_bins)).astype(np.uint8)
    update = {
        "direction": s_vec,
        "s_norm": s_norm * scale,
        "weight": weight,
        "coherence_weight": coh_weight,
        "count": state["count"] + points_per_cell,
        "viewpoints": state["viewpoints"] | view_bit,
        "last_seen_s": np.maximum(state["last_seen_s"], t),
    }
    block.write(update)
    update["first_seen_s"] = state["first_seen_s"]
    return FusionResult(cells, len(frame), update)


class _CellPairGroups:
    """The nonzero (cell, tile pair) groups of a frame as a sparse C x P matrix of weights.

    Both vector steps of fusion are sparse products over it (torch's CSR kernels): the gate's
    cosines are (directions @ pairs.T) sampled at the groups, and the added evidence is
    weights @ pairs. Groups are ordered by cell, then pair.
    """

    def __init__(self, dense_weight: NDArray[np.float64]) -> None:
        self.shape = dense_weight.shape
        flat = dense_weight.ravel()
        group = np.flatnonzero(flat != 0)  # a boolean scan: 10x faster than on floats
        self.cell, self.pair = np.divmod(group, self.shape[1])
        self.weight = flat[group]
        """(G,) float64, editable until the products are taken."""
        row_starts = np.searchsorted(self.cell, np.arange(self.shape[0] + 1))
        self._row_starts = torch.from_numpy(row_starts)
        self._columns = torch.from_numpy(self.pair)

    def _matrix(self, values: NDArray[np.floating]) -> torch.Tensor:
        return torch.sparse_csr_tensor(self._row_starts, self._columns,
                                       torch.from_numpy(values.astype(np.float32)), self.shape,
                                       check_invariants=False)

    def sampled_products(self, rows: torch.Tensor, pairs: torch.Tensor) -> NDArray[np.float64]:
        """(G,) rows[cell] . pairs[pair] for every group."""
        pattern = self._matrix(self.weight)
        products = torch.sparse.sampled_addmm(pattern, rows, pairs.T, beta=0.0)
        return products.values().numpy().astype(np.float64)

    def weighted_sums(self, pairs: torch.Tensor) -> torch.Tensor:
        """(C, D) sum over each cell's groups of weight * pairs[pair]."""
        return self._matrix(self.weight) @ pairs

    def row_sums(self) -> NDArray[np.float64]:
        return np.bincount(self.cell, weights=self.weight, minlength=self.shape[0])


def promote(fused: FusionResult, ltm: CellLayer, stamp_s: float, config: MappingConfig,
            extra_weight: NDArray[np.float64] | None = None,
            extra_viewpoints: NDArray[np.uint8] | None = None) -> NDArray[np.bool_]:
    """Promote the qualifying STM cells a frame touched into the LTM; returns which qualified.

    A cell qualifies when its confidence >= tau_c, shaped coherence >= tau_h, it was seen from at
    least k viewpoint bins, and over at least min_observed_span_s. Its LTM evidence is
    conf * shaped coherence * gain, carrying the STM mean vector S / coherence weight (whose norm
    is the STM coherence), so LTM coherence stays the weighted mean of what was promoted. A
    qualifying cell whose direction contradicts the landmark (cos < contradiction_cos) replaces it
    with evidence x replacement_gain. The LTM does not decay; last_seen is kept.

    `extra_weight` and `extra_viewpoints` add other rovers' support for the same places (their
    decayed W and viewpoint bins), so that every rover's views count toward promotion.
    """
    cells = fused.cells
    if cells.shape[0] == 0:
        return np.zeros(0, bool)
    fusion, prom = config.fusion, config.promotion
    s = fused.state
    stm_weight = s["weight"] * rules.decay_factor(stamp_s - s["last_seen_s"],
                                                  fusion.stm_half_life_s)
    views = s["viewpoints"]
    if extra_weight is not None:
        stm_weight = stm_weight + extra_weight
    if extra_viewpoints is not None:
        views = views | extra_viewpoints
    conf = rules.cell_confidence(stm_weight, views, fusion)
    coh = rules.coherence(s["s_norm"], s["coherence_weight"])
    coh01 = rules.shaped_coherence(coh, prom)
    qualifies = ((conf >= prom.min_confidence) & (coh01 >= prom.min_coherence)
                 & (rules.bins_seen(views) >= prom.min_viewpoint_bins)
                 & (s["last_seen_s"] - s["first_seen_s"] >= prom.min_observed_span_s)
                 & (s["s_norm"] > 0))
    if not np.any(qualifies):
        return qualifies
    chosen = np.flatnonzero(qualifies)
    evidence = (conf * coh01 * prom.gain)[chosen]
    mean_vec = s["direction"][chosen].astype(np.float32) * coh[chosen].astype(np.float32)[:, None]
    _accumulate_landmarks(ltm, cells[chosen], mean_vec, evidence, s["direction"][chosen],
                          views[chosen], stamp_s, prom)
    return qualifies


def _accumulate_landmarks(ltm: CellLayer, cells: NDArray[np.int64], mean_vec: NDArray[np.float32],
                          evidence: NDArray[np.float64], stm_direction: NDArray[np.floating],
                          viewpoints: NDArray[np.uint8], stamp_s: float,
                          prom: PromotionConfig) -> None:
    block = ltm.block(cells, stamp_s)
    order = block.order
    mean_vec, evidence, viewpoints = mean_vec[order], evidence[order], viewpoints[order]
    stm_direction = stm_direction[order]
    old = block.state()
    existing = old["s_norm"] > 0
    cos = np.vecdot(stm_direction.astype(np.float32), old["direction"])
    replace = existing & (cos < prom.contradiction_cos)
    keep = (~replace).astype(np.float32)
    ev = np.where(replace, evidence * prom.replacement_gain, evidence)

    old_s = old["direction"] * (old["s_norm"] * keep)[:, None]
    s_vec = old_s + mean_vec * ev.astype(np.float32)[:, None]
    weight = old["weight"] * keep + ev
    coh_weight = old["coherence_weight"] * keep + ev
    scale = np.where(weight > prom.ltm_weight_cap, prom.ltm_weight_cap / weight, 1.0)
    s_vec *= scale.astype(np.float32)[:, None]
    weight, coh_weight = weight * scale, coh_weight * scale
    s_norm = np.sqrt(np.vecdot(s_vec, s_vec))
    update = {
        "direction": s_vec * _inverse(s_norm).astype(np.float32)[:, None],
        "s_norm": s_norm,
        "weight": weight,
        "coherence_weight": coh_weight,
        "count": np.where(replace, 0, old["count"]) + 1,
        "viewpoints": np.where(replace, 0, old["viewpoints"]).astype(np.uint8) | viewpoints,
        "first_seen_s": np.where(replace, stamp_s, old["first_seen_s"]),
        "last_seen_s": np.maximum(old["last_seen_s"], stamp_s),
    }
    block.write(update)


def _inverse(norm: NDArray[np.floating]) -> NDArray[np.floating]:
    """1 / norm, and 0 where the norm is 0 (an empty accumulator stays empty)."""
    return np.divide(1.0, norm, out=np.zeros_like(norm), where=norm > 0)
