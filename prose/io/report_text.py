"""The words and tables of the HTML report (:mod:`prose.io.report`), from the result document
alone: the verdict (why the winner won, or why the registration was refused), the hypotheses
table and the stage timings."""

from __future__ import annotations

import numpy as np

from prose.transforms import rotation_angle_deg

#: Plain-language hints for a refused registration, by a phrase its reason contains.
_HINTS = (
    (
        "no matched pairs",
        "The matcher found no object that both captures show. The captures may not overlap, or what they share "
        "was not segmented into objects: capture more of the same part of the room.",
    ),
    (
        "ambiguous",
        "Several different placements of the source explain the scene about equally well, as in a symmetric or "
        "bare room; PROSE does not guess between them. Capture more of the room's distinctive furniture.",
    ),
    (
        "reached",
        "No placement of the source lays enough of it onto the reference: the captures probably share too little "
        "of the room, or the matched objects are not the same ones.",
    ),
)


def _pair(document: dict, ref: int | None, src: int | None) -> str:
    if ref is None or src is None:
        return "the whole clouds"
    labels = {
        role: {n["id"]: n["label"] for n in document["scene_graphs"][role]["nodes"]} for role in ("reference", "source")
    }
    return f"reference #{ref} ({labels['reference'].get(ref, '?')}) ↔ source #{src} ({labels['source'].get(src, '?')})"


def _changes_sentence(document: dict) -> str:
    ch = document.get("changes") or {}
    if not ch.get("evaluated"):
        return f"Changes were not evaluated: {ch.get('reason') or 'no change detection in this result'}."
    n_unobs = sum(len(v) for v in ch["unobserved"].values())
    return (
        f"Between the captures {len(ch['moved'])} object(s) moved, {len(ch['removed'])} were removed and "
        f"{len(ch['added'])} added; {n_unobs} node(s) lie where the other capture did not look, so nothing is "
        "said about them."
    )


def _motion_sentence(document: dict) -> str:
    tr = document["transform"]
    T = np.asarray(tr["matrix"], float)
    angle = rotation_angle_deg(T[:3, :3] / tr["scale"])
    text = f"The transform turns the source by {angle:.1f}° and shifts it by {np.linalg.norm(T[:3, 3]):.2f} m"
    if tr["scale_estimated"]:
        text += f", and scales it by {tr['scale']:.3f} (the captures' scales were estimated: Sim(3))"
    return text + "."


def verdict(document: dict) -> dict:
    """{"valid", "headline", "paragraphs"}: what the result is and why, in words."""
    reg = document["registration"]
    hyps = hypothesis_rows(document)
    if not document["valid"]:
        reason = document["reason"] or "no usable hypothesis"
        hint = next((h for key, h in _HINTS if key in reason), "")
        return {
            "valid": False,
            "headline": "Refused: no transform is returned",
            "paragraphs": [
                f"PROSE refused to register the source onto the reference because {reason}.",
                *([hint] if hint else []),
                f"{len(hyps)} hypotheses were scored; the best reached an inlier ratio of {reg.get('score', 0):.3f}. "
                "Without a transform, no place of one capture can be found in the other, so no change is reported.",
            ],
        }
    ranked = sorted(hyps, key=lambda h: -h["score"])
    if reg["method"] == "fallback":
        first = (
            f"No matched pair gave a usable hypothesis ({document['reason']}), so PROSE registered the two whole "
            f"clouds instead; under that transform {reg['score']:.0%} of the source cloud lands on the reference."
        )
    else:
        ref, src = reg["winner"]
        first = (
            f"The winning hypothesis comes from the matched pair {_pair(document, ref, src)}: under its transform "
            f"{reg['score']:.0%} of the source cloud lands within reach of the reference cloud, the highest inlier "
            f"ratio of the {len(hyps)} hypotheses."
        )
        rival = next((h for h in ranked if not h["winner"] and h["pair"] != [ref, src]), None)
        if rival is not None:
            first += f" The best other pair, {_pair(document, *rival['pair'])}, reached {rival['score']:.0%}."
    n_sup = sum(bool(m["selected"]) for m in document["correspondences"])
    support = (
        f"{n_sup} of the {len(document['correspondences'])} correspondences agree with it: their objects land on "
        "each other under this transform."
    )
    return {
        "valid": True,
        "headline": "Registered: the source capture is placed in the reference frame",
        "paragraphs": [first, support, _motion_sentence(document), _changes_sentence(document)],
    }


def hypothesis_rows(document: dict) -> list[dict]:
    """One row per hypothesis: name (the pair, or "fallback"), kind, pair, score, inliers,
    supporting pairs, and whether it is the one the result returns."""
    reg = document["registration"]
    hyps = reg.get("hypotheses", [])
    rows = []
    for h in hyps:
        pair = [h["reference_node"], h["source_node"]]
        name = "fallback" if pair[0] is None else f"{pair[0]}–{pair[1]}"
        rows.append(
            {
                "name": f"{name} ({h['kind']})",
                "kind": h["kind"],
                "pair": pair,
                "score": float(h["score"]),
                "n_inliers": int(h["n_inliers"]),
                "n_support": int(h["n_support"]),
                "winner": False,
            }
        )
    if document["valid"]:
        if reg["method"] == "fallback":
            mine = [r for r in rows if r["pair"][0] is None]
        else:
            mine = [r for r in rows if r["pair"] == list(reg["winner"] or [])]
        if mine:
            max(mine, key=lambda r: r["score"])["winner"] = True
    return rows


def timing_rows(timings: dict) -> list[dict]:
    """[{"stage", "who" ("reference" | "source" | "pair"), "seconds"}] of the document's
    ``timings_s`` (the total left out)."""
    rows = []
    for key, value in timings.items():
        if isinstance(value, dict):
            rows += [{"stage": s, "who": key, "seconds": float(v)} for s, v in value.items()]
        elif key != "total":
            rows.append({"stage": key, "who": "pair", "seconds": float(value)})
    return rows
