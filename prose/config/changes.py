"""Change detection between the two captures (``prose.stages.changes``), run by the finalize stage."""

from __future__ import annotations

from pydantic import Field

from prose.config.base import ConfigModel


class ChangesConfig(ConfigModel):
    """What counts as moved, removed and added (``prose.stages.changes`` module docstring).

    Lengths are in the geometry's units (metres for a metric capture).
    """

    enabled: bool = Field(True, description="Compute the result's changes block (moved / removed / added objects).")
    depth_tol_m: float = Field(
        0.08,
        gt=0,
        le=1.0,
        description="A point's place counts as seen in place by a frame of the other capture when that frame's depth "
        "at its pixel is within this of the point's own depth there; seen free (empty) when the frame saw farther.",
    )
    depth_tol_rel: float = Field(
        0.02,
        ge=0,
        le=0.5,
        description="Added to depth_tol_m per metre of depth (depth noise grows with distance).",
    )
    min_observed: float = Field(
        0.3,
        ge=0,
        le=1,
        description="Share of a node's points the other capture must have seen (in place or free) for the node to be "
        "in the shared region; below it the node is 'unobserved', never removed or added.",
    )
    min_free: float = Field(
        0.6,
        ge=0,
        le=1,
        description="Share of a node's seen points that must have been seen free for its place to count as vacated "
        "(removed, added, a moved object's old or new place).",
    )
    removed_min_free: float = Field(
        0.8,
        ge=0,
        le=1,
        description="Share of a removed or added node's seen points that must have been seen free (stricter than "
        "min_free: no pairing supports a removal, only the depth; thin parts and fragments of objects still there are "
        "seen past on part of their points).",
    )
    veto_observed: float = Field(
        0.1,
        ge=0,
        le=1,
        description="A place of a matched pair seen by the other capture on at least this share of its points, mostly "
        "in place (free share below min_free), says the object is still there: the pair is a wrong match, not a move.",
    )
    min_points: int = Field(
        100,
        ge=0,
        description="Nodes with fewer points are segmentation fragments too small to judge: never reported moved, "
        "removed or added (listed under 'small').",
    )
    overlay_m: float = Field(
        0.1, gt=0, le=1.0, description="Distance within which a matched pair's aligned points lie onto each other."
    )
    min_overlay: float = Field(
        0.3,
        ge=0,
        le=1,
        description="A matched pair is in place (not moved) when this share of either instance's points lies within "
        "overlay_m of the other's after the returned transform.",
    )
    part_gap_m: float = Field(
        0.1,
        gt=0,
        le=1.0,
        description="A vacated node within this of a moved object's node in the same capture is a part of that object "
        "(segmentation split it), folded into the move instead of reported removed or added.",
    )
    same_label: bool = Field(
        True,
        description="A matched pair that is not in place counts as moved only when its two nodes carry the same label "
        "(else it is taken for a wrong match, its nodes unmatched); leftovers pair only within one label. A false "
        "'moved' costs more than a missed one.",
    )
    repair_leftovers: bool = Field(
        True,
        description="Pair the nodes no match explains that look alike (the appearance score of the matcher section, "
        "above its min_score) as objects that moved, when one of the two places was seen vacated and neither seen "
        "occupied, as the matcher's pairs are judged.",
    )
    min_margin: float = Field(
        0.05,
        ge=0,
        le=1,
        description="A move is reported only when its two nodes look more alike (appearance score) than either looks "
        "like any other node that could have changed, by at least this: a look-alike elsewhere (another chair the "
        "other capture did not see) makes the pairing a guess, and a guessed 'moved' hides a true 'removed'.",
    )
    max_points: int = Field(
        2000, ge=50, le=100_000, description="Points per node tested (evenly strided), to bound the work on big nodes."
    )
