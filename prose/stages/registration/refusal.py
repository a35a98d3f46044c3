"""When registration refuses or falls back: which hypotheses are usable, which one wins, and why not.

method.md §6: the highest inlier ratio wins; when no hypothesis is usable (no matches, all
scores tiny) the full-cloud fallback runs and the result says so; a result is *valid* when a
non-degenerate transform is returned. This module holds those rules and the reasons the result
reports: :func:`usable` (>= 3 inliers, score >= ``min_score``, proper rotation),
:func:`select_winner`, the ambiguity refusal (:func:`ambiguity`, ``min_margin``: a project
addition) and where the furniture's appearance settles it instead (:func:`appearance_decides`),
:func:`why_fallback` and :func:`invalid`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from prose.config import RegistrationConfig
from prose.stages.registration.result import Hypothesis, Registration
from prose.transforms import is_proper_rigid, rotation_error_deg, transform_points


def usable(h: Hypothesis, conf: RegistrationConfig) -> bool:
    """At least 3 RANSAC inliers, a score of at least ``min_score``, a proper rigid transform."""
    return h.n_inliers >= 3 and h.score >= conf.min_score and is_proper_rigid(h.transform)


def select_winner(hypotheses: Sequence[Hypothesis], conf: RegistrationConfig) -> int | None:
    """Index of the winning hypothesis, None when none is usable (>= 3 inliers, score >=
    ``conf.min_score``, proper rigid transform). Highest inlier ratio wins; equal ratios (equal
    inlier counts) go to the one that aligns more matched pairs, then to the earlier one."""
    candidates = [i for i, h in enumerate(hypotheses) if usable(h, conf)]
    if not candidates:
        return None
    return max(candidates, key=lambda i: (hypotheses[i].score, hypotheses[i].n_support))


def ambiguity(
    winner: Hypothesis, hypotheses: Sequence[Hypothesis], centre: np.ndarray, conf: RegistrationConfig
) -> str | None:
    """Why the winner cannot be trusted, or None (always None when ``min_margin`` is None).

    A shapeless or symmetric scene lets several different transforms score about the same; the
    top score alone would then pick one at random. The winner must beat every hypothesis that
    is a different answer (rotations 10° or more apart, or the source centre placed 1 m or more
    apart) by the factor ``min_margin``. Smaller offsets are the same answer seen through a
    partial view (an instance slid along itself), not a rival. Nor may a usable rival fit the
    objects better by that factor (:func:`_objects_disagree`). centre: (3,) source point (the
    source cloud's mean) whose placement measures how far apart two answers are.
    """
    if conf.min_margin is None:
        return None
    rival = score_rival(winner, hypotheses, centre, conf.min_margin)
    if rival is not None:
        return (
            f"ambiguous: the best hypothesis (score {winner.score:.3f}, pair "
            f"{winner.reference_node}-{winner.source_node}) is within {conf.min_margin:g}x of a disagreeing one "
            f"(score {rival.score:.3f}, pair {rival.reference_node}-{rival.source_node}); the scene does not tell "
            "them apart"
        )
    return _objects_disagree(winner, objects_rival(winner, hypotheses, centre, conf))


def score_rival(
    winner: Hypothesis, hypotheses: Sequence[Hypothesis], centre: np.ndarray, margin: float
) -> Hypothesis | None:
    """The best-scoring different answer when the winner does not beat it by ``margin``, else None."""
    rivals = [h for h in hypotheses if h is not winner and _different(h, winner, centre)]
    rival = max(rivals, key=lambda h: h.score, default=None)
    return rival if rival is not None and winner.score < margin * rival.score else None


def objects_rival(
    winner: Hypothesis, hypotheses: Sequence[Hypothesis], centre: np.ndarray, conf: RegistrationConfig
) -> Hypothesis | None:
    """The usable different answer with the best objects ratio when it beats the winner's by
    ``min_margin`` (:func:`_objects_disagree`), else None (also when the vote has no objects ratio)."""
    mine = winner.scores.get("objects")
    if mine is None or conf.min_margin is None:
        return None
    rivals = [h for h in hypotheses if h is not winner and usable(h, conf) and _different(h, winner, centre)]
    best = max(rivals, key=lambda h: h.scores.get("objects", 0.0), default=None)
    if best is None or best.scores.get("objects", 0.0) <= conf.min_margin * mine:
        return None
    return best


def appearance_decides(
    winner: Hypothesis,
    hypotheses: Sequence[Hypothesis],
    centre: np.ndarray,
    colour_ratio: Callable[[np.ndarray], float],
    conf: RegistrationConfig,
) -> Hypothesis | None:
    """The hypothesis to return instead of refusing when the room's shape and its furniture
    disagree (:func:`_objects_disagree`), or None (refuse; always None without ``appearance_decides``).

    A 180°-turned box room lays the source's furniture near other furniture and walls of the
    reference, so its objects ratio keeps accidental inliers; the furniture's colours do not
    follow. The objects' favourite is returned when its colour-consistent objects ratio
    (``colour_ratio``, :class:`~prose.stages.registration.scoring.ObjectColourScorer`) beats that
    of every hypothesis that is a different answer from it by ``min_margin``. Only the disagreement
    is settled this way: a winner whose score is within the margin of a rival's stays refused.
    """
    if not conf.appearance_decides or conf.min_margin is None:
        return None
    if score_rival(winner, hypotheses, centre, conf.min_margin) is not None:
        return None
    favourite = objects_rival(winner, hypotheses, centre, conf)
    if favourite is None:
        return None
    mine = colour_ratio(favourite.transform)
    others = [colour_ratio(h.transform) for h in hypotheses if h is not favourite and _different(h, favourite, centre)]
    if mine <= 0.0 or mine <= conf.min_margin * max(others, default=0.0):
        return None
    favourite.scores["objects_colour"] = mine
    return favourite


def colours_prefer(
    winner: Hypothesis,
    hypotheses: Sequence[Hypothesis],
    centre: np.ndarray,
    colour_ratio: Callable[[np.ndarray], float],
    conf: RegistrationConfig,
) -> tuple[Hypothesis | None, str | None]:
    """Whether the furniture's colours overrule the winner (``colour_check``): ``(None, None)``
    when they do not, ``(h, None)`` when a different answer ``h`` is to be returned instead, and
    ``(None, reason)`` when the result is to be refused.

    The vote counts a source object point near *any* reference object point. A wrong answer
    that lays a partial source onto a stretch of the room with other furniture (a slide along a
    wall, a pair of similar objects), or a full-cloud fallback on noisy depth, can then score
    above the truth; the colours of the points it lays onto each other do not follow. When a
    usable different answer has a colour-consistent objects ratio (``colour_ratio``) above the
    winner's by ``min_margin``, the best such answer is returned if it beats every answer that
    is different from it by that margin too (as :func:`appearance_decides`), else the result is
    refused.
    """
    if not conf.colour_check or conf.min_margin is None:
        return None, None
    rivals = [h for h in hypotheses if h is not winner and usable(h, conf) and _different(h, winner, centre)]
    if not rivals:
        return None, None
    mine = colour_ratio(winner.transform)
    theirs = [colour_ratio(h.transform) for h in rivals]
    best = int(np.argmax(theirs))
    if theirs[best] <= conf.min_margin * mine:
        return None, None
    favourite = rivals[best]
    others = [mine] + [c for h, c in zip(rivals, theirs) if h is not favourite and _different(h, favourite, centre)]
    if favourite.reference_node is not None and theirs[best] > conf.min_margin * max(others):
        favourite.scores["objects_colour"] = theirs[best]
        return favourite, None
    return None, (
        f"ambiguous: the best hypothesis (score {winner.score:.3f}) lays fewer source object points onto reference "
        f"points of their colour (ratio {mine:.3f}) than a disagreeing one (score {favourite.score:.3f}, colour ratio "
        f"{theirs[best]:.3f}, pair {favourite.reference_node}-{favourite.source_node}); the furniture's colours "
        "disagree with the vote"
    )


def _different(h: Hypothesis, winner: Hypothesis, centre: np.ndarray) -> bool:
    """A different answer: rotations 10° or more apart, or the source centre 1 m or more apart."""
    angle = rotation_error_deg(h.transform[:3, :3], winner.transform[:3, :3])
    moved = np.linalg.norm(
        transform_points(h.transform, centre[None]) - transform_points(winner.transform, centre[None])
    )
    return bool(angle >= 10.0 or moved >= 1.0)


def _objects_disagree(winner: Hypothesis, best: Hypothesis | None) -> str | None:
    """The vote multiplies two inlier ratios, the whole clouds' and the objects' (scoring.py). A
    box room fits itself turned by 180°, so the cloud ratio can carry a turned answer past the
    margin while the objects' ratio prefers another: when a usable different answer (``best``,
    :func:`objects_rival`) beats the winner's objects ratio by ``margin``, the room's shape and
    its furniture disagree, and the result is refused rather than returned on the shape alone
    (unless the furniture's appearance settles it, :func:`appearance_decides`)."""
    if best is None:
        return None
    return (
        f"ambiguous: the best hypothesis (score {winner.score:.3f}) fits the objects less well (objects ratio "
        f"{winner.scores['objects']:.3f}) than a disagreeing one (score {best.score:.3f}, objects ratio "
        f"{best.scores['objects']:.3f}, pair {best.reference_node}-{best.source_node}); the room's shape and its "
        "furniture disagree"
    )


def why_fallback(pairs: list, hypotheses: list[Hypothesis], skipped: list, conf: RegistrationConfig) -> str:
    """Why the full-cloud fallback runs: no pairs, no pair hypothesis, or none scoring enough."""
    if not pairs:
        return "no matched pairs"
    if not hypotheses:
        more = ", ..." if len(skipped) > 1 else ""
        return f"none of the {len(pairs)} matched pairs made a hypothesis ({skipped[0][1]}{more})"
    best = max(hypotheses, key=lambda h: h.score)
    floor = (
        f"min_score {conf.min_score:g}"
        if best.score < conf.min_score
        else f"fallback_below_score {conf.fallback_below_score:g}"
    )
    return (
        f"no pair hypothesis reached {floor} (best {best.score:.3f} from pair "
        f"({best.reference_node}, {best.source_node}) of {len(hypotheses)} hypotheses)"
    )


def invalid(reason: str, score: float, hypotheses: list[Hypothesis], skipped: list) -> Registration:
    """The refused result: identity, ``valid`` False, ``reason`` says why."""
    return Registration(
        transform=np.eye(4),
        scale=1.0,
        valid=False,
        reason=reason,
        method="none",
        winner=None,
        score=score,
        hypotheses=hypotheses,
        supporting_pairs=[],
        skipped=skipped,
    )
