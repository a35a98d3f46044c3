"""Stage 5 with a VLM (method.md §5): height bins, shared-namespace Set-of-Marks queries, the
cross-bin pass, two-question verification and one-to-one resolution. Backends ``vlm`` (an
OpenAI-compatible server, ``prose.models.vlm``) and ``simulated`` (``prose.eval.vlm_sim``, found
through its entry point: ``prose.stages.correspondence.vlm_backends``) run this same code and
differ only in who answers the queries. The prompts and answer readers are in
``prose.stages.correspondence.prompts``.

Four kinds of query. No request waits for more than the one answer it depends on (the client
bounds its own concurrency), so every chain of dependent requests is at most four long and the
wall time of the stage is about four VLM latencies plus rendering, whatever the number of bins or
candidates (``VLMMatcher.match`` gives the order):

1. **bins** — one query per queried height bin (``prose.stages.correspondence.height_bins``): a REF crop grid, a SRC
   crop grid and the context image (``prose.stages.correspondence.set_of_marks``), REF markers ``1..N`` and SRC
   markers ``N+1..N+M``; the answer is a JSON array of ``{"ref": id, "src": id}``;
2. **cross_bin** — the catch-all pass over every node no bin query returned: each unmatched
   reference node is shown with each unmatched source node, in batches of at most
   ``cross_bin_max_nodes`` nodes per capture (fewer when a crop grid would outgrow the image
   budget, ``set_of_marks.grid_capacity``), one query per pair of batches, all sent at once;
3. **verify_same** — per candidate, the two crops side by side: "the same physical object?";
4. **verify_different** — for the pairs answered yes: "different objects?". A pair is kept only
   when the answers agree (yes, then no).

Answers are read strictly (fail closed): an answer that is not the requested JSON rejects the
whole query; an item with an unlisted id, an id of the wrong capture or an id used twice is
dropped; a verification answer without the boolean rejects the pair. A query without a value
counts as no answer, whatever the reason (``prose.models.vlm_types.FAILURES``: cut off at the
token budget, refused, reasoning only, unparseable, or failed for good at the transport,
:class:`~prose.models.vlm_types.VLMError`); each is recorded with its reason and counted in
``info["failed_queries"]``. When every bin query fails at the transport, the stage raises.

One-to-one: verified pairs are ranked by the share of the queries showing both nodes that
proposed them; a node keeps its best-supported partner, and equally supported rivals for a node
are all dropped (a wrong match is worse than a missed one).

Everything is recorded in ``correspondence.json`` ``info`` (docs/artifacts.md); the images are
written next to it only when an artifact directory is given.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections import Counter
from collections.abc import Coroutine
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from prose.config import MatcherConfig, VLMConfig
from prose.models.vlm_types import VLM, Image, Query, Reply, VLMError
from prose.stages.correspondence.candidates import Candidate, batches, resolve_one_to_one
from prose.stages.correspondence.correspondences import IMAGE_DIR, Correspondences, Match, consistent_subset
from prose.stages.correspondence.height_bins import HeightBin, height_bins, single_bin
from prose.stages.correspondence.prompts import (
    BIN_SCHEMA,
    DIFFERENT_SCHEMA,
    SAME_SCHEMA,
    SYSTEM,
    bin_prompt,
    markers_for,
    read_pairs,
    read_verdict,
    verify_prompt,
)
from prose.stages.correspondence.set_of_marks import CaptureView, Renderer, grid_capacity
from prose.stages.correspondence.vlm_backends import make_backend_vlm

_T = TypeVar("_T")
ROUNDS = ("bins", "cross_bin", "verify_same", "verify_different")


@dataclass
class Ask:
    """One query and what reading its answer needs; ``reply`` / ``error`` once asked."""

    name: str
    query: Query
    markers: dict[int, tuple[str, int]] = field(default_factory=dict)
    pair: tuple[int, int] | None = None
    files: list[str] = field(default_factory=list)
    reply: Reply | None = None
    error: str | None = None  # why there is no value (the transport's error, or the reply's reason)
    failure: str | None = None  # then its reason, one of prose.models.vlm_types.FAILURES
    parsed: dict = field(default_factory=dict)
    span: tuple[float, float] = (0.0, 0.0)  # sent, answered: seconds from the start of the queries
    after: list[str] = field(default_factory=list)  # the queries whose answers this one needed

    @property
    def phase(self) -> str:
        """The entry of ROUNDS this query counts under."""
        return "bins" if self.query.kind == "bin" else self.query.kind

    def record(self) -> dict:
        return {
            "name": self.name,
            "kind": self.query.kind,
            "prompt": self.query.prompt,
            "markers": {str(m): [r, n] for m, (r, n) in sorted(self.markers.items())},
            "pair": list(self.pair) if self.pair else None,
            "images": self.files,
            "sent_s": round(self.span[0], 4),
            "answered_s": round(self.span[1], 4),
            "after": self.after,
            "reply": self.reply.record() if self.reply is not None else None,
            "failure": self.failure,
            "error": self.error,
            **self.parsed,
        }


class VLMMatcher:
    """The four rounds over one pair of captures (module docstring)."""

    def __init__(
        self,
        conf: MatcherConfig,
        vlm: VLM,
        reference: CaptureView,
        source: CaptureView,
        long_side: int = 1024,
        quality: int = 88,
    ):
        self.conf, self.vlm = conf, vlm
        self.graphs = {"reference": reference.graph, "source": source.graph}
        self.render_s = self.render_cpu_s = 0.0
        with self.rendering():
            self.renderer = Renderer(reference, source, conf.crop_px, conf.crop_padding, conf.image_pixels, long_side)
        self.quality, self.long_side = quality, long_side
        self.images: dict[str, Image] = {}  # artifact file name -> encoded image
        self.asks: list[Ask] = []
        self.t0 = time.perf_counter()

    def _encode(self, name: str, rgb: np.ndarray) -> Image:
        if name not in self.images:
            image = Image.from_array(rgb, self.long_side, self.quality)
            image.data_url()  # base64 now, as part of rendering, not inside the round that sends it
            self.images[name] = image
        return self.images[name]

    def bins(self) -> list[HeightBin]:
        ref_h = [n.height for n in self.graphs["reference"].nodes]
        src_h = [n.height for n in self.graphs["source"].nodes]
        if not self.conf.use_bins:
            return single_bin(ref_h, src_h)
        return height_bins(ref_h, src_h, self.conf.bins, self.conf.bin_alpha)

    @contextmanager
    def rendering(self):
        """Adds the wall and CPU time of the block to ``render_s`` / ``render_cpu_s``."""
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self.render_s += time.perf_counter() - t0
            self.render_cpu_s += time.process_time() - c0

    def group_ask(self, name: str, kind: str, ref_ids: list[int], src_ids: list[int]) -> Ask | None:
        """A bin or cross-bin query over these nodes (None when the views show no node of a side)."""
        with self.rendering():
            return self._group_ask(name, kind, ref_ids, src_ids)

    def _group_ask(self, name: str, kind: str, ref_ids: list[int], src_ids: list[int]) -> Ask | None:
        markers = markers_for(ref_ids, src_ids)
        ref_m = [(m, n) for m, (r, n) in markers.items() if r == "reference"]
        src_m = [(m, n) for m, (r, n) in markers.items() if r == "source"]
        context, shown = self.renderer.context(ref_m, src_m)
        files = [f"{IMAGE_DIR}/{name}-context.jpg"]
        if self.conf.views == "context":  # only what the context frames show can be asked about
            markers = markers_for([n for m, n in ref_m if m in shown], [n for m, n in src_m if m in shown])
            ref_m = [(m, n) for m, (r, n) in markers.items() if r == "reference"]
            src_m = [(m, n) for m, (r, n) in markers.items() if r == "source"]
            if not ref_m or not src_m:
                return None
            context, _ = self.renderer.context(ref_m, src_m)
            images = [self._encode(files[0], context)]
        else:
            files = [f"{IMAGE_DIR}/{name}-reference.jpg", f"{IMAGE_DIR}/{name}-source.jpg"] + files
            images = [
                self._encode(files[0], self.renderer.grid("reference", ref_m, "REFERENCE objects")),
                self._encode(files[1], self.renderer.grid("source", src_m, "SOURCE objects")),
                self._encode(files[2], context),
            ]
        query = Query(
            bin_prompt(markers, kind == "cross_bin", self.conf.views),
            kind,
            images,
            BIN_SCHEMA,
            {"markers": {str(m): [r, n] for m, (r, n) in markers.items()}, "views": self.conf.views},
            SYSTEM,
            max_tokens=512,
        )
        return Ask(name, self._prepared(query), markers, files=files)

    def verify_ask(self, cand: Candidate, kind: str, after: tuple[str, ...] | list[str] = ()) -> Ask:
        pair = (cand.reference_node, cand.source_node)
        file = f"{IMAGE_DIR}/pair-r{pair[0]}-s{pair[1]}.jpg"
        with self.rendering():
            image = self.images.get(file) or self._encode(file, self.renderer.pair_image(*pair))
            query = Query(
                verify_prompt(kind),
                kind,
                [image],
                SAME_SCHEMA if kind == "verify_same" else DIFFERENT_SCHEMA,
                {"reference": pair[0], "source": pair[1]},
                SYSTEM,
                max_tokens=32,
            )
            query = self._prepared(query)
        return Ask(f"{kind}-r{pair[0]}-s{pair[1]}", query, pair=pair, files=[file], after=list(after))

    def _prepared(self, query: Query) -> Query:
        """``query`` with its request body encoded now (clients that can: ``encoded_body``), so
        that a round only sends; counted as rendering."""
        encode = getattr(self.vlm, "encoded_body", None)
        if encode is not None:
            encode(query)
        return query

    async def ask(self, ask: Ask) -> Ask:
        """Send one query; a failure for good is recorded on the Ask (a bug propagates)."""
        t0 = time.perf_counter()
        try:
            ask.reply = await self.vlm.ask(ask.query)
            if ask.reply.failure is not None:
                ask.failure, ask.error = ask.reply.failure, ask.reply.parse_error
        except VLMError as exc:
            ask.failure, ask.error = exc.failure, str(exc)
        finally:
            ask.query.sent()  # whoever waits for it to go out waits no longer
        ask.span = (t0 - self.t0, time.perf_counter() - self.t0)
        self.asks.append(ask)
        return ask

    async def match(self) -> Correspondences:
        """All queries; the candidates, their verification and the one-to-one result.

        Every bin query goes out at once. When the last has answered, the cross-bin queries go
        out first: they head the longest chain of dependent requests (bins, cross_bin,
        verify_same, verify_different). Once they are on the wire, the bin candidates' verification
        starts (their pair images render while they are out), and each cross-bin candidate's when
        its query answers. A candidate's "different?" follows its own "same?" at once, without
        waiting for the other candidates'. Without the cross-bin pass, a bin's candidates are
        verified as soon as that bin answers."""
        self.t0 = time.perf_counter()
        ref_ids = np.array([n.id for n in self.graphs["reference"].nodes], int)
        src_ids = np.array([n.id for n in self.graphs["source"].nodes], int)
        bins = self.bins()
        asked = (
            self.group_ask(f"bin-{b.index}", "bin", ref_ids[b.reference].tolist(), src_ids[b.source].tolist())
            for b in bins
            if b.queried
        )
        groups = [a for a in asked if a is not None]
        cands: dict[tuple[int, int], Candidate] = {}
        try:
            async with asyncio.TaskGroup() as tg:
                held: list[Candidate] = []  # verified once the cross-bin query is on the wire

                def verify_all(new: list[Candidate]) -> None:
                    for c in new:
                        tg.create_task(self.verify(c))

                async def group_query(a: Ask) -> None:
                    await self.ask(a)
                    new = self.collect([a], cands)
                    if a.query.kind == "bin" and self.conf.cross_bin:
                        held.extend(new)
                    else:
                        verify_all(new)

                await asyncio.gather(*(group_query(a) for a in groups))
                if groups and all(a.failure == "transport" for a in groups):
                    raise VLMError(f"every bin query failed; the first: {groups[0].error}")
                crosses = self.cross_bin_asks(ref_ids, src_ids, cands) if self.conf.cross_bin else []
                on_wire = []
                for cross in crosses:
                    cross.after = [a.name for a in groups]
                    on_wire.append(asyncio.Event())
                    cross.query.on_sent = on_wire[-1].set
                    tg.create_task(group_query(cross))
                groups.extend(crosses)
                await asyncio.gather(*(event.wait() for event in on_wire))
                verify_all(held)
        except BaseExceptionGroup as group:  # a failure inside the stage: surface it as itself
            raise group.exceptions[0] from None
        candidates = [cands[k] for k in sorted(cands)]
        shown = [set(a.markers.values()) for a in groups]
        for c in candidates:
            c.shown = sum({("reference", c.reference_node), ("source", c.source_node)} <= m for m in shown)
        resolve_one_to_one(candidates)
        return self.correspondences(bins, candidates, ref_ids, src_ids)

    def phases(self) -> list[dict]:
        """Per kind of query (ROUNDS order): how many, how many failed, and when the first went out
        and the last answered (seconds from the start of the queries; phases overlap)."""
        out = []
        for name in ROUNDS:
            asks = [a for a in self.asks if a.phase == name]
            if asks:
                first, last = min(a.span[0] for a in asks), max(a.span[1] for a in asks)
                out.append(
                    {
                        "name": name,
                        "queries": len(asks),
                        "failed": sum(a.failure is not None for a in asks),
                        "first_sent_s": round(first, 4),
                        "last_answered_s": round(last, 4),
                        "wall_s": round(last - first, 4),
                    }
                )
        return out

    def cross_bin_asks(self, ref_ids: np.ndarray, src_ids: np.ndarray, cands: dict) -> list[Ask]:
        """The catch-all queries over every node no bin query returned: the unmatched nodes of each
        capture in batches of at most ``cross_bin_max_nodes`` (and what one crop grid holds), one
        query per (reference batch, source batch), so every unmatched pair is shown once."""
        matched_ref = {r for r, _ in cands}
        matched_src = {s for _, s in cands}
        rest_ref = [int(i) for i in ref_ids if i not in matched_ref]
        rest_src = [int(i) for i in src_ids if i not in matched_src]
        renderer = self.renderer
        size = max(1, min(self.conf.cross_bin_max_nodes, grid_capacity(renderer.pixels, renderer.long_side)))
        asks: list[Ask] = []
        for ref_batch in batches(rest_ref, size):
            for src_batch in batches(rest_src, size):
                ask = self.group_ask(f"cross-bin-{len(asks)}", "cross_bin", ref_batch, src_batch)
                if ask is not None:
                    asks.append(ask)
        return asks

    @staticmethod
    def collect(asks: list[Ask], cands: dict[tuple[int, int], Candidate]) -> list[Candidate]:
        """Read the candidate pairs of answered group queries into ``cands`` (keyed by node pair);
        the candidates that were not there before."""
        new = []
        for a in asks:
            if a.reply is None:
                a.parsed = {"candidates": [], "rejected": [{"why": f"query failed: {a.error}"}]}
                continue
            pairs: list[tuple[int, int]]
            rejected: list[dict]
            if a.reply.value is None:
                pairs, rejected = [], [{"why": f"no answer ({a.failure}): {a.error}"}]
            else:
                pairs, rejected = read_pairs(a.reply.value, a.markers)
            a.parsed = {"candidates": [list(p) for p in pairs], "rejected": rejected}
            for p in pairs:
                if p not in cands:
                    cands[p] = Candidate(*p)
                    new.append(cands[p])
                cands[p].proposed_by.append(a.name)
        return new

    async def verify(self, c: Candidate) -> None:
        """'Same?' for one candidate, then 'different?' when answered yes (per conf.verify)."""
        if self.conf.verify == "none":
            c.verified = True
            return
        # after: the answer that proposed it (others may propose it later)
        a = self.verify_ask(c, "verify_same", c.proposed_by[:1])
        await self.ask(a)
        c.same = read_verdict(a.reply, "same")
        a.parsed = {"answer": c.same}
        unread = f"'same?' gave no answer ({a.failure or 'no boolean'}): rejected"
        c.why = {None: unread, False: "answered not the same object"}.get(c.same)
        if c.same is not True or self.conf.verify == "same":
            c.verified = c.same is True
            return
        a = self.verify_ask(c, "verify_different", [a.name])
        await self.ask(a)
        c.different = read_verdict(a.reply, "different")
        a.parsed = {"answer": c.different}
        c.verified = c.different is False
        c.why = {
            None: f"'different?' gave no answer ({a.failure or 'no boolean'}): rejected",
            True: "answered different objects (disagrees with 'same?')",
        }.get(c.different)

    def correspondences(self, bins: list[HeightBin], candidates: list[Candidate], ref_ids, src_ids) -> Correspondences:
        ref, src = self.graphs["reference"], self.graphs["source"]
        kept = [c for c in candidates if c.kept]
        cr = np.array([ref.node(c.reference_node).centroid for c in kept]).reshape(-1, 3)
        cs = np.array([src.node(c.source_node).centroid for c in kept]).reshape(-1, 3)
        scores = np.array([c.support for c in kept])
        consistent = consistent_subset(cr, cs, scores, self.conf.consistency_tol_m, self.conf.consistency_rel)
        matches = [
            Match(
                c.reference_node,
                c.source_node,
                ref.node(c.reference_node).label,
                src.node(c.source_node).label,
                c.support,
                bool(ok),
            )
            for c, ok in zip(kept, consistent)
        ]
        matches.sort(key=lambda m: (-m.score, m.reference_node))
        order = {name: i for i, name in enumerate(ROUNDS)}
        self.asks.sort(key=lambda a: (order[a.phase], a.pair or (), a.name))  # answers come in any order
        rounds = self.phases()
        failed = Counter(a.failure for a in self.asks if a.failure is not None)
        info = {
            "vlm": getattr(self.vlm, "name", type(self.vlm).__name__),
            "failed_queries": dict(sorted(failed.items())),
            "n_rounds": len(rounds),
            "rounds": rounds,
            "render_s": round(self.render_s, 4),
            "render_cpu_s": round(self.render_cpu_s, 4),
            "bins": [b.to_json(ref_ids, src_ids) for b in bins],
            "queries": [a.record() for a in self.asks],
            "candidates": [c.to_json() for c in candidates],
            "final": [[c.reference_node, c.source_node] for c in kept],
            "images": sorted(self.images),
            "settings": self.conf.model_dump(mode="json", exclude={"simulator"})
            if self.conf.backend != "simulated"
            else self.conf.model_dump(mode="json"),
        }
        return Correspondences(matches, self.conf.backend, info)


def run_coroutine(coro: Coroutine[Any, Any, _T]) -> _T:
    """Run ``coro`` to completion from synchronous code, also when an event loop already runs in
    this thread (then on a private loop in a helper thread)."""
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return asyncio.run(coro)
    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["value"] = asyncio.run(coro)
        except BaseException as exc:  # handed to the caller below
            box["error"] = exc

    worker = threading.Thread(target=target, name="prose-vlm-matching")
    worker.start()
    worker.join()
    if "error" in box:
        raise box["error"]
    return box["value"]


def run(conf: MatcherConfig, vlm_conf: VLMConfig, reference, source, vlm: VLM | None = None) -> Correspondences:
    """Correspondences of two parsed captures (``prose.stages.parsed.ParsedCapture``) by VLM queries.

    ``vlm``: who answers (default: the configured backend's, built here and closed after). The
    rendered images are returned in ``Correspondences.images`` (written by its ``save``).
    """
    t0, c0 = time.perf_counter(), time.process_time()
    # The views find each node's pixels in every frame (which frame shows it best): rendering.
    views = [CaptureView.of(p) for p in (reference, source)]
    views_s, views_cpu_s = time.perf_counter() - t0, time.process_time() - c0

    async def go():
        client = vlm if vlm is not None else make_backend_vlm(conf, vlm_conf, reference, source)
        matcher = VLMMatcher(conf, client, *views, vlm_conf.image_long_side, vlm_conf.jpeg_quality)
        matcher.render_s += views_s
        matcher.render_cpu_s += views_cpu_s
        try:
            return matcher, await matcher.match()
        finally:
            close = getattr(client, "close", None) if vlm is None else None
            if close is not None:
                await close()

    matcher, corr = run_coroutine(go())
    corr.images = {name: image.data for name, image in matcher.images.items()}
    return corr
