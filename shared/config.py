"""Every mapping parameter in one typed place, with its unit in its name and what it means.

Defaults start from the CrossMaps authors' reference implementation (see ../shared/REFERENCE.md);
where the evaluation harness (`crossmaps eval`) settled a value differently, the field says so.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any


class ConfigError(ValueError):
    """A configuration value is out of its valid range."""


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ConfigError(message)


@dataclass(frozen=True)
class TileScale:
    """One tile grid laid over the whole image.

    `cols` x `rows` tiles of (nearly) equal size; `boost` multiplies the confidence of points whose
    embedding comes from this scale (the coarse scale sees more context but localises worse).
    """

    name: str
    cols: int
    rows: int
    boost: float

    def __post_init__(self) -> None:
        _check(self.cols >= 1 and self.rows >= 1, f"tile scale {self.name}: cols and rows >= 1")
        _check(0.0 < self.boost <= 1.0, f"tile scale {self.name}: boost in (0, 1]")

    @property
    def count(self) -> int:
        return self.cols * self.rows


@dataclass(frozen=True)
class TilingConfig:
    """Multi-scale tiling: the encoder embeds every tile, the mapper mixes them per point.

    The point embedding is normalise(coarse_weight * coarse + (1 - coarse_weight) * fine).
    """

    coarse: TileScale = TileScale("coarse", cols=8, rows=4, boost=0.6)
    fine: TileScale = TileScale("fine", cols=16, rows=8, boost=1.0)
    coarse_weight: float = 0.35

    def __post_init__(self) -> None:
        _check(0.0 <= self.coarse_weight <= 1.0, "coarse_weight in [0, 1]")

    @property
    def tile_count(self) -> int:
        return self.coarse.count + self.fine.count


@dataclass(frozen=True)
class DepthSamplingConfig:
    """Which depth pixels become map points."""

    stride_px: int = 8
    min_depth_m: float = 0.2
    max_depth_m: float = 8.0

    def __post_init__(self) -> None:
        _check(self.stride_px >= 1, "stride_px >= 1")
        _check(0.0 <= self.min_depth_m < self.max_depth_m, "0 <= min_depth_m < max_depth_m")


@dataclass(frozen=True)
class FusionConfig:
    """Confidence-aware STM fusion (the paper's S <- S + c e, W <- lambda W + c)."""

    resolution_m: float = 0.10
    """Edge of a square top-down cell."""
    chunk_cells: int = 32
    """A chunk (the unit of storage and persistence) is chunk_cells x chunk_cells cells."""
    distance_decay_m: float = 2.5
    """Point confidence exp(-z / distance_decay_m), z the optical-axis depth."""
    confidence_floor: float = 0.02
    """Lower bound of the distance term, so far points still count a little."""
    stm_half_life_s: float = 30.0
    """Half-life of STM evidence in sensor time: lambda = 2 ** (-dt / stm_half_life_s).
    30 s (authors: 120 s) settled by `crossmaps eval`: LTM top-1 on dynamic 0.5 -> 1.0."""
    decay_embedding: bool = True
    """Decay S together with W, so the cell embedding can follow a changed scene."""
    gate_cos_min: float = 0.15
    """The consistency gate acts when cos(new, cell) < gate_cos_min."""
    gate_floor: float = 0.05
    """Smallest gate multiplier: g = floor + (1 - floor) * t^2, t = (cos+1)/(cos_min+1)."""
    gate_negative_factor: float = 0.5
    """Extra factor on the gate when the observation points away from the cell (cos < 0)."""
    stm_weight_cap: float = 10.0
    """W above this rescales S, W and the coherence weight together (coherence unchanged).
    10 (authors: 50) keeps the STM plastic: after a move, frames until the STM finds the
    object at its new place fell from 79 to 23 (dynamic), with no loss elsewhere."""
    stm_min_weight: float = 1e-3
    """Cells whose decayed W falls below this are pruned."""
    viewpoint_bins: int = 8
    """Azimuth bins of the cell-to-camera bearing, kept as a bitmask."""
    viewpoint_boost: float = 0.7
    """Cell confidence grows x(1 + viewpoint_boost * bins_seen / viewpoint_bins)."""
    confidence_saturation_w: float = 2.0
    """Cell confidence = 1 - exp(-W / confidence_saturation_w), times the viewpoint boost.
    2.0 (not 5.0) settled by `crossmaps eval`: calibration error 0.46 -> 0.12 on office-noisy."""
    embedding_dtype: str = "float16"
    """Storage type of the cell embedding direction (float16 halves memory; float32 is exact)."""
    pass_gap_s: float = 10.0
    """A cell seen again after this much sensor time unseen starts a new pass (a lap, a
    return): separate passes count beside viewpoint bins for promotion."""
    pass_agreement_cos: float = 0.7
    """A new pass counts (passes + 1) when its first evidence at the cell has at least this
    cosine with the cell's embedding; else the count restarts at 1 (the place holds
    something else now). Above the cosines between distinct classes' texts (0.2-0.6)."""
    pass_radius_cells: int = 1
    """Another placed layer's (submap's, rover's) agreeing pass counts at a cell when it lies
    within this many cells of it (a disc) and is placed in the cell's own map chunk (a shard
    holds whole chunks, so it counts what one map counts): layers placed by different
    transforms disagree by what their corrections leave, 0.1-0.2 m on `loop-closure`, so a
    lap's evidence of a thinly seen object lands a cell or two beside the last lap's. 0: the
    same cell only. Train (0 / 1 / 2 / 3, before the chunk rule): LTM top-1 0.927 / 0.935 /
    0.943 / 0.942, heatmap AP 0.601 / 0.602 / 0.609 / 0.609, precision 0.983 / 0.980 /
    0.979 / 0.978, stale after move 0 / 0 / 1 / 1 of 34. Train has no drifting world, so
    there the radius only blurs; on the three drift worlds (tests/data/drift) 2 cost LTM
    top-1 (lounge 0.67 -> 0.50, corridor 1.00 -> 0.40) where 1 kept it and raised AP
    (lounge 0.21 -> 0.36, warehouse 0.57 -> 0.66): 1."""

    def __post_init__(self) -> None:
        _check(self.resolution_m > 0.0 and math.isfinite(self.resolution_m), "resolution_m > 0")
        _check(1 <= self.chunk_cells <= 1024, "1 <= chunk_cells <= 1024")
        _check(self.distance_decay_m > 0.0, "distance_decay_m > 0")
        _check(0.0 <= self.confidence_floor <= 1.0, "confidence_floor in [0, 1]")
        _check(self.stm_half_life_s > 0.0, "stm_half_life_s > 0 (use math.inf for no decay)")
        _check(-1.0 <= self.gate_cos_min <= 1.0, "gate_cos_min in [-1, 1]")
        _check(0.0 <= self.gate_floor <= 1.0, "gate_floor in [0, 1]")
        _check(0.0 <= self.gate_negative_factor <= 1.0, "gate_negative_factor in [0, 1]")
        _check(self.stm_weight_cap > 0.0, "stm_weight_cap > 0")
        _check(self.stm_min_weight >= 0.0, "stm_min_weight >= 0")
        _check(1 <= self.viewpoint_bins <= 8, "viewpoint_bins in [1, 8] (one byte of mask)")
        _check(self.viewpoint_boost >= 0.0, "viewpoint_boost >= 0")
        _check(self.confidence_saturation_w > 0.0, "confidence_saturation_w > 0")
        _check(self.embedding_dtype in ("float16", "float32", "int8"),
               "embedding_dtype float16|float32|int8")
        _check(self.pass_gap_s > 0.0, "pass_gap_s > 0")
        _check(-1.0 <= self.pass_agreement_cos <= 1.0, "pass_agreement_cos in [-1, 1]")
        _check(0 <= self.pass_radius_cells <= 8, "pass_radius_cells in [0, 8]")


@dataclass(frozen=True)
class PromotionConfig:
    """STM -> LTM promotion and LTM contradiction handling."""

    min_confidence: float = 0.6
    """tau_c: cell confidence needed for promotion (0.6 with the saturation above; eval)."""
    min_coherence: float = 0.35
    """tau_h: shaped coherence needed for promotion."""
    min_viewpoint_bins: int = 2
    """k: distinct viewpoint bins needed; one viewpoint never promotes."""
    min_observed_span_s: float = 0.0
    """Sensor time between a cell's first and last observation needed for promotion."""
    min_passes: int = 2
    """A cell seen from fewer than k bins still qualifies when bins + passes - 1 >= k (each
    separate agreeing pass counts as a view) and its confidence reaches
    `min_confidence_by_passes`: what a perimeter path sees of an object from one side."""
    min_confidence_by_passes: float = 0.4
    """tau_c for a cell that qualifies by its passes (fewer than k bins)."""
    min_passes_by_bins: int = 2
    """Support spread over time: a cell seen from k bins or more qualifies only once it also
    counts this many separate agreeing passes (its own and other layers' that count beside
    them, see `FusionConfig.pass_gap_s`). A burst (a transient seen by several rovers at once,
    or from a turn in one stretch) is one pass. 1: bins alone suffice (before train). Chosen
    on train: transient promotions 21 -> 7 for LTM top-1 0.918 -> 0.905."""
    gain: float = 6.0
    """LTM evidence = confidence * shaped coherence * gain (weight units per promotion). The
    LTM's cell confidence is `rules.cell_confidence` of its W, so the gain sets how confident a
    landmark is after few promotions: at 1 (the authors') a landmark promoted once or twice
    sat at confidence 0.2-0.4 while 97% of LTM cells were right (ECE 0.30 on train); 6,
    chosen on train, gives ECE 0.04 and changes no direction (S and W scale together)."""
    contradiction_cos: float = 0.7
    """A qualifying STM cell with cos(stm, ltm) below this replaces the landmark (in its own
    layer) or retires it (in every other layer holding the place). 0.7, not the authors' 0.25:
    the texts of distinct classes lie at cosines of 0.2-0.6 (floor and a plant: 0.36), so at
    0.25 nothing, a removal least of all, ever contradicted a landmark; same-class evidence
    stays above 0.8 under label noise. Neutral on the train split (LTM top-1 0.903 both)."""
    retire_min_confidence: float | None = 0.15
    """Retirement by recent evidence: a touched cell whose composed STM (decayed, so it says
    what stands there now) reaches this confidence and min_coherence, from any number of
    viewpoint bins and passes, retires every landmark at the place it contradicts (cos <
    contradiction_cos) without being promoted itself: a removed or moved object's old place,
    or a transient's once it has gone, seen again as floor or another class from one side,
    leaves the LTM. None: only promoted cells contradict (the paper's rule). Chosen on train:
    0.3 retired nothing more; 0.15 and 0.08 alike (stale 18 -> 16 of 34, transient
    promotions 7 -> 2, LTM top-1 0.905 -> 0.900)."""
    retire_after_misses: int | None = 2
    """Retirement by expected-but-missing observations (`rules.column_misses`): a frame in
    which a landmark's column (its cell centre at `miss_heights_m`, in its layer's frame, the
    floor at z = 0) lies in view and every visible sample was seen through (measured depth
    beyond the expected by the margin), one at least at or below the landmark's height
    (`top_m`, the highest point its evidence reached), counts one miss for the landmark; a
    frame in which some sample's ray ends at it (something stands there) resets the count;
    this many misses in a row retire the landmark, with the lower landmarks of the same thing
    near it (`miss_spill_cells`), and empty the STM there. The old place of a moved or
    removed object is mostly seen again as the floor or wall behind it, few points landing
    in its own cells, so the contradiction rules rarely see it. A flat landmark (the floor, a rug, a
    pallet: lower than every sample) is never judged so: the free space above it says
    nothing of it. None: off. Chosen on train (README): stale after move 16 -> 3 of 34,
    transient promotions 2 -> 0; before the height was kept, the rule saw through every flat
    landmark and retired it (small-clean's LTM 2,171 -> 631 cells; with heights 2,160)."""
    miss_heights_m: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5)
    """Heights above the floor at which a landmark's column is sampled. Not lower: a ray aimed
    at 0.1 m meets the floor within the margin just behind the cell."""
    miss_margin_m: float = 0.1
    """A ray passed a sample when its measured depth exceeds the expected by this plus
    `miss_margin_per_m` x the expected depth (depth noise grows with range), and ended at it
    when within that of it. Chosen on train: at 0.25 + 0.05 / m a wall just behind an object
    that moved away still ended the rays (stale 5 of 34 against 3)."""
    miss_margin_per_m: float = 0.03
    miss_max_pose_error_m: float = 0.25
    """A rover whose odometry drifts (a SLAM correction moved its placement) is judged with
    margins grown by the error its pose may have gathered since that fix (drift rate, as the
    fix showed it, times the travel since), and not at all past this error: a drifted pose
    sees through landmarks that are still there (loop-closure LTM precision 0.95 -> 0.85
    with the rule and no such bound). Chosen on `loop-closure`, reported on
    `loop-closure-path` (the generated splits have no drift: unchanged there)."""
    miss_min_samples: int = 2
    """Samples of a column that must be seen (passed or ended at, not hidden behind something
    nearer) for a frame to count a miss; one of them, at least, at or below the landmark's
    height (`retire_after_misses`)."""
    miss_spill_cells: int = 2
    """How far (in cells, Chebyshev) from a landmark retired by misses the lower landmarks and
    STM cells of the same thing go with it (`FleetMap._retire_spill`)."""
    miss_range_m: float = 4.0
    """Landmarks farther from the camera than this (on the floor) are not judged."""
    replacement_gain: float = 2.5
    """Evidence multiplier of a replacing observation."""
    ltm_weight_cap: float = 200.0
    coherence_floor: float = 0.0
    """Shaped coherence = clip((coh - floor) / (1 - floor), 0, 1) ** power. The defaults keep
    the paper's raw coherence: the authors' shaping (floor 0.15, power 1.5) lost in eval."""
    coherence_power: float = 1.0

    def __post_init__(self) -> None:
        _check(0.0 <= self.min_confidence <= 1.0, "min_confidence in [0, 1]")
        _check(0.0 <= self.min_coherence <= 1.0, "min_coherence in [0, 1]")
        _check(self.min_viewpoint_bins >= 2, "min_viewpoint_bins >= 2 (one view never promotes)")
        _check(self.min_passes >= 2, "min_passes >= 2 (one pass never promotes by passes)")
        _check(0.0 <= self.min_confidence_by_passes <= 1.0, "min_confidence_by_passes in [0, 1]")
        _check(self.min_observed_span_s >= 0.0, "min_observed_span_s >= 0")
        _check(self.min_passes_by_bins >= 1, "min_passes_by_bins >= 1")
        _check(self.gain > 0.0 and self.replacement_gain > 0.0, "gains > 0")
        _check(self.retire_min_confidence is None or 0.0 <= self.retire_min_confidence <= 1.0,
               "retire_min_confidence in [0, 1] or None")
        _check(-1.0 <= self.contradiction_cos <= 1.0, "contradiction_cos in [-1, 1]")
        # TOML and msgpack give a list: keep the frozen config hashable
        object.__setattr__(self, "miss_heights_m", tuple(float(h) for h in self.miss_heights_m))
        _check(self.retire_after_misses is None or self.retire_after_misses >= 1,
               "retire_after_misses >= 1 or None")
        _check(len(self.miss_heights_m) >= 1 and all(h > 0.0 for h in self.miss_heights_m),
               "miss_heights_m: at least one height, all > 0")
        _check(self.miss_margin_m >= 0.0 and self.miss_margin_per_m >= 0.0,
               "miss margins >= 0")
        _check(1 <= self.miss_min_samples <= len(self.miss_heights_m),
               "miss_min_samples in [1, len(miss_heights_m)]")
        _check(self.miss_range_m > 0.0, "miss_range_m > 0")
        _check(self.miss_spill_cells >= 0, "miss_spill_cells >= 0")
        _check(self.miss_max_pose_error_m >= 0.0, "miss_max_pose_error_m >= 0")
        _check(self.ltm_weight_cap > 0.0, "ltm_weight_cap > 0")
        _check(0.0 <= self.coherence_floor < 1.0, "coherence_floor in [0, 1)")
        _check(self.coherence_power > 0.0, "coherence_power > 0")


