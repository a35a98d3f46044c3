"""Stage 2, object listing (method.md §2): the names of the objects a VLM sees in one capture.

A subsample of the frames (evenly spaced, the sharpest of each window) goes to the VLM in
batches that fit the server's image limit; each batch answers a JSON list of names. The prompt
asks for *selection*, not exhaustive detection, and carries the five additions of method.md §2,
each switchable in :class:`~prose.config.ListingConfig` (for the ablation). The batches' names
are normalised (case, whitespace, plural → singular), de-duplicated, stripped of structural
classes and capped; names more batches agree on come first.

A batch whose answer cannot be parsed is asked again; one that still fails, or whose answer the
client reports failed for another reason (cut off at the token budget, a refusal, reasoning only:
``prose.models.vlm_types.FAILURES``), is reported in the artifact (``failures``, and
``failed_queries`` by reason), never dropped silently. No usable list at all fails the stage with
:class:`ListingError`, naming the server, the model and the last error.

Artifact ``listing.json`` (:class:`Listing`).
"""

from __future__ import annotations

import asyncio
import json
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from prose.config import ListingConfig, VLMConfig
from prose.io.artifacts import write_json
from prose.io.capture import Capture
from prose.io.frames import Frames
from prose.models.vlm import make_vlm
from prose.models.vlm_types import VLM, Image, Query, VLMError

SCHEMA_VERSION = 1

#: The answer every batch must give: a list of names.
ANSWER_SCHEMA = {"type": "array", "items": {"type": "string"}}


class ListingError(VLMError):
    """The listing stage got no usable object list; the message names server, model, last error."""


# ---------------------------------------------------------------------------------------------
# Frames
# ---------------------------------------------------------------------------------------------


