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
   last_seen <- max(last_seen, t); the mean time of the evidence moves to t by the frame's share
   of W before the cap: mean_seen <- (lambda W mean_seen + sum c'_p t) / (lambda W + sum c'_p).
7. Passes: a new cell has 1; a cell unseen for `pass_gap_s` or more (t - last_seen) starts a new
   pass: passes + 1 when the frame's sum c'_p e_p has cos >= `pass_agreement_cos` with the
   cell's embedding before the frame, else 1 (something else stands there now).
8. Height: top <- max(top, the highest of the frame's points in the cell above the layer's floor,
   z = 0), kept in float16 (0 for a new cell; points below the floor raise nothing).

The work grows with the frame's distinct (cell, tile pair) groups, not with points x D: all points
of a group share one embedding, so the group's confidences are summed before touching vectors.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace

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
    sample_grid,
    sampling_grid,
)
from crossmaps.shared.tiles import TileLayout

# Fusion uses only the CSR sampled product, stable for years; the beta notice would fill the logs.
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
    height_m: NDArray[np.float32] | None = None
    """(N,) each point's height above the layer's floor (its z): how tall what the cell holds
    is (rule 8). None: heights not known (every touched cell keeps its top)."""
    depth_m: NDArray[np.float32] | None = None
    """The whole depth image, `intrinsics` and `layer_T_camera` (4 x 4): what the camera saw
    where, for retirement by expected-but-missing observations (None: not kept)."""
    intrinsics: Intrinsics | None = None
    layer_T_camera: NDArray[np.float64] | None = None

    def __len__(self) -> int:
        return int(self.pair.shape[0])

    def subset(self, keep: NDArray[np.bool_]) -> ProjectedFrame:
        """The same frame with only the points where `keep` is set."""
        return replace(self, cells=self.cells[keep], pair=self.pair[keep],
                       confidence=self.confidence[keep],
                       height_m=None if self.height_m is None else self.height_m[keep])


@dataclass(frozen=True)
class _PixelGrid:
    """What never changes between frames of one camera: per sample of the strided grid, its
    ray (camera frame, z = 1) and its (coarse, fine) tile pair. At most one pair per fine tile
    when the grids nest."""

    ray_xy: NDArray[np.float64]
    """(2, G) x and y of each grid pixel's back-projection at unit depth (z is 1)."""
    pair: NDArray[np.int64]
    """(G,) index of each grid pixel's (coarse, fine) tile pair."""
    columns: torch.Tensor
    """(2P,) coarse and fine tile of each pair, interleaved: the rows `mix` sums."""
    bag_starts: torch.Tensor
    """(P,) where each pair's two entries start in `columns`."""

    def cells(self, index: NDArray[np.int64], z_m: NDArray[np.float32],
              layer_T_camera: NDArray[np.float64], resolution_m: float) -> NDArray[np.int64]:
        """(N, 2) layer cell of grid samples `index` at depths `z_m`: floor((R ray z + t) / res)
        for x and y only (z is not needed), in one (2, N) array whose transpose is returned."""
        xy = layer_T_camera[:2, :2] @ self.ray_xy.take(index, axis=1)
        xy += layer_T_camera[:2, 2:3]  # the rays' z = 1 column
        xy *= z_m
        xy += layer_T_camera[:2, 3:4]
        xy /= resolution_m
        return np.floor(xy, out=xy).astype(np.int64).T

    def heights(self, index: NDArray[np.int64], z_m: NDArray[np.float32],
                layer_T_camera: NDArray[np.float64]) -> NDArray[np.float32]:
        """(N,) layer-frame z of grid samples `index` at depths `z_m`: (R ray z + t)_z."""
        along = layer_T_camera[2, :2] @ self.ray_xy.take(index, axis=1)
        along += layer_T_camera[2, 2]
        along *= z_m
        along += layer_T_camera[2, 3]
        return along.astype(np.float32)

    def mix(self, tiles: NDArray[np.float32], coarse_weight: float) -> NDArray[np.float32]:
        """(P, D) unit(w * unit(coarse tile) + (1 - w) * unit(fine tile)) for every pair.

        One weighted embedding bag (two rows a bag) folds the tiles' normalisation into its
        weights; the tiles' squared norms double as the finiteness check (any NaN or infinity
        in a row makes its squared norm non-finite)."""
        squared = np.vecdot(tiles, tiles)
        if not np.isfinite(squared).all() and not np.isfinite(tiles).all():
            raise FrameError("tile embeddings must be finite")
        inverse_norm = _inverse(np.sqrt(squared))
        weights = inverse_norm[self.columns.numpy()].reshape(-1, 2)
        weights *= (coarse_weight, 1.0 - coarse_weight)
        mixed = torch.nn.functional.embedding_bag(
            self.columns, torch.from_numpy(tiles), self.bag_starts, mode="sum",
            per_sample_weights=torch.from_numpy(weights.ravel())).numpy()
        return _scale_rows(mixed, _inverse(np.sqrt(np.vecdot(mixed, mixed))))