@dataclass(frozen=True)
class QueryConfig:
    """Heatmaps and navigation targets."""

    top_k: int = 5
    target_separation_m: float = 0.5
    """Targets closer than this to a better one are suppressed: top-k are distinct places."""
    target_contrast_quantile: float | None = 0.5
    """Targets rank by max(0, s - b) * coherence * confidence, with b this quantile of the
    query's cosine over the map: what the map's background (floor, walls) scores. Embedding
    spaces put unrelated concepts at cosines well above 0, so without it a confident wall cell
    outranks a less certain view of the object asked for. None ranks by max(0, s) (authors)."""
    target_contrast_cells: int | None = 100_000
    """The quantile is taken over at most this many cells: every ceil(N / this)-th cell of the
    pass (in its cell order, which the map decides). A map of up to this many cells uses every
    cell; on a bigger map the sample's quantile differs from the whole map's by a fraction of
    its spread, and a pass that scores only some cells (`pruning`) needs only the sample's
    cosines, not every cell's. None: every cell, whatever the map's size."""
    pruned_targets_min_cells: int | None = 250_000
    """A question for targets alone (no heatmap, no region) of the STM or the LTM of a map of
    at least this many stored cells takes the pruned pass (`services/mapper/pruning.py`): the
    same targets, scoring only the groups of cells whose bounds say they may matter. Smaller
    maps take the full pass: its state is cheaper than the bounds and the background sample
    there (`bench bigmap`: at 1 M cells the pruned pass cost 0.4 of the full one). None:
    always the full pass."""

    def __post_init__(self) -> None:
        _check(self.top_k >= 1, "top_k >= 1")
        _check(self.pruned_targets_min_cells is None or self.pruned_targets_min_cells >= 1,
               "pruned_targets_min_cells >= 1 or None")
        _check(self.target_contrast_quantile is None
               or 0.0 <= self.target_contrast_quantile < 1.0,
               "target_contrast_quantile in [0, 1) or None")
        _check(self.target_separation_m >= 0.0, "target_separation_m >= 0")
        _check(self.target_contrast_cells is None or self.target_contrast_cells >= 1,
               "target_contrast_cells >= 1 or None")


