"""``prose bench-correspondence``: the ablation of the VLM correspondence stage (method.md §5)
on synthetic pairs, with the simulated VLM (``prose.eval.vlm_sim``) answering the real queries.

Every pair is rendered once and parsed once (geometry, segmentation, fusion with the configured
backends); each ablation row then runs the matcher and registration on the same parsed captures.
Per row it prints node precision / recall / F1 (macro over pairs), the coverage ratio and the
registration recall (method.md "Metrics"; ground-truth node pairs by symmetric IoU > 0.3 at
r = 0.2 m in the GT-aligned frame). Writes ``OUT/bench-correspondence.json``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from prose.config import ConfigError, MatcherConfig, json_object, load_config, validate
from prose.eval.metrics import (
    CorrespondenceCounts,
    correspondence_counts,
    gt_node_pairs,
    pair_error,
    summarize_correspondence,
)
from prose.eval.synth import SynthConfig, render_pair
from prose.io.capture import load_capture
from prose.io.result import ROLES
from prose.runner import parse_capture
from prose.stages import correspondence
from prose.stages.registration import register as registration

#: Ablation rows: matcher overrides on top of the configured matcher (backend 'simulated').
ROWS: dict[str, dict] = {
    "full method": {},
    "without bins": {"use_bins": False},
    "without verification": {"verify": "none"},
    "'same?' only": {"verify": "same"},
    "without cross-bin pass": {"cross_bin": False},
    "context images only": {"views": "context"},
}


def row_config(base, overrides: dict):
    """The matcher configuration of one row: ``base`` (MatcherConfig) with backend 'simulated' and ``overrides``."""
    return validate(MatcherConfig, {**base.model_dump(), "backend": "simulated", **overrides}, "matcher row")


def _registration_errors(parsed, pairs: list[tuple[int, int]], conf, T_gt: np.ndarray) -> dict:
    """Register the parsed pair on ``pairs``; whether it registered, and its errors."""
    ref, src = parsed
    reg = registration.register(
        ref.graph, src.graph, ref.geometry.down_points, src.geometry.down_points, pairs, conf.registration
    )
    err = pair_error(reg.transform, T_gt, reg.valid, reg.scale)
    return {"registered": err.registered, "valid": err.valid, "rre_deg": err.rre_deg, "rte_m": err.rte_m}


def run_pair(
    seed: int,
    out: str,
    config_path: str | None,
    preset: str | None,
    synth_options: dict,
    rows: list[str] | dict[str, dict],
    keep: bool,
    register: bool = True,
) -> dict:
    """Render + parse pair ``seed`` once, then every ablation row: metrics, registration error
    (``register``), time. ``rows``: names of :data:`ROWS`, or a mapping name -> matcher overrides."""
    pair_dir = Path(out) / f"pair-{seed}"
    gt = render_pair(pair_dir, seed, SynthConfig(**synth_options))
    conf = load_config(config_path, preset)
    parsed = [parse_capture(conf, load_capture(pair_dir / role, conf.capture, name=role), role) for role in ROLES]
    ref_graph, src_graph = (p.fusion.graph for p in parsed)
    T_gt = np.asarray(gt["T_ref_src"])
    truth = gt_node_pairs(ref_graph, src_graph, T_gt)
    registered: dict[tuple, dict] = {}  # the same candidate list registers the same way: reuse
    result: dict[str, Any] = {
        "seed": seed,
        "nodes": [len(ref_graph.nodes), len(src_graph.nodes)],
        "truth": sorted(truth),
        "rows": {},
    }
    overrides = rows if isinstance(rows, dict) else {name: ROWS[name] for name in rows}
    for name, row in overrides.items():
        mconf = row_config(conf.matcher, row)
        t0 = time.perf_counter()
        corr = correspondence.run(mconf, ref_graph, src_graph, captures=(parsed[0], parsed[1]), vlm_conf=conf.vlm)
        match_s = time.perf_counter() - t0
        pairs = corr.candidate_pairs
        key = tuple(pairs)
        if key not in registered:
            registered[key] = _registration_errors(parsed, pairs, conf, T_gt) if register else {}
        unverified = [(c["reference_node"], c["source_node"]) for c in corr.info["candidates"]]
        result["rows"][name] = {
            "correspondence": correspondence_counts(pairs, truth).to_json(),
            **registered[key],
            "pairs": [list(p) for p in pairs],
            "candidates": correspondence_counts(unverified, truth).to_json(),
            "n_rounds": corr.info["n_rounds"],
            "queries": len(corr.info["queries"]),
            "render_s": corr.info["render_s"],
            "match_s": round(match_s, 3),
        }
    if not keep:
        shutil.rmtree(pair_dir, ignore_errors=True)
    return result


def table(results: list[dict], rows: list[str]) -> str:
    """Markdown table: NP / NR / F1 / CR (percent) and RR per ablation row."""
    lines = [
        "| variant | NP | NR | F1 | CR | RR | candidates NP | queries / pair |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in rows:
        per = [r["rows"][name] for r in results]
        s = summarize_correspondence([CorrespondenceCounts(**p["correspondence"]) for p in per])
        cand = summarize_correspondence([CorrespondenceCounts(**p["candidates"]) for p in per])
        rr = float(np.mean([p["registered"] for p in per]))
        lines.append(
            f"| {name} | {100 * s['NP']:.1f} | {100 * s['NR']:.1f} | {100 * s['F1']:.1f} | {100 * s['CR']:.1f} | "
            f"{100 * rr:.0f} % | {100 * cand['NP']:.1f} | {np.mean([p['queries'] for p in per]):.1f} |"
        )
    return "\n".join(lines)


def run_bench(args: argparse.Namespace) -> int:
    synth_options = json_object(args.synth_options, "--synth-options")
    validate(SynthConfig, synth_options, "synth configuration")
    rows = list(ROWS) if not args.rows else [r.strip() for r in args.rows.split(",")]
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        raise ConfigError(f"unknown ablation rows {unknown}; known: {', '.join(ROWS)}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn"), max_tasks_per_child=1) as pool:
        for seed in range(args.seed, args.seed + args.pairs):
            r = pool.submit(run_pair, seed, str(out), args.config, args.preset, synth_options, rows, args.keep).result()
            results.append(r)
            full = r["rows"][rows[0]]
            counts = full["correspondence"]
            print(
                f"pair {seed}: nodes {r['nodes']}, {len(r['truth'])} GT pairs; {rows[0]}: {counts['n_correct']}/"
                f"{counts['n_predicted']} correct, registered={full['registered']}",
                flush=True,
            )
    text = table(results, rows)
    print()
    print(text)
    (out / "bench-correspondence.json").write_text(
        json.dumps({"rows": rows, "synth_options": synth_options, "table": text, "pairs": results}, indent=1) + "\n"
    )
    print(f"\nwrote {out / 'bench-correspondence.json'}")
    return 0