@functools.lru_cache(maxsize=32)
def _pixel_grid(intrinsics: Intrinsics, layout: TileLayout, stride_px: int) -> _PixelGrid:
    u, v = sampling_grid(intrinsics.height, intrinsics.width, stride_px)
    rays = back_project(SampledPoints(u, v, np.ones(u.shape, np.float32)), intrinsics)
    tiles = layout.tiles_of_pixels(u, v)
    keys, pair = np.unique(tiles[:, 0] * layout.tile_count + tiles[:, 1], return_inverse=True)
    coarse, fine = np.divmod(keys, layout.tile_count)
    return _PixelGrid(np.ascontiguousarray(rays[:, :2].T), pair.astype(np.int64),
                      torch.from_numpy(np.stack([coarse, fine], axis=1).ravel()),
                      torch.arange(0, 2 * coarse.size, 2))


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
    embeddings = np.ascontiguousarray(tile_embeddings, np.float32)
    if embeddings.ndim != 2 or embeddings.shape[0] != layout.tile_count:
        raise FrameError(f"expected {layout.tile_count} tile embeddings, got {embeddings.shape}")

    grid = _pixel_grid(intrinsics, layout, config.depth.stride_px)
    w = config.tiling.coarse_weight
    mixed = grid.mix(embeddings, w)
    index, z = sample_grid(depth_m, config.depth)
    coarse, fine = layout.scales
    boost = w * coarse.boost + (1.0 - w) * fine.boost
    return ProjectedFrame(
        stamp_s=float(stamp_s),
        cells=grid.cells(index, z, layer_T_camera, config.fusion.resolution_m),
        pair=grid.pair[index],
        confidence=rules.point_confidence(z, boost, config.fusion),
        pair_embeddings=mixed,
        camera_xy_m=np.asarray(layer_T_camera[:2, 3], np.float64),
        height_m=grid.heights(index, z, layer_T_camera),
        depth_m=depth_m, intrinsics=intrinsics,
        layer_T_camera=np.asarray(layer_T_camera, np.float64),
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
    n_cells = cells.shape[0]
    # Every point of a (cell, tile pair) group shares one embedding: sum the group's
    # confidences first, then touch vectors once per group (G x D work, G ~ 2 C, not C x P x D).
    groups = _CellPairGroups(cell_of_point, frame.pair, frame.confidence, n_cells,
                             frame.pair_embeddings.shape[0])
    points_per_cell = np.bincount(cell_of_point, minlength=n_cells)

    state = block.state()
    lam = rules.decay_factor(t - state["last_seen_s"], fusion.stm_half_life_s)
    lam_s = lam if fusion.decay_embedding else np.ones_like(lam)
    direction = torch.from_numpy(state["direction"])
    pair_emb = torch.from_numpy(frame.pair_embeddings)
    occupied = state["s_norm"][groups.cell] > 0
    if occupied.any():
        gate = rules.gate_multiplier(groups.sampled_products(direction, pair_emb), fusion)
        groups.weight *= np.where(occupied, gate, 1.0)
    added_weight = groups.row_sums()
    s_vec = groups.weighted_sums(pair_emb)
    passes = _passes(state, s_vec.numpy(), t, fusion)
    kept = torch.from_numpy((state["s_norm"] * lam_s).astype(np.float32))
    s_vec = s_vec.addcmul_(direction, kept[:, None]).numpy()
    kept_weight = state["weight"] * lam
    weight = kept_weight + added_weight
    mean_seen = _mean_time(kept_weight, state["mean_seen_s"], added_weight, t)
    coh_weight = state["coherence_weight"] * lam_s + added_weight
    scale = np.where(weight > fusion.stm_weight_cap, fusion.stm_weight_cap / weight, 1.0)
    weight *= scale
    coh_weight *= scale

    s_norm = np.sqrt(np.vecdot(s_vec, s_vec))
    _scale_rows(s_vec, _inverse(s_norm))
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
        "passes": passes,
        "top_m": _tops(state["top_m"], cell_of_point, frame.height_m),
        "last_seen_s": np.maximum(state["last_seen_s"], t),
        "mean_seen_s": mean_seen,
    }
    block.write(update)
    update["first_seen_s"] = state["first_seen_s"]
    return FusionResult(cells, len(frame), update)