@dataclass(frozen=True)
class SubmapConfig:
    """Submaps: how a rover's evidence is cut along its trajectory so that corrections can bend
    it (see `services/mapper/submaps.py`)."""

    span_s: float = 2.0
    """A new submap starts after this much sensor time in the current one. Within a submap the
    evidence is placed by one transform: the error is the drift over half a span. 1 to 10 s
    scored alike within noise on `crossmaps eval` (loop-closure with a trajectory, three seeds,
    and a drifting square); 2 s keeps that error under a cell at 1 degree per metre."""
    span_m: float = 2.0
    """... or after this much travel of the camera (odom frame), whichever comes first."""
    settle_s: float = 300.0
    """A closed piece that no correction changed for this long (sensor time) is merged into
    its rover's settled layers in the map frame: later corrections no longer move it."""
    correction_tolerance_m: float = 0.05
    """A correction that moves no cell of the live piece farther than this from where the
    piece started keeps the piece whole (no split, its accumulators go on); half a cell."""
    interpolate_corrections: bool = False
    """Place the submaps between two stamped map <- odom corrections by SE(3) interpolation
    between them (as tf2 looks a transform up between two stamped ones) instead of holding the
    earlier one until the later applies. It places the evidence better (loop-closure: camera
    error between closures 0.07 m median against 0.18 m; STM heatmap AP up on four seeds) but
    the LTM's heatmap AP fell on all four (0.38-0.41 to 0.19-0.31, below `mean`), so it is off
    until promotion is understood there (README, "One map for a fleet")."""

    def __post_init__(self) -> None:
        _check(self.span_s > 0.0 and self.span_m > 0.0, "span_s and span_m > 0 (inf: never)")
        _check(self.settle_s > 0.0, "settle_s > 0 (inf: never)")
        _check(self.correction_tolerance_m >= 0.0, "correction_tolerance_m >= 0")


