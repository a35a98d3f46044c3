"""The VLM matcher's queries in words and how their answers are read (method.md §5): the shared
marker namespace of a bin query, the bin / cross-bin and verification prompts with their answer
schemas, and the strict (fail-closed) readers of the answers. The rounds that send them are in
``prose.stages.correspondence.vlm_matcher``.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

from prose.models.vlm_types import Reply

BIN_SCHEMA = {
    "type": "array",
    "items": {
        "type": "object",
        "additionalProperties": False,
        "required": ["ref", "src"],
        "properties": {"ref": {"type": "integer"}, "src": {"type": "integer"}},
    },
}
SAME_SCHEMA = {
    "type": "object",
    "additionalProperties": False,
    "required": ["same"],
    "properties": {"same": {"type": "boolean"}},
}
DIFFERENT_SCHEMA = {
    "type": "object",
    "additionalProperties": False,
    "required": ["different"],
    "properties": {"different": {"type": "boolean"}},
}

SYSTEM = (
    "You compare objects between two captures of the same indoor room taken at different times. "
    "You answer with JSON only, exactly in the requested form."
)


def markers_for(reference_ids: list[int], source_ids: list[int]) -> dict[int, tuple[str, int]]:
    """Shared namespace of one query: REF nodes get 1..N, SRC nodes N+1..N+M, in the given order."""
    out = {i + 1: ("reference", int(n)) for i, n in enumerate(reference_ids)}
    out.update({len(reference_ids) + j + 1: ("source", int(n)) for j, n in enumerate(source_ids)})
    return out


def _id_list(markers: dict[int, tuple[str, int]], role: str) -> str:
    return ", ".join(str(m) for m, (r, _) in sorted(markers.items()) if r == role)


def bin_prompt(markers: dict[int, tuple[str, int]], cross: bool, views: str) -> str:
    """The per-bin (or cross-bin) question of method.md §5, in this project's words."""
    if views == "context":
        images = (
            "The image shows one wide frame of each capture, the REFERENCE capture on top and the SOURCE "
            "capture below; the objects in question are outlined in yellow and numbered."
        )
    else:
        images = (
            "Image 1 is a grid of crops of objects from the REFERENCE capture, each outlined in yellow with "
            "its number at the top-left. Image 2 is the same for the SOURCE capture. Image 3 shows one wide "
            "frame of each capture (reference on top, source below) with the same objects outlined and "
            "numbered, so you can see what surrounds them."
        )
    band = (
        "These objects were not matched by earlier questions and may sit at different heights."
        if cross
        else "All these objects sit in the same narrow band of height above the floor, so height "
        "does not tell them apart."
    )
    return "\n".join(
        [
            "Two captures of the same room were taken at different times; some objects were moved, removed or added.",
            images,
            band,
            f"Reference objects: {_id_list(markers, 'reference')}.",
            f"Source objects: {_id_list(markers, 'source')}.",
            "Find the reference objects that are the same physical object as a source object. Judge the object "
            "itself: its colour, material, shape, size and the things next to it. Never judge by the numbers, "
            "which were assigned arbitrarily.",
            "Most objects appear in only one of the two captures, so expect few matches or none. A wrong match "
            "does more harm than a missed one: leave out any pair you are not sure of.",
            "Use only the numbers listed above, a reference number with a source number, each number at most once.",
            'Answer with a JSON array only, for example [{"ref": 2, "src": 7}], or [] when nothing matches.',
        ]
    )


def verify_prompt(kind: str) -> str:
    """'Same?' (kind verify_same: true only when confident) or the negated 'different?'
    (verify_different: true when in doubt) for one pair image."""
    head = (
        "The left crop comes from the reference capture and the right crop from the source capture of the "
        "same room, taken at different times; each shows one object outlined in yellow. "
    )
    # The two questions lean opposite ways (method.md §5): "same?" wants confidence before a yes,
    # "different?" takes any doubt as a yes, so a pair survives only when both leanings agree.
    if kind == "verify_same":
        return head + (
            "Is the outlined object on the left the same physical object as the outlined object on the "
            "right (the very same item, possibly seen from another side or moved), not merely a similar "
            "one? Say true only when you are confident that it is the very same item; when you are unsure, "
            'say false. Answer with JSON only: {"same": true} or {"same": false}.'
        )
    return head + (
        "Are the two outlined objects different physical objects (two distinct items, even if they look "
        "alike)? When you are in any doubt, say true. "
        'Answer with JSON only: {"different": true} or {"different": false}.'
    )


def read_pairs(value: Any, markers: dict[int, tuple[str, int]]) -> tuple[list[tuple[int, int]], list[dict]]:
    """Candidate (reference node, source node) pairs of one bin answer, and the items rejected (with why).

    ``value``: the parsed answer. Not a list: nothing is accepted. Items must be objects with
    integer ``ref`` (a listed reference marker) and ``src`` (a listed source marker); a marker used
    by more than one item rejects all of them.
    """
    if not isinstance(value, list):
        return [], [{"item": value, "why": "answer is not a JSON array"}]
    good, rejected = [], []
    for item in value:
        ref = item.get("ref") if isinstance(item, dict) else None
        src = item.get("src") if isinstance(item, dict) else None
        if not (isinstance(ref, int) and isinstance(src, int)) or isinstance(ref, bool) or isinstance(src, bool):
            rejected.append({"item": item, "why": "not an object with integer ref and src"})
        elif markers.get(ref, ("", 0))[0] != "reference" or markers.get(src, ("", 0))[0] != "source":
            rejected.append(
                {"item": item, "why": "ref must be a listed reference number and src a listed source number"}
            )
        else:
            good.append((ref, src))
    uses = Counter([r for r, _ in good] + [s for _, s in good])
    pairs = []
    for ref, src in good:
        if uses[ref] > 1 or uses[src] > 1:
            rejected.append({"item": {"ref": ref, "src": src}, "why": "a number used more than once"})
        else:
            pairs.append((markers[ref][1], markers[src][1]))
    return pairs, rejected


def read_verdict(reply: Reply | None, key: str) -> bool | None:
    """The boolean ``key`` of a verification answer; None (reject) for anything else."""
    value = reply.value if reply is not None else None
    if isinstance(value, dict) and isinstance(value.get(key), bool):
        return value[key]
    return None