def _tops(top_m: NDArray[np.float16], cell_of_point: NDArray[np.int64],
          height_m: NDArray[np.float32] | None) -> NDArray[np.float16]:
    """Rule 8: each touched cell's top after this frame (the highest of its points, if higher)."""
    if height_m is None:
        return top_m
    top = top_m.astype(np.float32)
    np.maximum.at(top, cell_of_point, height_m)
    return top.astype(np.float16)


def _passes(state: dict[str, NDArray[np.generic]], added: NDArray[np.float32], stamp_s: float,
            fusion: FusionConfig) -> NDArray[np.uint8]:
    """Rule 7: the passes of each touched cell after this frame. A new cell starts at 1; a cell
    unseen for pass_gap_s or more starts a new pass, which counts (+1, up to 255) when this
    frame's evidence there (`added`, the sum of c'_p e_p) has cos >= pass_agreement_cos with
    the cell's embedding before the frame, and restarts the count at 1 when it does not."""
    old = state["passes"].astype(np.int64)
    norm = np.sqrt(np.vecdot(added, added))
    cos = np.vecdot(added, state["direction"]) * _inverse(norm)
    new_pass = (state["s_norm"] > 0) & (stamp_s - state["last_seen_s"] >= fusion.pass_gap_s)
    agrees = cos >= fusion.pass_agreement_cos
    passes = np.where(new_pass, np.where(agrees, old + 1, 1), np.maximum(old, 1))
    return np.minimum(passes, 255).astype(np.uint8)


class _CellPairGroups:
    """The nonzero (cell, tile pair) groups of a frame, ordered by cell, then pair, with the
    summed confidence of each group's points.

    Both vector steps of fusion run over the groups: the gate's cosines are
    (directions @ pairs.T) sampled at the groups (torch's CSR sampled product), and the added
    evidence per cell is a weighted embedding bag of its groups' pair embeddings.
    """

    def __init__(self, cell_of_point: NDArray[np.int64], pair: NDArray[np.int64],
                 confidence: NDArray[np.float64], n_cells: int, n_pairs: int) -> None:
        self.shape = (n_cells, n_pairs)
        summed = np.bincount(cell_of_point * n_pairs + pair, weights=confidence,
                             minlength=n_cells * n_pairs)
        group = np.flatnonzero(summed != 0)  # a boolean scan: 10x faster than on floats
        self.cell, self.pair = np.divmod(group, n_pairs)
        self.weight = summed[group]
        """(G,) float64, editable until the products are taken."""
        self._row_starts = torch.from_numpy(np.searchsorted(self.cell, np.arange(n_cells + 1)))
        self._pairs = torch.from_numpy(self.pair)

    def sampled_products(self, rows: torch.Tensor, pairs: torch.Tensor) -> NDArray[np.float32]:
        """(G,) rows[cell] . pairs[pair] for every group."""
        pattern = torch.sparse_csr_tensor(self._row_starts, self._pairs,
                                          torch.zeros(self.pair.size), self.shape,
                                          check_invariants=False)
        return torch.sparse.sampled_addmm(pattern, rows, pairs.T, beta=0.0).values().numpy()

    def weighted_sums(self, pairs: torch.Tensor) -> torch.Tensor:
        """(C, D) sum over each cell's groups of weight * pairs[pair] (a new tensor)."""
        return torch.nn.functional.embedding_bag(
            self._pairs, pairs, self._row_starts[:-1], mode="sum",
            per_sample_weights=torch.from_numpy(self.weight.astype(np.float32)))

    def row_sums(self) -> NDArray[np.float64]:
        return np.bincount(self.cell, weights=self.weight, minlength=self.shape[0])


