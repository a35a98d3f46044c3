"""``prose bench-scale``: cost against the length of a capture (issue 15, item 2).

For every size in ``--sizes`` (frames per capture; default 30, 100, 300, 1000) a synthetic pair
is rendered (``prose.eval.synth``, the same room and walk speed: one frame per 0.5 s, so a longer
capture is a longer walk) and registered in a fresh process, stage by stage, as ``prose
register`` runs it. Per stage it records wall seconds, CPU seconds (user + system, all threads)
and the peak resident memory reached during the stage (sampled every 10 ms from
/proc/self/statm, so a stage's own peak, not the process's so far); then the whole registration.
A rendered pair is reused by a later run with the same size and seed (``--out``).

Printed: one table per size and a summary with the cost per frame, which stays flat when cost
grows at most linearly with the frames. ``OUT/bench_scale.json`` holds every number.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from multiprocessing import get_context
from pathlib import Path

from prose.allocator import reuse_freed_memory
from prose.chain import check, plan_keys, steps, upload_digest
from prose.config import load_config
from prose.eval.synth import SynthConfig, render_pair
from prose.io.result import ROLES
from prose.runner import RESULT_STAGES, LocalRun

DEFAULT_SIZES = (30, 100, 300, 1000)
_PAGE_MB = os.sysconf("SC_PAGE_SIZE") / 2**20 if hasattr(os, "sysconf") else 4096 / 2**20


def _rss_mb() -> float:
    """Current resident memory of this process (MB); the peak so far where /proc is missing."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * _PAGE_MB
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


@contextmanager
def peak_rss(out: dict):
    """Sample the resident memory every 10 ms inside the block; ``out["peak_mb"]`` is its maximum."""
    stop = threading.Event()
    out["peak_mb"] = _rss_mb()

    def sample() -> None:
        while not stop.wait(0.01):
            out["peak_mb"] = max(out["peak_mb"], _rss_mb())

    thread = threading.Thread(target=sample, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
        out["peak_mb"] = round(max(out["peak_mb"], _rss_mb()), 1)


def register_measured(pair_dir: str, config_path: str | None, preset: str | None) -> dict:
    """Register one rendered pair stage by stage (a fresh process): per stage wall, CPU, peak RSS."""
    conf = load_config(config_path, preset)
    uploads = {r: Path(pair_dir) / r for r in ROLES}
    t0, c0 = time.perf_counter(), time.process_time()
    check(conf, uploads)
    keys = plan_keys(conf, {r: upload_digest(p) for r, p in uploads.items()})
    # As register_pair runs it: frames decoded to disk, outputs dropped once read.
    local = LocalRun(conf, keys, uploads, keep=RESULT_STAGES)
    rows = []
    whole: dict[str, float] = {}
    with peak_rss(whole):
        for stage, role in steps(conf, "registration"):
            if stage.name == "finalize":  # the result document records the chain's total, as register_pair does
                local.timings["total"] = round(time.perf_counter() - t0, 4)
            w, c = time.perf_counter(), time.process_time()
            mem: dict[str, float] = {}
            with peak_rss(mem):
                out = local.run(stage, role)
            rows.append(
                {
                    "stage": stage.name if role is None else f"{stage.name} ({role})",
                    "wall_s": round(time.perf_counter() - w, 3),
                    "cpu_s": round(time.process_time() - c, 3),
                    "peak_rss_mb": mem["peak_mb"],
                }
            )
    doc = out.document
    return {
        "stages": rows,
        "wall_s": round(time.perf_counter() - t0, 3),
        "cpu_s": round(time.process_time() - c0, 3),
        "peak_rss_mb": whole["peak_mb"],
        "process_peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
        "valid": bool(doc["valid"]),
        "transform": doc["transform"]["matrix"],
    }


def _render(pair_dir: Path, seed: int, frames: int, synth: dict) -> dict:
    t0 = time.perf_counter()
    gt = render_pair(pair_dir, seed, SynthConfig(**{**synth, "n_frames": frames}))
    return {"render_s": round(time.perf_counter() - t0, 1), "T_ref_src": gt["T_ref_src"]}


def format_size(frames: int, run: dict) -> list[str]:
    out = [
        f"### {frames} frames per capture",
        "",
        "| stage | wall (s) | CPU (s) | peak RSS (MB) |",
        "|---|---|---|---|",
    ]
    out += [f"| {r['stage']} | {r['wall_s']:.2f} | {r['cpu_s']:.2f} | {r['peak_rss_mb']:.0f} |" for r in run["stages"]]
    out.append(f"| **whole registration** | {run['wall_s']:.2f} | {run['cpu_s']:.2f} | {run['peak_rss_mb']:.0f} |")
    return out + [""]


def format_summary(runs: dict[int, dict]) -> list[str]:
    out = [
        "### Cost against frames",
        "",
        "| frames per capture | wall (s) | CPU (s) | peak RSS (MB) | CPU ms per frame | RSS MB per frame | valid |",
        "|---|---|---|---|---|---|---|",
    ]
    for n, r in sorted(runs.items()):
        out.append(
            f"| {n} | {r['wall_s']:.1f} | {r['cpu_s']:.1f} | {r['peak_rss_mb']:.0f} | "
            f"{1000 * r['cpu_s'] / (2 * n):.0f} | {r['peak_rss_mb'] / (2 * n):.1f} | {r['valid']} |"
        )
    return out


def run_bench_scale(args: argparse.Namespace) -> int:
    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    if not sizes or min(sizes) < 2:
        raise SystemExit("prose: error: --sizes needs frame counts >= 2, e.g. 30,100")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    synth = json.loads(args.synth_options) if args.synth_options else {}
    report: dict = {"seed": args.seed, "synth": synth, "sizes": {}}
    ctx = get_context("spawn")
    for n in sizes:
        pair_dir = out / f"frames_{n}"
        with ProcessPoolExecutor(1, mp_context=ctx) as pool:
            rendered = pool.submit(_render, pair_dir, args.seed, n, synth).result()
        # a fresh process: its peak memory is its own
        with ProcessPoolExecutor(1, mp_context=ctx, initializer=reuse_freed_memory) as pool:
            run = pool.submit(register_measured, str(pair_dir), args.config, args.preset).result()
        report["sizes"][n] = {**rendered, **run}
        print("\n".join(format_size(n, run)), flush=True)
    print("\n".join(format_summary(report["sizes"])))
    (out / "bench_scale.json").write_text(json.dumps(report, indent=1) + "\n")
    return 0


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``bench-scale`` subcommand on ``sub``; returned, so the CLI adds its --config / --preset."""
    p = sub.add_parser("bench-scale", help="time and peak memory per stage against the frames per capture")
    p.add_argument(
        "--sizes", default=",".join(map(str, DEFAULT_SIZES)), help="frames per capture, comma-separated (CI: 30)"
    )
    p.add_argument("--seed", type=int, default=1000, help="seed of the rendered room and walks")
    p.add_argument("--out", default="bench-scale-out", help="folder for the rendered pairs and bench_scale.json")
    p.add_argument("--synth-options", help="JSON SynthConfig overrides (e.g. smaller images for a quick run)")
    p.set_defaults(func=run_bench_scale)
    return p