def sharpness(image: np.ndarray) -> float:
    """Variance of the 4-neighbour Laplacian of the grey image; ``image``: (H, W, 3) uint8 RGB.
    Higher is sharper (motion blur flattens the second derivative)."""
    g = np.asarray(image, np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    if min(g.shape) < 3:
        return 0.0
    lap = g[1:-1, :-2] + g[1:-1, 2:] + g[:-2, 1:-1] + g[2:, 1:-1] - 4.0 * g[1:-1, 1:-1]
    return float(lap.var())


def select_frames(images: Frames, n: int, prefer_sharp: bool = True) -> list[int]:
    """Indices of ``n`` frames of ``images`` (F, H, W, 3), increasing.

    The capture is cut into ``n`` equal windows of consecutive frames; with ``prefer_sharp``
    each window gives its sharpest frame (first one on ties), otherwise the frames are
    ``round(linspace(0, F - 1, n))``. Every frame when ``F <= n``."""
    f = int(images.shape[0])
    if f <= n:
        return list(range(f))
    if not prefer_sharp:
        return [int(i) for i in np.round(np.linspace(0, f - 1, n))]
    edges = np.linspace(0, f, n + 1).astype(int)
    picked = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        scores = [sharpness(images[i]) for i in range(lo, hi)]
        picked.append(int(lo + int(np.argmax(scores))))
    return picked


def split_batches(frames: list[int], batch_size: int) -> list[list[int]]:
    """``frames`` dealt into ``ceil(len / batch_size)`` batches of near-equal size, interleaved
    (batch b gets frames b, b + k, b + 2k, ...): every request sees the whole capture, which the
    scene prior needs, and agreement between batches then measures confidence, not coverage."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    k = max(1, -(-len(frames) // batch_size))
    return [frames[b::k] for b in range(k) if frames[b::k]]


# ---------------------------------------------------------------------------------------------
# Names
# ---------------------------------------------------------------------------------------------

# Plural forms no suffix rule gets right, and words whose final s is not a plural.
_IRREGULAR = dict(
    pair.split(":")
    for pair in (
        "people:person men:man women:woman children:child feet:foot teeth:tooth mice:mouse geese:goose cacti:cactus "
        "shelves:shelf knives:knife leaves:leaf loaves:loaf halves:half scarves:scarf wolves:wolf wives:wife "
        "potatoes:potato tomatoes:tomato volcanoes:volcano heroes:hero echoes:echo movies:movie cookies:cookie "
        "pies:pie ties:tie buses:bus lenses:lens canvases:canvas gases:gas menus:menu quizzes:quiz indices:index "
        "matrices:matrix"
    ).split()
)
_INVARIANT = set(
    (
        "glasses sunglasses eyeglasses scissors headphones earphones pants trousers jeans shorts tongs pliers "
        "binoculars goggles tweezers clothes series species news sheep fish deer aircraft lens canvas atlas gas bus "
        "chaos bias stairs electronics"
    ).split()
)
_COUNT_WORDS = set(
    (
        "a an the some several many multiple various two three four five six seven eight nine ten pair pairs set sets"
    ).split()
)


def singular(word: str) -> str:
    """The singular of one lower-case English noun (a small rule set with exceptions:
    couches → couch, boxes → box, (book)shelves → (book)shelf, batteries → battery, glasses stays
    glasses (eyewear, plural only), mattress stays mattress)."""
    if word in _INVARIANT:
        return word
    if word in _IRREGULAR:
        return _IRREGULAR[word]
    for plural, one in _IRREGULAR.items():  # compounds: bookshelves, penknives
        if len(plural) >= 5 and word.endswith(plural):
            return word[: -len(plural)] + one
    if len(word) < 3 or not word.endswith("s"):
        return word
    if word.endswith(("ss", "us", "is")):
        return word
    if word.endswith("ies"):
        return word[:-3] + "y"
    if word.endswith(("sses", "xes", "ches", "shes", "zzes")):
        return word[:-2]
    return word[:-1]


def _head_index(words: list[str]) -> int:
    """Index of the head noun of a name's words: the last word, or the one before "of"."""
    return words.index("of") - 1 if "of" in words[1:] else len(words) - 1


def normalize_name(name: str) -> str:
    """A listed name as the stage stores it: lower case, single spaces, no quotes, no
    parenthetical remark, no leading article or count, head noun singular ("2 Coffee  Tables"
    → "coffee table", "chests of drawers" → "chest of drawers"). Empty when nothing is left."""
    text = re.sub(r"\([^)]*\)", " ", str(name).lower().replace("_", " "))
    text = re.sub(r"[^\w\s'&/-]", " ", text)
    words = [w.strip("'&/-") for w in text.split()]
    words = [w for w in words if w]
    while words and (words[0] in _COUNT_WORDS or words[0].isdigit() or words[0] == "of"):
        words = words[1:]
    if not words:
        return ""
    head = _head_index(words)
    words[head] = singular(words[head])
    return " ".join(words)


def head_noun(name: str) -> str:
    """The word a normalised name is about: the last word, or the one before "of"."""
    words = name.split()
    return words[_head_index(words)]


#: Words beside a body part that make it a person's ("left hand", "a person's arm", "hand of a man").
_PERSON_WORDS = (
    set(
        (
            "human person person's people's man man's woman woman's child child's someone's my his her their left "
            "right bare of"
        ).split()
    )
    | _COUNT_WORDS
)


def is_excluded(name: str, structural: set[str], body_parts: set[str]) -> bool:
    """Whether a normalised name is not an object to list: structure, people or pets (the name
    or its head noun is in ``structural``), or a person's body part (the head noun is in
    ``body_parts`` and every other word names a person or a side: "hand", "left hand", "hand of
    a person"; not "robotic arm", "chair leg"; "hand dryer" is a dryer)."""
    words = name.split()
    i = _head_index(words)
    if name in structural or words[i] in structural:
        return True
    return words[i] in body_parts and all(w in _PERSON_WORDS for w in words[:i] + words[i + 1 :])


def merge_names(
    batches: list[list[str]], max_objects: int, excluded: tuple[str, ...] = (), body_parts: tuple[str, ...] = ()
) -> tuple[list[str], list[dict]]:
    """Merge the raw name lists of several batches into one list, and say what was dropped.

    Names are normalised and de-duplicated; a name :func:`is_excluded` by ``excluded`` (structure,
    people, pets) and ``body_parts`` goes. The rest is ordered by the number of batches naming it
    (most first), then by first mention (batch order, then position), and capped at ``max_objects``.
    Returns (names, dropped: [{name, why}] with why "structural", "empty" or "over the cap")."""
    excluded_set = {normalize_name(e) for e in excluded}
    parts_set = {normalize_name(e) for e in body_parts}
    count: dict[str, int] = {}
    first: dict[str, tuple[int, int]] = {}
    dropped: list[dict] = []
    for b, raw_names in enumerate(batches):
        seen = set()
        for pos, raw in enumerate(raw_names):
            name = normalize_name(raw)
            if not name:
                dropped.append({"name": str(raw), "why": "empty"})
                continue
            if is_excluded(name, excluded_set, parts_set):
                if name not in {d["name"] for d in dropped}:
                    dropped.append({"name": name, "why": "structural"})
                continue
            if name in seen:
                continue
            seen.add(name)
            count[name] = count.get(name, 0) + 1
            first.setdefault(name, (b, pos))
    ranked = sorted(count, key=lambda n: (-count[n], first[n]))
    dropped += [{"name": n, "why": "over the cap"} for n in ranked[max_objects:]]
    return ranked[:max_objects], dropped


# ---------------------------------------------------------------------------------------------
# Prompt
# ---------------------------------------------------------------------------------------------

_TASK = (
    "The {n} images are frames of one video recorded while walking through an indoor space. "
    "Name the physical objects you can see in them. Each name is later used to find and track "
    "that object in the video, so pick concrete, separate things a person could point at, not "
    "parts of objects, materials, surfaces or areas. Use a short everyday name of one to three "
    "words, in the singular, and name each kind of object only once even when there are several "
    "of it. Some frames are blurred by motion: when an object is still recognisable, give your "
    "best guess."
)

#: The five additions of method.md §2, keyed by their ListingConfig switch, in prompt order.
PROMPT_ADDITIONS = {
    "landmark_salience": (
        "Give priority to the objects that define the place and would let someone recognise "
        "it again: furniture, appliances, fixtures and other medium to large items. Small "
        "things still belong in the list when they are distinctive, such as a wall clock, a "
        "potted plant or a framed picture."
    ),
    "static_rigid": (
        "Only list things that stay where they are and keep their shape. Leave out people, hands, "
        "pets and anything else that moves by itself, and leave out the bare structure of the room: "
        "walls, floor and ceiling."
    ),
    "hallucination_guard": (
        "Only list what is really in the frames. Do not add variants or sub-types of an object "
        "you already named, and do not add objects just because they are common in such places. "
        "A short list of objects you are sure about is better than a long one with doubtful "
        "entries; stop when the clear objects run out instead of filling the list up to the limit."
    ),
    "occlusion_recovery": (
        "Do include objects that appear in only a few frames, that are partly hidden behind other "
        "things or cut off by the image border, or that are in poor light, as long as you can tell "
        "what they are."
    ),
    "scene_prior": (
        "Before you answer, decide for yourself what kind of room this is (a kitchen, an office, a "
        "bedroom, ...). Use that to recognise the objects such a room usually holds, and include those "
        "of them that are visible in the frames."
    ),
}

_FORMAT = (
    "List at most {cap} objects. Answer with a JSON list of strings and nothing else, for example "
    '["sofa", "floor lamp", "bookshelf"].'
)


def build_prompt(conf: ListingConfig, n_images: int) -> str:
    """The user text of one listing request: the task, each enabled addition, the answer format
    (paragraphs separated by blank lines)."""
    paragraphs = [_TASK.format(n=n_images)]
    paragraphs += [text for key, text in PROMPT_ADDITIONS.items() if getattr(conf, key)]
    paragraphs.append(_FORMAT.format(cap=conf.max_objects))
    return "\n\n".join(paragraphs)


# ---------------------------------------------------------------------------------------------
# Artifact
# ---------------------------------------------------------------------------------------------


@dataclass
class Listing:
    """The listing artifact of one capture.

    names:    the object names, normalised, at most ``max_objects``, most agreed-on first.
    frames:   capture frame indices sent to the VLM, increasing.
    batches:  per request batch: ``{frames, names (raw answer), usable, calls: [Reply.record()
              or {"error", "failure": "transport"}], error, failure}``.
    failures: the batches that gave no usable answer: ``{batch, frames, error, failure}``
              (``failure``: the reason of its last call, ``prose.models.vlm_types.FAILURES``).
    dropped:  names removed while merging: ``{name, why}``.
    server / model: where the answers came from; prompt: the text of the first batch's request.
    """

    names: list[str]
    frames: list[int]
    batches: list[dict]
    failures: list[dict] = field(default_factory=list)
    dropped: list[dict] = field(default_factory=list)
    server: str = ""
    model: str = ""
    prompt: str = ""
    backend: str = "vlm"

    @property
    def failed_queries(self) -> dict[str, int]:
        """The calls without a usable answer, by reason (every call of every batch, re-asks included)."""
        return dict(sorted(Counter(c["failure"] for b in self.batches for c in b["calls"] if c.get("failure")).items()))

    def to_json(self) -> dict:
        return {
            "schema_version": SCHEMA_VERSION,
            "backend": self.backend,
            "server": self.server,
            "model": self.model,
            "names": list(self.names),
            "frames": [int(f) for f in self.frames],
            "prompt": self.prompt,
            "batches": self.batches,
            "failures": self.failures,
            "failed_queries": self.failed_queries,
            "dropped": self.dropped,
        }

    def save(self, directory: str | Path) -> None:
        write_json(Path(directory) / "listing.json", self.to_json())

    @classmethod
    def load(cls, directory: str | Path) -> Listing:
        doc = json.loads((Path(directory) / "listing.json").read_text())
        return cls(
            doc["names"],
            doc["frames"],
            doc["batches"],
            doc["failures"],
            doc["dropped"],
            doc["server"],
            doc["model"],
            doc["prompt"],
            doc["backend"],
        )


# ---------------------------------------------------------------------------------------------
# Stage
# ---------------------------------------------------------------------------------------------


def _limits(vlm: VLM) -> VLMConfig:
    """The client's vlm section (image limit, image size), or the defaults for a VLM without one."""
    conf = getattr(vlm, "conf", None)
    return conf if isinstance(conf, VLMConfig) else VLMConfig()


async def _ask_batch(conf: ListingConfig, vlm: VLM, capture: Capture, frames: list[int], vconf: VLMConfig) -> dict:
    """One batch: ask, re-ask while the answer is unusable (``reask_unusable`` times)."""
    images = [
        Image.from_array(capture.images[i], long_side=vconf.image_long_side, quality=vconf.jpeg_quality) for i in frames
    ]
    query = Query(
        prompt=build_prompt(conf, len(frames)),
        kind="listing",
        images=images,
        schema=ANSWER_SCHEMA,
        max_tokens=conf.max_tokens,
        context={"capture": capture.name, "frames": list(frames)},
    )
    record: dict[str, Any] = {
        "frames": list(frames),
        "names": None,
        "usable": False,
        "calls": [],
        "error": None,
        "failure": None,
    }
    for _ in range(1 + conf.reask_unusable):
        try:
            reply = await vlm.ask(query)
        except VLMError as exc:  # the client has retried already; asking again would repeat that
            record["calls"].append({"error": str(exc), "failure": exc.failure})
            record.update(error=str(exc), failure=exc.failure)
            break
        record["calls"].append(reply.record())
        if reply.value is not None:
            record.update(names=list(reply.value), usable=True, error=None, failure=None)
            break
        record.update(error=f"unusable answer: {reply.parse_error}", failure=reply.failure)
        if reply.failure != "unparseable":  # the client has asked again where that can help
            break
    return record


def _server_of(vlm: VLM) -> tuple[str, str]:
    conf = getattr(vlm, "conf", None)
    return (
        str(getattr(vlm, "url", None) or getattr(conf, "base_url", "") or vlm.name),
        str(getattr(conf, "model", None) or vlm.name),
    )


async def run_async(conf: ListingConfig, vlm: VLM, capture: Capture, vlm_conf: VLMConfig | None = None) -> Listing:
    """List the objects of ``capture`` (images (F, H, W, 3) uint8) with ``vlm``; all batches are
    asked concurrently (the client bounds the concurrency). ``vlm_conf``: image limit and size
    (default: the client's own section, else the defaults). Raises :class:`ListingError` when
    no batch gives a usable answer, or the usable answers name no object."""
    vconf = vlm_conf or _limits(vlm)
    frames = select_frames(capture.images, conf.frames, conf.prefer_sharp)
    batches = split_batches(frames, min(conf.batch_size, vconf.max_images_per_request))
    records = await asyncio.gather(*(_ask_batch(conf, vlm, capture, b, vconf) for b in batches))
    failures = [
        {"batch": i, "frames": r["frames"], "error": r["error"], "failure": r["failure"]}
        for i, r in enumerate(records)
        if not r["usable"]
    ]
    server, model = _server_of(vlm)
    where = f"listing of capture {capture.name!r}: the VLM at {server} (model {model})"
    if len(failures) == len(records):
        raise ListingError(
            f"{where} gave no usable object list in {len(records)} batch(es); last error: {failures[-1]['error']}"
        )
    usable = [r["names"] for r in records if r["usable"]]
    names, dropped = merge_names(usable, conf.max_objects, conf.excluded_classes, conf.excluded_body_parts)
    if not names:
        raise ListingError(
            f"{where} listed no objects besides structure (dropped: {', '.join(d['name'] for d in dropped) or 'none'})"
        )
    return Listing(names, frames, list(records), failures, dropped, server, model, build_prompt(conf, len(batches[0])))


def run(conf: ListingConfig, vlm_conf: VLMConfig, capture: Capture) -> Listing:
    """:func:`run_async` with a client built from ``vlm_conf`` (opened and closed here)."""

    async def go() -> Listing:
        async with make_vlm(vlm_conf) as vlm:
            return await run_async(conf, vlm, capture)

    return asyncio.run(go())