@dataclass(frozen=True)
class Support:
    """Other layers' evidence at some cells of a frame, as of the frame's stamp: what the
    composed map holds there beside the layer being promoted from."""

    weight: NDArray[np.float64]
    """(n,) decayed W."""
    coherence_weight: NDArray[np.float64]
    """(n,) decayed coherence weight."""
    s_vector: NDArray[np.float64]
    """(n, D) decayed S."""
    top_m: NDArray[np.float16]
    """(n,) the highest top of the layers holding evidence there (0 where none does)."""


@dataclass(frozen=True)
class Promotion:
    """Which of a frame's cells qualified, and the composed STM direction each carried."""

    qualifies: NDArray[np.bool_]
    """(C,) over the frame's touched cells."""
    direction: NDArray[np.float32]
    """(Q, D) unit STM direction of each qualifying cell, in `flatnonzero(qualifies)` order:
    what contradicts (and retires) landmarks that other layers hold at the same place."""


def promote(fused: FusionResult, ltm: CellLayer, stamp_s: float, config: MappingConfig,
            extra_viewpoints: NDArray[np.uint8] | None = None,
            support: Callable[[NDArray[np.int64]], Support] | None = None,
            extra_passes: NDArray[np.int64] | None = None) -> Promotion:
    """Promote the qualifying STM cells a frame touched into the LTM; returns which qualified.

    A cell qualifies when its confidence >= tau_c, shaped coherence >= tau_h, it was seen from at
    least k viewpoint bins over at least min_passes_by_bins separate passes (a burst is one
    pass), and over at least min_observed_span_s. A cell seen from fewer bins
    qualifies by its passes instead when passes >= min_passes and bins + passes - 1 >= k (each
    separate agreeing pass counts as a view: a perimeter path sees one side of an object, lap
    after lap), with confidence >= min_confidence_by_passes: a transient gone before the next
    pass never qualifies so. Its LTM evidence is
    conf * shaped coherence * gain, carrying the STM mean vector S / coherence weight (whose norm
    is the STM coherence), so LTM coherence stays the weighted mean of what was promoted. A
    qualifying cell whose direction contradicts the landmark (cos < contradiction_cos) replaces it
    with evidence x replacement_gain. The LTM does not decay; last_seen is kept.

    Where other layers hold the same places (other submaps of the rover, other rovers), the
    tests run on the composed STM: `extra_viewpoints` are their bins (turned into this layer's
    frame), `extra_passes` their passes that count beside this layer's (`fleet.py`), and
    `support(candidates)` their decayed S, W and coherence weight at the cells
    that pass the cheap tests; those add exactly to this layer's, so other views support a
    promotion only as far as they agree with it (coherence of the sum), and the landmark
    receives the composed mean vector.
    """
    cells = fused.cells
    qualifies = np.zeros(cells.shape[0], bool)
    none = Promotion(qualifies, np.zeros((0, ltm.dim), np.float32))
    if cells.shape[0] == 0:
        return none
    fusion, prom = config.fusion, config.promotion
    s = fused.state
    views = s["viewpoints"] if extra_viewpoints is None else s["viewpoints"] | extra_viewpoints
    passes = s["passes"].astype(np.int64)
    if extra_passes is not None:
        passes = passes + extra_passes
    bins = rules.bins_seen(views)
    many_bins = bins >= prom.min_viewpoint_bins
    by_bins = rules.qualifies_by_bins(bins, passes, prom)
    by_passes = ~many_bins & rules.qualifies_by_passes(bins, passes, prom)
    # The cheap tests first: they leave a handful of a frame's cells (often none) for the rest.
    candidate = np.flatnonzero((by_bins | by_passes)
                               & (s["last_seen_s"] - s["first_seen_s"] >= prom.min_observed_span_s)
                               & (s["s_norm"] > 0))
    if candidate.size == 0:
        return none
    direction, s_norm, stm_weight, coh_weight, top_m = _composed_stm(s, candidate, stamp_s,
                                                                     fusion, support)
    conf = rules.cell_confidence(stm_weight, views[candidate], fusion)
    coh = rules.coherence(s_norm, coh_weight)
    coh01 = rules.shaped_coherence(coh, prom)
    tau_c = np.where(by_bins[candidate], prom.min_confidence, prom.min_confidence_by_passes)
    passed = (conf >= tau_c) & (coh01 >= prom.min_coherence)
    if not passed.any():
        return none
    chosen = candidate[passed]
    qualifies[chosen] = True
    _accumulate_landmarks(ltm, cells[chosen], direction[passed], coh[passed],
                          (conf * coh01)[passed] * prom.gain, views[chosen], top_m[passed],
                          stamp_s, prom)
    return Promotion(qualifies, np.ascontiguousarray(direction[passed], np.float32))


