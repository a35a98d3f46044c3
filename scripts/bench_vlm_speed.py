"""Speed of the VLM correspondence stage (issue 4): with a server that takes L seconds per request,
the stage takes at most 4 L plus its rendering time, whatever the number of bins or candidates.

usage: PYTHONPATH=. python scripts/bench_vlm_speed.py [--nodes 40] [--latency 1.0] [--frames 30]
       [--max-concurrency N]

The scene is synthetic (N coloured objects per capture over 640 x 480 frames; each object's best
frame is one of the frames) so the node count is exactly N. The fake OpenAI-compatible server
(prose/eval/fake_openai.py) runs in its own process on loopback and answers every request L seconds
after it arrived; it pairs the listed reference and source numbers in order (wrong pairs are fine
here: they still go through both verification rounds) and confirms every pair. The client uses
the default ``vlm`` settings (``--max-concurrency`` overrides the cap).

Printed: every kind of query (how many, when the first went out and the last answered, in
seconds from the start of the queries: the kinds overlap, since a candidate's verification
starts as soon as it can), the longest chain of dependent requests, rendering (node views,
crops, grids, context frames, pair images, JPEG, base64 and the JSON request bodies: the stage's
own clock, also where it overlaps requests in flight), the total wall time of
``prose.stages.correspondence.vlm_matcher.run``, and PASS when total <= 4 L + rendering (exit 1 on FAIL). Then, for
scale, four barrier-separated rounds of the same request counts with tiny text-only queries and
no stage: what the HTTP client and server alone cost here. Before the clock starts, one tiny
request warms the process: it loads the HTTP stack's lazily imported modules (httpx, httpcore,
anyio), which a process pays once, not per stage; its time is printed too.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import re
import sys
import time
from types import SimpleNamespace

import numpy as np

from prose.config import MatcherConfig, VLMConfig
from prose.eval.fake_openai import FakeOpenAI, Reply, message_text
from prose.models.vlm import make_vlm
from prose.models.vlm_types import Query
from prose.stages.correspondence.vlm_matcher import run
from prose.stages.scene_graph import OBB, Node, SceneGraph


def synthetic_capture(n_nodes: int, n_frames: int, seed: int, size=(480, 640)):
    """A parsed-capture stand-in with ``n_nodes`` rectangles of random colour and size."""
    rng = np.random.default_rng(seed)
    h, w = size
    images = np.clip(rng.normal(150, 25, (n_frames, h, w, 3)), 0, 255).astype(np.uint8)
    labels = np.full((n_frames, h, w), -1, np.int32)
    nodes = []
    for i in range(n_nodes):
        f = i % n_frames
        bw, bh = rng.integers(30, 160, 2)
        x0, y0 = rng.integers(0, w - bw), rng.integers(0, h - bh)
        free = labels[f, y0 : y0 + bh, x0 : x0 + bw] < 0  # later objects do not overwrite earlier ones
        colour = rng.integers(20, 235, 3).astype(np.uint8)
        images[f, y0 : y0 + bh, x0 : x0 + bw][free] = colour
        labels[f, y0 : y0 + bh, x0 : x0 + bw][free] = i
        height = float(rng.uniform(0.05, 2.2))
        c = np.array([x0 / 100, y0 / 100, height])
        nodes.append(
            Node(
                i,
                f"object {i}",
                c,
                OBB(c, np.eye(3), np.array([bw, bh, bw]) / 200),
                int(bw * bh),
                [f],
                f,
                height,
                colour / 255.0,
            )
        )
    graph = SceneGraph(nodes, [], np.array([0.0, 0.0, 1.0]), 0.0)
    return SimpleNamespace(
        capture=SimpleNamespace(images=images, masks=None, path="synthetic"),
        fusion=SimpleNamespace(label_maps=labels, graph=graph),
        geometry=SimpleNamespace(pixel_stride=1),  # label maps at image size
    )


def script(latency: float):
    def answer(req):
        text = message_text(req.json)
        if "Reference objects:" in text:
            refs = [int(x) for x in re.search(r"Reference objects: ([\d, ]+)\.", text).group(1).split(",")]
            srcs = [int(x) for x in re.search(r"Source objects: ([\d, ]+)\.", text).group(1).split(",")]
            body = ", ".join(f'{{"ref": {r}, "src": {s}}}' for r, s in zip(refs, srcs))
            return Reply(text=f"[{body}]", delay_s=latency)
        if "the same physical object" in text:
            return Reply(text='{"same": true}', delay_s=latency)
        return Reply(text='{"different": false}', delay_s=latency)

    return answer


def serve(latency: float, urls, stats, stop) -> None:
    """Child process: the fake server until ``stop`` is set; reports (requests, peak in flight)."""
    with FakeOpenAI(script(latency)) as server:
        urls.put(server.base_url)
        stop.wait()
        stats.put((len(server.received), server.peak_in_flight))


async def bare_rounds(vconf: VLMConfig, counts: list[int]) -> list[float]:
    """Wall time of rounds with the same request counts but tiny text-only queries and no stage:
    what the HTTP client and server alone cost on this machine."""
    vlm = make_vlm(vconf)
    out = []
    try:
        for k, n in enumerate(counts):
            t0 = time.perf_counter()
            await asyncio.gather(
                *(vlm.ask(Query(f"the same physical object? {k} {i}", "verify_same")) for i in range(n))
            )
            out.append(time.perf_counter() - t0)
    finally:
        await vlm.close()
    return out


def longest_chain(queries: list[dict]) -> list[str]:
    """The kinds along the longest chain of queries each of which needed the answer of the one
    before (the stage records what each query waited for as ``after``)."""
    by_name = {q["name"]: q for q in queries}
    depth: dict[str, list[str]] = {}

    def chain(name: str) -> list[str]:
        if name not in depth:
            q = by_name[name]
            depth[name] = max((chain(n) for n in q["after"]), key=len, default=[]) + [q["kind"]]
        return depth[name]

    return max((chain(n) for n in by_name), key=len, default=[])


def verdict(total: float, latency: float, render: float) -> tuple[float, bool, str]:
    """The bound 4 L + rendering (seconds), whether ``total`` keeps to it, and the verdict as printed."""
    bound = 4 * latency + render
    passed = total <= bound
    return bound, passed, f"PASS by {bound - total:.3f} s" if passed else f"FAIL by {total - bound:.3f} s"


def report(info: dict, total: float, args, vconf, peak: int, warm: float, bare: list, received: int) -> bool:
    """Print the rounds, the longest chain, rendering and the verdict; True on PASS."""
    rounds, render = info["rounds"], info["render_s"]
    retried = sum(1 for q in info["queries"] if q["reply"] and q["reply"]["attempts"] > 1)
    bound, passed, outcome = verdict(total, args.latency, render)
    print(
        f"2 x {args.nodes} nodes, L = {args.latency:.2f} s per request, vlm.max_concurrency = "
        f"{vconf.max_concurrency}, peak {peak} requests in flight at the server"
    )
    for r in rounds:
        print(
            f"  {r['name']:<17} {r['queries']:>3} queries  {r['failed']} failed  first sent {r['first_sent_s']:.2f} s"
            f"  last answered {r['last_answered_s']:.2f} s"
        )
    for e in sorted({q["error"] for q in info["queries"] if q["error"]})[:3]:
        print(f"  error: {e[:300]}")
    chain = longest_chain(info["queries"])
    print(
        f"requests {sum(r['queries'] for r in rounds)} ({retried} retried); longest chain of dependent requests: "
        f"{len(chain)} ({' -> '.join(chain)})"
    )
    print(
        f"rendering {render:.2f} s ({info['render_cpu_s']:.2f} s CPU), the rest {total - render:.2f} s "
        f"(4 L = {4 * args.latency:.2f} s)"
    )
    print(f"total {total:.3f} s; bound 4 L + rendering = {bound:.3f} s: {outcome}")
    print(f"not counted: one warm-up request before the clock, {warm:.2f} s (L + the HTTP stack's imports)")
    print(
        f"for scale, four rounds with a barrier between them and the same request counts, tiny text-only "
        f"queries, no stage ({received - 1 - sum(r['queries'] for r in rounds)} requests): "
        + ", ".join(f"{b:.2f}" for b in bare)
        + f" s, total {sum(bare):.2f} s"
    )
    return passed


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, default=40)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--latency", type=float, default=1.0)
    ap.add_argument("--max-concurrency", type=int, default=None, help="vlm.max_concurrency (default: the config's)")
    args = ap.parse_args(argv)
    ref, src = synthetic_capture(args.nodes, args.frames, 1), synthetic_capture(args.nodes, args.frames, 2)
    ctx = multiprocessing.get_context("fork")
    urls, stats, stop = ctx.Queue(), ctx.Queue(), ctx.Event()
    # The server runs in its own process so that its request handling does not compete with the
    # stage for this process's interpreter lock.
    proc = ctx.Process(target=serve, args=(args.latency, urls, stats, stop), daemon=True)
    proc.start()
    try:
        extra = {} if args.max_concurrency is None else {"max_concurrency": args.max_concurrency}
        vconf = VLMConfig(base_url=urls.get(timeout=30), **extra)
        t0 = time.perf_counter()
        asyncio.run(bare_rounds(vconf, [1]))
        warm = time.perf_counter() - t0
        t0 = time.perf_counter()
        corr = run(MatcherConfig(backend="vlm"), vconf, ref, src)
        total = time.perf_counter() - t0
        bare = asyncio.run(bare_rounds(vconf, [r["queries"] for r in corr.info["rounds"]]))
    finally:
        stop.set()
    received, peak = stats.get(timeout=30)
    proc.join(timeout=10)
    passed = report(corr.info, total, args, vconf, peak, warm, bare, received)
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