@dataclass(frozen=True)
class MappingConfig:
    """The whole mapping core's configuration."""

    tiling: TilingConfig = field(default_factory=TilingConfig)
    depth: DepthSamplingConfig = field(default_factory=DepthSamplingConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    promotion: PromotionConfig = field(default_factory=PromotionConfig)
    query: QueryConfig = field(default_factory=QueryConfig)
    submaps: SubmapConfig = field(default_factory=SubmapConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MappingConfig:
        """Build from nested dicts (TOML or msgpack); unknown keys are an error."""
        tiling = dict(data.get("tiling", {}))
        for scale in ("coarse", "fine"):
            if scale in tiling and isinstance(tiling[scale], dict):
                tiling[scale] = TileScale(**tiling[scale])
        sections = {
            "tiling": TilingConfig(**tiling),
            "depth": DepthSamplingConfig(**data.get("depth", {})),
            "fusion": FusionConfig(**data.get("fusion", {})),
            "promotion": PromotionConfig(**data.get("promotion", {})),
            "query": QueryConfig(**data.get("query", {})),
            "submaps": SubmapConfig(**data.get("submaps", {})),
        }
        unknown = set(data) - set(sections)
        _check(not unknown, f"unknown config sections: {sorted(unknown)}")
        return cls(**sections)

    def replace(self, **sections: Any) -> MappingConfig:
        """A copy with some sections' fields replaced: replace(fusion={"resolution_m": 0.2})."""
        updated = {}
        for name, changes in sections.items():
            updated[name] = dataclasses.replace(getattr(self, name), **changes)
        return dataclasses.replace(self, **updated)


def parse_http_address(text: str) -> tuple[str, int]:
    """HOST:PORT (or [v6-address]:PORT) -> (host, port): where a service's HTTP API or its
    metrics listen."""
    host, sep, port_text = text.rpartition(":")
    if not sep or not host or not port_text.isdigit():
        raise ConfigError(f"expected HOST:PORT, got {text!r}")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    port = int(port_text)
    if not 0 <= port <= 65535:
        raise ConfigError(f"port must lie in [0, 65535], got {port}")
    return host, port
