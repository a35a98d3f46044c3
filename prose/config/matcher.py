"""Stage 5, correspondence, and the simulated VLM's error model."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from prose.config.base import ConfigModel


class SimulatorConfig(ConfigModel):
    """Error model of the simulated VLM (``prose.eval.vlm_sim``; the module docstring states it).
    Defaults calibrated on synthetic seeds 7000-7009 (provided masks) (docs/models.md, "VLM correspondence")."""

    seed: int = Field(
        0, description="Seed of every simulated answer (each answer is a function of the seed and the query only)."
    )
    hard_rate: float = Field(
        0.25,
        ge=0,
        le=1,
        description="Share of true pairs that are 'hard' (seen from too different a side, say): never returned by any "
        "query; drawn once per pair, so asking again does not help.",
    )
    miss_rate: float = Field(
        0.25,
        ge=0,
        le=1,
        description="Bin queries: chance that a true pair that is not hard, shown in an uncrowded query, is not "
        "returned (drawn per query).",
    )
    hallucination_rate: float = Field(
        0.25,
        ge=0,
        le=1,
        description="Bin queries: chance of returning a wrong pair of two identical-looking nodes at the same height "
        "(scaled down by dissimilarity, up by height difference and crowding).",
    )
    similarity_colour: float = Field(
        0.2, gt=0, description="Mean-RGB distance (0-1 units) at which colour similarity falls to exp(-1)."
    )
    similarity_size: float = Field(
        0.35, gt=0, description="Mean |log ratio| of sorted OBB extents at which size similarity falls to exp(-1)."
    )
    similarity_power: float = Field(
        1.0,
        gt=0,
        description="Hallucination chance scales with similarity to this power (only near-twins are confused).",
    )
    height_growth: float = Field(
        1.0,
        ge=0,
        description="Hallucination chance is multiplied by 1 + this * (1 - exp(-|dh| / height_scale_m)) for two nodes "
        "|dh| apart in height: look-alikes at other heights are confused more (the confusions height bins "
        "keep out of a query).",
    )
    height_scale_m: float = Field(
        0.4,
        gt=0,
        description="Height difference over which the height term of the hallucination chance rises to 1 - exp(-1) of "
        "its growth.",
    )
    crowd_free: int = Field(10, ge=1, description="Objects a bin query can show before crowding degrades it.")
    crowd_miss: float = Field(
        0.04, ge=0, description="Per object beyond crowd_free, the detection chance is multiplied by exp(-this)."
    )
    crowd_hallucination: float = Field(
        0.08, ge=0, description="Per object beyond crowd_free, the hallucination chance grows by this fraction."
    )
    context_only_miss: float = Field(
        0.3, ge=0, le=1, description="Extra miss chance when a query shows only the context frames (no crops)."
    )
    same_yes_true: float = Field(0.97, ge=0, le=1, description="'same?' on a truly same pair: chance of yes.")
    same_yes_false: float = Field(
        0.6,
        ge=0,
        le=1,
        description="'same?' on a wrong pair of identical-looking nodes: chance of yes (the yes-bias; scaled by "
        "similarity).",
    )
    same_yes_floor: float = Field(
        0.1, ge=0, le=1, description="'same?' on a wrong pair: the least chance of yes, however dissimilar."
    )
    different_no_true: float = Field(0.95, ge=0, le=1, description="'different?' on a truly same pair: chance of no.")
    different_no_false: float = Field(
        0.4,
        ge=0,
        le=1,
        description="'different?' on a wrong pair of identical-looking nodes: chance of no (scaled by similarity); "
        "drawn independently of 'same?'.",
    )
    unparseable_rate: float = Field(
        0.02,
        ge=0,
        le=1,
        description="Chance that an answer is text no parser can read (exercises fail-closed handling).",
    )
    min_overlap: float = Field(
        0.5,
        gt=0,
        le=1,
        description="A node is ground-truth object g when at least this share of its fused pixels carry g in the "
        "capture's GT masks.",
    )
    latency_s: float = Field(0.0, ge=0, description="Simulated seconds per answer (speed benchmarks).")


class MatcherConfig(ConfigModel):
    """Stage 5: cross-capture correspondence (``prose.stages.correspondence``; the VLM matcher:
    ``prose.stages.correspondence.vlm_matcher``)."""

    backend: Literal["appearance", "vlm", "simulated"] = Field(
        "appearance",
        description="'appearance' is the CPU stand-in for the VLM; 'vlm' asks the VLM server of the vlm section "
        "(method.md §5); 'simulated' asks the same queries to a ground-truth simulator (synthetic captures "
        "with GT masks).",
    )
    bins: int = Field(5, ge=1, description="K: equal-count height quantile bins over both graphs' pooled node heights.")
    bin_alpha: float = Field(
        0.2, ge=0, description="Each bin edge is widened by this times the smaller of the two widths meeting there."
    )
    use_bins: bool = Field(True, description="False: one query with every node (ablation 'without bins').")
    verify: Literal["both", "same", "none"] = Field(
        "both",
        description="'both': 'same?' then the negated 'different?' (method.md); 'same': the 'same?' check only; "
        "'none': keep every candidate (ablations).",
    )
    cross_bin: bool = Field(
        True, description="The catch-all pass over every node unmatched by all bin queries (method.md §5)."
    )
    cross_bin_max_nodes: int = Field(
        12,
        ge=1,
        description="Most nodes per capture in one cross-bin query: the unmatched nodes are split into batches of at "
        "most this many (fewer when a crop grid of this many would outgrow image_pixels), one query per pair of "
        "batches, so that every unmatched pair is asked about once.",
    )
    views: Literal["crops+context", "context"] = Field(
        "crops+context",
        description="Images of a bin query: REF/SRC crop grids plus the context frames, or the context frames only "
        "(ablation).",
    )
    image_pixels: int = Field(
        1024 * 1024, ge=4096, description="Pixel budget of every rendered image (grids, context, pairs)."
    )
    crop_px: int = Field(
        256, ge=32, description="Largest side of one crop cell; grids shrink cells to stay within image_pixels."
    )
    crop_padding: float = Field(
        0.25,
        ge=0,
        description="A crop is the node's mask box widened by this fraction on each side (context around the object).",
    )
    simulator: SimulatorConfig = SimulatorConfig()
    w_color: float = Field(0.45, ge=0, description="Weight of colour similarity in the appearance score.")
    w_shape: float = Field(0.35, ge=0, description="Weight of OBB-extent similarity.")
    w_height: float = Field(0.20, ge=0, description="Weight of height-above-floor similarity.")
    height_scale_m: float = Field(
        0.25, gt=0, description="Height difference at which height similarity falls to exp(-1)."
    )
    min_score: float = Field(0.55, ge=0, le=1, description="Assigned pairs below this score are not reported.")
    consistency_tol_m: float = Field(
        0.15, gt=0, description="Pairwise centroid distances must agree within this (plus the relative term)."
    )
    consistency_rel: float = Field(0.1, ge=0, description="Relative part of the pairwise-distance tolerance.")
    scale_range: tuple[float, float] = Field(
        (0.2, 5.0),
        description="Non-metric pairs: the relative scales (reference units per source unit) the appearance matcher "
        "searches (prose.stages.correspondence.appearance.search_scale).",
    )
    scale_step: float = Field(0.04, gt=0, le=1, description="Step of that search, in log scale (0.04: about 4 %).")

    @model_validator(mode="after")
    def _scale_range_ordered(self) -> MatcherConfig:
        lo, hi = self.scale_range
        if not 0 < lo < hi:
            raise ValueError(f"scale_range must be (low, high) with 0 < low < high, got {self.scale_range}")
        return self
