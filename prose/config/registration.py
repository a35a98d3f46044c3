"""Stage 6, registration (method.md §6, and where the defaults depart from it)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from prose.config.base import ConfigModel


class RegistrationConfig(ConfigModel):
    """Stage 6: registration (``prose.stages.registration.register``), method.md §6.

    The local descriptor is FPFH (``prose.stages.registration.descriptors``). Fields whose
    default departs from §6 say "project choice" and why; the ``method-registration`` preset
    sets each of them back to §6, except the point caps (speed; §6 fixes no number)."""

    estimate_scale: Literal["auto", "always", "never"] = Field(
        "auto",
        description="Sim(3): 'auto' estimates the relative scale when either capture is non-metric (method.md §1), "
        "'always' on every pair, 'never' keeps scale 1.",
    )
    ransac_confidence: float = Field(
        0.999,
        gt=0,
        le=1,
        description="RANSAC stops once this confidence of having drawn an all-inlier sample is reached (adaptive bound "
        "from the best inlier ratio); 1 = always run ransac_iterations (method.md §6: 10 000 fixed). "
        "Project choice 0.999, for speed: on bench pair 1005 the result was the same with and without it "
        '(docs/pipeline.md, "RANSAC, determinism").',
    )
    score_max_points: int = Field(
        4000,
        ge=100,
        description="Voting uses at most this many points of each voted cloud (evenly strided after the score_voxel_m "
        "downsampling). Project choice (method.md §6 scores the whole source cloud): bounds the cost of "
        "scoring many hypotheses; not measured against the whole cloud.",
    )
    descriptor_voxel_m: float = Field(0.025, gt=0, description="Instance points are downsampled to this before FPFH.")
    descriptor_max_points: int = Field(
        3000,
        ge=3,
        description="Descriptors run on at most this many points per instance: for a pair with a larger instance the "
        "descriptor voxel (and the FPFH radii with it) grows by 1.25x steps, for both instances alike, "
        "until both fit. Project choice (method.md §6 sets no cap), for speed: large instances like sofas "
        "otherwise dominate the time; its effect on accuracy is not measured alone.",
    )
    ransac_iterations: int = Field(10_000, gt=0, description="RANSAC iterations per hypothesis.")
    inlier_threshold_m: float = Field(0.03, gt=0, description="RANSAC inlier distance.")
    seed: int = Field(42, description="RANSAC seed (fixed: results are reproducible).")
    vote_on: Literal["objects+cloud", "objects", "cloud"] = Field(
        "objects+cloud",
        description="What votes between hypotheses: 'cloud' = inlier ratio of the whole source cloud (method.md §6), "
        "'objects' = of the source's object points against the reference's, 'objects+cloud' = the "
        "geometric mean of both. Project choice 'objects+cloud': the whole-cloud vote is fooled by a "
        "symmetric room (RR 90 % against 100 % on bench seeds 1000-1009: pair 1002 took a 178° turn; "
        "docs/pipeline.md).",
    )
    score_voxel_m: float = Field(0.05, gt=0, description="The voting points are downsampled to this.")
    score_distance_m: float = Field(
        0.05,
        gt=0,
        description="A source point is an inlier of a hypothesis when it lands this close to the reference cloud.",
    )
    min_score: float = Field(
        0.1,
        ge=0,
        le=1,
        description="Hypotheses scoring below this (on the vote_on score) are not usable; the full-cloud fallback "
        "runs, and the result is invalid when it scores below this too. method.md §6 says only 'all scores "
        "tiny' (no number); 0.1 is the project's.",
    )
    min_margin: float | None = Field(
        1.1,
        ge=1,
        description="The winner must score this many times more than any hypothesis that is a different answer (≥ 10° "
        "or ≥ 1 m apart), else the result is invalid as ambiguous. None: no such refusal (method.md §6). "
        "Project choice 1.1: a scene that cannot tell two answers apart gets a refusal, not a coin flip "
        "(docs/pipeline.md: seed 1002 at 0.75x is refused, not wrong); not measured on RR.",
    )
    appearance_decides: bool = Field(
        True,
        description="When the vote's winner is refused because a different answer fits the objects better by "
        "min_margin (the room's shape and its furniture disagree), return that answer instead if its "
        "colour-consistent objects ratio beats every different answer's by min_margin "
        "(prose.stages.registration.refusal.appearance_decides). Project choice: a box room turned by 180° "
        'keeps accidental object inliers but not their colours (docs/pipeline.md, "The furniture\'s appearance").',
    )
    colour_check: bool = Field(
        True,
        description="A winner that a usable different answer beats on the colour-consistent objects ratio by "
        "min_margin is not returned: that answer is, when its colour ratio beats every answer different from it "
        "by min_margin, else the result is refused (prose.stages.registration.refusal.colours_prefer). Project "
        "choice: on graded overlap-30/1008 a wrong pair out-voted the truth (0.356 against 0.316) with a colour "
        "ratio of 0.24 against 0.38, on noise-x4/1006 a wrong full-cloud fallback with 0.02 against 0.15 "
        '(docs/pipeline.md, "The furniture\'s appearance").',
    )
    colour_tolerance: float = Field(
        0.2,
        gt=0,
        le=1.8,
        description="appearance_decides: a source object point is a colour-consistent inlier when a reference object "
        "point this close in mean RGB (0-1 units, Euclidean) lies within score_distance_m of it.",
    )
    min_instance_points: int = Field(
        30, ge=3, description="Pairs whose instances have fewer points make no hypothesis."
    )
    fallback_voxel_m: float = Field(
        0.05, gt=0, description="Voxel of the full-cloud FPFH fallback (grown for large clouds: fallback_max_points)."
    )
    fallback_below_score: float = Field(
        0.3,
        ge=0,
        le=1,
        description="The full-cloud fallback also competes when the best pair hypothesis scores below this; 0 = only "
        "when no hypothesis is usable (method.md §6). Project choice 0.3: every matched pair may be wrong "
        "(tests: all pairs wrong, the fallback wins); not measured on the bench.",
    )
    refine: bool = Field(
        True,
        description="Refit the winner on the correspondences of every pair it explains, kept only when the score does "
        "not drop (when icp is off; ICP supersedes it). Project choice (method.md §6 has no refinement); "
        "not measured on the bench.",
    )
    gravity_hypotheses: bool = Field(
        True,
        description="Also make gravity-constrained hypotheses per pair (yaw sweep + 4-DOF ICP under both captures' up "
        "axes); False is method.md §6 (FPFH only). Project choice: they align instances seen from opposite "
        "sides, where FPFH correspondences are mostly wrong; their effect on RR is not measured alone "
        "(docs/pipeline.md).",
    )
    gravity_candidates: int = Field(
        3,
        ge=1,
        description="Gravity hypotheses kept per pair: the best yaws at least 30° apart (symmetric objects fit at "
        "several).",
    )
    early_exit_score: float | None = Field(
        0.8,
        gt=0,
        le=1,
        description="Stop making pair hypotheses once one scores at least this and aligns a majority of the matched "
        "pairs, and at least early_exit_support of them (centroids within support_distance_m); the "
        "remaining pairs are listed as skipped. None: every pair makes its hypotheses (method.md §6). "
        "Project choice 0.8, for speed: bench-registration's case ran no FPFH at all and the hard-case "
        'tests never exit (docs/pipeline.md, "Registration speed").',
    )
    early_exit_support: int = Field(
        5,
        ge=1,
        description="Fewest matched pairs a hypothesis must align for the early exit (besides a majority of all "
        "pairs).",
    )
    fpfh_skip_support: int | None = Field(
        5,
        ge=1,
        description="A pair makes no FPFH hypothesis when the best hypothesis so far already aligns it and at least "
        "this many matched pairs (centroids within support_distance_m): it would rebuild a transform the search "
        "has. None: every pair makes its FPFH hypothesis (method.md §6). Project choice, for speed: on the "
        "default suite the same errors to the digit for 0.23 s less registration CPU per pair; no graded "
        'noise-x4 / overlap-30 pair reached it (docs/pipeline.md, "Fourth round").',
    )
    icp: bool = Field(
        True,
        description="Whole-cloud point-to-plane ICP: a coarse pass from the best hypotheses before voting, a fine pass "
        "on the winner (each kept only when the inlier ratio does not drop). Project choice (method.md §6 "
        "has none): without it RR fell from 100 % to 80 % on bench seeds 1000-1009 and the median errors "
        "grew about fourfold (docs/pipeline.md).",
    )
    icp_levelled: bool = Field(
        True,
        description="The fine ICP of the winner keeps both captures' up axes aligned (levels the winner, then moves "
        "only yaw and translation) when they agree under it to within level_max_tilt_deg and neither up is the "
        "camera's guess. Project choice (method.md §6 has no ICP): on noisy depth the 6-DOF ICP tilted "
        'the answer by 1.7-4.3° where the up axes agree to 0.1° (docs/pipeline.md, "Levelled ICP").',
    )
    level_max_tilt_deg: float = Field(
        10.0,
        gt=0,
        le=90,
        description="icp_levelled: the largest angle between the winner's rotated source up and the reference up "
        "for which the up axes are taken to describe the winner.",
    )
    icp_candidates: int = Field(6, ge=1, description="How many of the best-scoring hypotheses get the coarse ICP pass.")
    icp_coarse_distances_m: tuple[float, ...] = Field(
        (0.1, 0.05), description="Correspondence distances of the coarse pass."
    )
    icp_distances_m: tuple[float, ...] = Field(
        (0.05, 0.025), description="Correspondence distances of the fine pass on the winner."
    )
    icp_kernel_m: float | None = Field(
        None,
        gt=0,
        description="The levelled fine ICP (icp_levelled) weighs each correspondence by the Geman-McClure weight of "
        "its point-to-plane residual at this scale, metres; None: plain least squares. Set from "
        "noisy_icp_kernel_m for captures with noisy depth (prose.stages.registration.register.noise_scaled).",
    )
    noisy_icp_kernel_m: float | None = Field(
        0.01,
        gt=0,
        description="On captures whose depth noise scales the metre thresholds (noise scale s > 1), icp_kernel_m "
        "becomes this times s; None: no kernel there either. Project choice: started from the true transform on "
        "graded noise-x4 pairs the plain fine ICP drifted by up to 2.4°, 21 cm, this one by at most 0.4°, 4 cm; "
        "on the default suite's clean captures no kernel was better (median RRE 0.08° against 0.15°) "
        '(docs/pipeline.md, "Levelled ICP").',
    )
    icp_iterations: int = Field(15, ge=1, description="ICP iterations per distance.")
    icp_fine_iterations: int = Field(
        40,
        ge=1,
        description="Iterations per distance of the levelled fine ICP on the winner (icp_levelled; the robust kernel "
        "converges more slowly than plain least squares).",
    )
    icp_max_points: int = Field(5000, ge=6, description="ICP uses at most this many source points (evenly strided).")
    icp_coarse_max_points: int = Field(
        2000, ge=6, description="The coarse pass (run from several hypotheses) uses at most this many of them."
    )
    icp_voxel_m: float = Field(0.05, gt=0, description="Both clouds are downsampled to this for ICP.")
    support_distance_m: float = Field(
        0.2,
        gt=0,
        description="A matched pair supports a hypothesis when its T maps the source centroid this close to the "
        "reference centroid (tie-break, refinement).",
    )
    fallback_max_points: int = Field(
        20_000,
        ge=3,
        description="Full-cloud fallback: its voxel (fallback_voxel_m) grows by steps of 1.25x until each cloud has "
        "at most this many points, as the pairs' descriptor voxel does (a random subset of keypoints would break "
        "mutual matching). Project choice (method.md §6 sets no cap): bounds FPFH and the 33-D nearest-neighbour "
        "search on large clouds.",
    )
    fallback_threshold_factor: float = Field(
        1.5, gt=0, description="RANSAC inlier distance of the full-cloud fallback, in units of its (grown) voxel."
    )
