"""``prose bench``: synthetic pairs rendered and registered end to end with the configured backends.

Each pair runs in a fresh process, so the peak memory reported is that pair's own. Prints a
markdown table (RR, median RRE / RTE, VR, time per stage) and writes ``OUT/bench.json``.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np

STAGES = ("load", "geometry", "segmentation", "fusion")


def run_one(seed: int, out: str, config_path: str | None, preset: str | None, synth_options: dict, keep: bool,
            baselines: bool = False) -> dict:
    """Render pair ``seed`` into ``out``, register it; errors, timings and peak RSS (MB), and
    with ``baselines`` the errors of the scene-level baselines on the same clouds."""
    from prose.config import load_config
    from prose.metrics import pair_error
    from prose.pipeline import register_pair
    from prose.synth import SynthConfig, render_pair

    pair_dir = Path(out) / f"pair-{seed}"
    t0 = time.perf_counter()
    gt = render_pair(pair_dir, seed, SynthConfig(**synth_options), overwrite=True)
    render_s = time.perf_counter() - t0
    result = register_pair(load_config(config_path, preset), pair_dir / "reference", pair_dir / "source")
    doc = result.document
    err = pair_error(np.asarray(doc["transform"]["matrix"]), np.asarray(gt["T_ref_src"]), doc["valid"],
                     doc["transform"]["scale"])
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # PROSE's own peak
    others = run_baselines(result, np.asarray(gt["T_ref_src"])) if baselines else {}
    if not keep:
        shutil.rmtree(pair_dir, ignore_errors=True)
    return {
        "seed": seed, "valid": err.valid, "registered": err.registered, "rre_deg": err.rre_deg, "rte_m": err.rte_m,
        "method": doc["registration"]["method"], "reason": doc["reason"],
        "n_selected": sum(m["selected"] for m in doc["correspondences"]),
        "nodes": [len(doc["scene_graphs"][r]["nodes"]) for r in ("reference", "source")],
        "render_s": round(render_s, 3), "timings_s": doc["timings_s"],
        "peak_rss_mb": peak_mb, "baselines": others,
    }


def run_baselines(result, T_gt: np.ndarray) -> dict:
    """Errors of every scene-level baseline on the pair's downsampled clouds."""
    from prose.baselines import BASELINES, run_baseline
    from prose.metrics import pair_error

    out = {}
    for name in BASELINES:
        t0 = time.perf_counter()
        b = run_baseline(name, result.reference.geometry.down_points, result.source.geometry.down_points)
        err = pair_error(b.transform, T_gt, b.valid)
        out[name] = {"valid": err.valid, "registered": err.registered, "rre_deg": err.rre_deg, "rte_m": err.rte_m,
                     "time_s": round(time.perf_counter() - t0, 3)}
    return out


def method_table(rows: list[dict]) -> str:
    """RR / VR / median errors of PROSE and of each baseline, on the same pairs."""
    from prose.metrics import PairError, summarize

    methods = {"PROSE": [PairError(r["rre_deg"], r["rte_m"], r["valid"]) for r in rows]}
    for name in rows[0]["baselines"]:
        methods[name] = [PairError(r["baselines"][name]["rre_deg"], r["baselines"][name]["rte_m"],
                                   r["baselines"][name]["valid"]) for r in rows]
    lines = ["| method | RR | VR | median RRE (°) | median RTE (cm) |", "|---|---|---|---|---|"]
    for name, errors in methods.items():
        s = summarize(errors)
        lines.append(f"| {name} | {s['RR'] * 100:.0f} % | {s['VR'] * 100:.0f} % | {s['RRE_median_deg']:.2f} | "
                     f"{s['RTE_median_m'] * 100:.1f} |")
    return "\n".join(lines)


def stage_times(rows: list[dict]) -> dict[str, float]:
    """Mean seconds per stage over pairs, both captures added together."""
    keys = [f"{s}" for s in STAGES] + ["correspondence", "registration", "total"]
    out = {}
    for k in keys:
        vals = []
        for r in rows:
            t = r["timings_s"]
            vals.append(sum(t[role].get(k, 0.0) for role in ("reference", "source")) if k in STAGES else t[k])
        out[k] = float(np.mean(vals))
    return out


def format_table(summary: dict, times: dict, peak_mb: float) -> str:
    head = "| pairs | RR | VR | median RRE (°) | median RTE (cm) | " + " | ".join(f"{k} (s)" for k in times) + " | peak RSS (MB) |"
    sep = "|" + "---|" * (head.count("|") - 1)
    row = (f"| {summary['pairs']} | {summary['RR'] * 100:.0f} % | {summary['VR'] * 100:.0f} % | "
           f"{summary['RRE_median_deg']:.2f} | {summary['RTE_median_m'] * 100:.1f} | "
           + " | ".join(f"{v:.2f}" for v in times.values()) + f" | {peak_mb:.0f} |")
    return "\n".join([head, sep, row])


def run_bench(args: argparse.Namespace) -> int:
    from prose.metrics import PairError, summarize

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from prose.config import json_object, validate
    from prose.synth import SynthConfig

    synth_options = json_object(args.synth_options, "--synth-options")
    validate(SynthConfig, synth_options, "synth configuration")  # fail before any pair runs
    rows = []
    # A fresh process per pair: peak memory is per pair, and nothing leaks between pairs.
    with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn"), max_tasks_per_child=1) as pool:
        for seed in range(args.seed, args.seed + args.pairs):
            row = pool.submit(run_one, seed, str(out), args.config, args.preset, synth_options, args.keep,
                              args.baselines).result()
            rows.append(row)
            print(f"pair {seed}: registered={row['registered']} RRE {row['rre_deg']:.2f}° RTE {row['rte_m'] * 100:.1f} cm "
                  f"method={row['method']} {row['n_selected']} supporting pairs, total {row['timings_s']['total']:.1f} s, "
                  f"peak {row['peak_rss_mb']:.0f} MB", flush=True)
    summary = summarize([PairError(r["rre_deg"], r["rte_m"], r["valid"]) for r in rows])
    times = stage_times(rows)
    peak = max(r["peak_rss_mb"] for r in rows)
    table = format_table(summary, times, peak)
    print()
    print(table)
    if args.baselines:
        print()
        print(method_table(rows))
    (out / "bench.json").write_text(json.dumps({"summary": summary, "stage_times_s": times, "peak_rss_mb": peak,
                                                "synth_options": synth_options, "pairs": rows}, indent=1) + "\n")
    print(f"\nwrote {out / 'bench.json'}")
    return 0