def recent_contradictions(fused: FusionResult, promoted: Promotion, stamp_s: float,
                          config: MappingConfig,
                          extra_viewpoints: NDArray[np.uint8] | None = None,
                          support: Callable[[NDArray[np.int64]], Support] | None = None
                          ) -> Promotion:
    """The touched cells, not promoted this frame, whose recent evidence may retire landmarks.

    Retirement by recent evidence (`retire_min_confidence`): the composed STM of a cell decays
    with sensor time, so once a moved or removed object's place has been seen again it says
    what stands there now. A cell whose composed STM reaches confidence >=
    retire_min_confidence and shaped coherence >= min_coherence qualifies, whatever its
    viewpoint bins and passes: its direction retires the landmarks it contradicts (`fleet.py`),
    and nothing is promoted. Returns the qualifying cells and their composed directions (as
    `promote` does); none when the rule is off."""
    cells = fused.cells
    prom = config.promotion
    qualifies = np.zeros(cells.shape[0], bool)
    none = Promotion(qualifies, np.zeros((0, 0), np.float32))
    if prom.retire_min_confidence is None or cells.shape[0] == 0:
        return none
    s = fused.state
    candidate = np.flatnonzero(~promoted.qualifies & (s["s_norm"] > 0))
    if candidate.size == 0:
        return none
    views = s["viewpoints"] if extra_viewpoints is None else s["viewpoints"] | extra_viewpoints
    fusion = config.fusion
    direction, s_norm, weight, coh_weight, _ = _composed_stm(s, candidate, stamp_s, fusion,
                                                             support)
    conf = rules.cell_confidence(weight, views[candidate], fusion)
    coh01 = rules.shaped_coherence(rules.coherence(s_norm, coh_weight), prom)
    passed = (conf >= prom.retire_min_confidence) & (coh01 >= prom.min_coherence)
    qualifies[candidate[passed]] = True
    return Promotion(qualifies, np.ascontiguousarray(direction[passed], np.float32))


def _composed_stm(s: dict[str, NDArray[np.generic]], candidate: NDArray[np.int64],
                  stamp_s: float, fusion: FusionConfig,
                  support: Callable[[NDArray[np.int64]], Support] | None
                  ) -> tuple[NDArray[np.float32], NDArray[np.float64], NDArray[np.float64],
                             NDArray[np.float64], NDArray[np.float16]]:
    """(direction, |S|, W decayed to `stamp_s`, coherence weight, top) of the candidate cells'
    STM, with the other layers' `support` added where given: what promotion and retirement
    judge. The top is the highest of the layers' that hold evidence there: a landmark promoted
    from the composed STM stood as high as any of the views that made it (so that seeing
    through its column judges it, though this layer saw only its foot)."""
    weight = s["weight"][candidate] * rules.decay_factor(
        stamp_s - s["last_seen_s"][candidate], fusion.stm_half_life_s)
    s_norm, coh_weight = s["s_norm"][candidate], s["coherence_weight"][candidate]
    direction = s["direction"][candidate]
    top_m = s["top_m"][candidate]
    if support is not None:
        extra = support(candidate)
        s_vector = direction.astype(np.float64) * s_norm[:, None] + extra.s_vector
        s_norm = np.sqrt(np.einsum("ij,ij->i", s_vector, s_vector))
        direction = _scale_rows(s_vector.astype(np.float32),
                                _inverse(s_norm).astype(np.float32))
        weight = weight + extra.weight
        coh_weight = coh_weight + extra.coherence_weight
        top_m = np.maximum(top_m, extra.top_m)
    return direction, s_norm, weight, coh_weight, top_m


def _accumulate_landmarks(ltm: CellLayer, cells: NDArray[np.int64],
                          stm_direction: NDArray[np.float32], stm_coherence: NDArray[np.float64],
                          evidence: NDArray[np.float64], viewpoints: NDArray[np.uint8],
                          top_m: NDArray[np.float16], stamp_s: float, prom: PromotionConfig
                          ) -> None:
    """Add each cell's evidence x its STM mean vector (direction x coherence) to its landmark,
    or replace a contradicted landmark (see `promote`); the landmark's top is the higher of
    its own and the STM cell's (the STM's alone for a replacement)."""
    block = ltm.block(cells, stamp_s)
    order = block.order
    stm_direction, viewpoints, top_m = stm_direction[order], viewpoints[order], top_m[order]
    old = block.state()
    cos = np.vecdot(stm_direction, old["direction"])
    replace = (old["s_norm"] > 0) & (cos < prom.contradiction_cos)
    keep = ~replace
    ev = np.where(replace, evidence[order] * prom.replacement_gain, evidence[order])
    kept_weight = old["weight"] * keep
    weight = kept_weight + ev
    coh_weight = old["coherence_weight"] * keep + ev
    scale = np.where(weight > prom.ltm_weight_cap, prom.ltm_weight_cap / weight, 1.0)
    # S = scale * (kept old S + ev * STM mean vector), both terms as direction x length
    old_length = (old["s_norm"] * keep * scale).astype(np.float32)
    new_length = (stm_coherence[order] * ev * scale).astype(np.float32)
    s_vec = old["direction"] * old_length[:, None] + stm_direction * new_length[:, None]
    s_norm = np.sqrt(np.vecdot(s_vec, s_vec))
    block.write({
        "direction": _scale_rows(s_vec, _inverse(s_norm)),
        "s_norm": s_norm,
        "weight": weight * scale,
        "coherence_weight": coh_weight * scale,
        "count": np.where(replace, 0, old["count"]) + 1,
        "viewpoints": np.where(replace, 0, old["viewpoints"]).astype(np.uint8) | viewpoints,
        "top_m": np.where(replace, top_m, np.maximum(old["top_m"], top_m)),
        "first_seen_s": np.where(replace, stamp_s, old["first_seen_s"]),
        "last_seen_s": np.maximum(old["last_seen_s"], stamp_s),
        "mean_seen_s": _mean_time(kept_weight, old["mean_seen_s"], ev, stamp_s),
    })


def _mean_time(kept_weight: NDArray[np.float64], kept_mean_s: NDArray[np.float64],
               added_weight: NDArray[np.float64], stamp_s: float) -> NDArray[np.float64]:
    """The mean time of W's evidence after `added_weight` at `stamp_s` joins `kept_weight`
    whose mean time was `kept_mean_s` (the stamp itself where there is no weight at all)."""
    total = kept_weight + added_weight
    mean = np.divide(kept_weight * kept_mean_s + added_weight * stamp_s, total,
                     out=np.full(total.shape, stamp_s, np.float64), where=total > 0)
    return mean


def _scale_rows(rows: NDArray[np.float32], factors: NDArray[np.float32]) -> NDArray[np.float32]:
    """rows[i] *= factors[i], in place (torch's kernel: 3x faster than numpy broadcasting)."""
    torch.from_numpy(rows).mul_(torch.from_numpy(factors)[:, None])
    return rows


def _inverse(norm: NDArray[np.floating]) -> NDArray[np.floating]:
    """1 / norm, and 0 where the norm is 0 (an empty accumulator stays empty)."""
    return np.divide(1.0, norm, out=np.zeros_like(norm), where=norm > 0)
