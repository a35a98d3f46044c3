"""Calibrate the simulated VLM's hallucination terms against the published correspondence numbers.

usage: PYTHONPATH=. python scripts/calibrate_simulator.py [--seeds 7000:7010] [--preset provided-masks]
       [--rates 0.3,0.4,0.5,0.6] [--growths 0.5,1,2] [--out calib-out]

Each synthetic pair (seeds disjoint from the benchmark's 1000-1019) is rendered and parsed once;
the full method then runs with every (hallucination_rate, height_growth) on the grid, the other
simulator settings at their defaults, without registration. Printed per setting: NP / NR / F1 /
CR of the final pairs and NP of the unverified candidates (macro over pairs, method.md
"Metrics"), and the distance to the paper's NP 70.4 / NR 49.6 / F1 56.9 (sum of absolute
differences in points). The settings with the smallest distance are printed last (the defaults in
``prose.config.SimulatorConfig`` are one of them; docs/models.md, "The simulated VLM"). Writes ``OUT/calibration.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

from prose.config import SimulatorConfig
from prose.eval.bench_correspondence import run_pair
from prose.eval.metrics import CorrespondenceCounts, summarize_correspondence

PAPER = {"NP": 70.4, "NR": 49.6, "F1": 56.9}


def floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="7000:7010", help="first:end (end excluded)")
    ap.add_argument("--preset", default="provided-masks")
    ap.add_argument("--rates", type=floats, default=floats("0.3,0.4,0.5,0.6"))
    ap.add_argument("--growths", type=floats, default=floats("0.5,1,2"))
    ap.add_argument("--out", default="calib-out")
    args = ap.parse_args(argv)
    first, end = (int(x) for x in args.seeds.split(":"))
    base = SimulatorConfig().model_dump()
    rows = {
        f"rate {r:g}, growth {g:g}": {"simulator": {**base, "hallucination_rate": r, "height_growth": g}}
        for r in args.rates
        for g in args.growths
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn"), max_tasks_per_child=1) as pool:
        for seed in range(first, end):
            results.append(pool.submit(run_pair, seed, str(out), None, args.preset, {}, rows, False, False).result())
            print(f"pair {seed}: nodes {results[-1]['nodes']}, {len(results[-1]['truth'])} GT pairs", flush=True)
    table = []
    for name in rows:
        per = [r["rows"][name] for r in results]
        s = summarize_correspondence([CorrespondenceCounts(**p["correspondence"]) for p in per])
        cand = summarize_correspondence([CorrespondenceCounts(**p["candidates"]) for p in per])
        pts = {k: 100 * s[k] for k in ("NP", "NR", "F1", "CR")}
        table.append(
            {
                "setting": name,
                **{k: round(v, 1) for k, v in pts.items()},
                "candidates_NP": round(100 * cand["NP"], 1),
                "distance": round(sum(abs(pts[k] - PAPER[k]) for k in PAPER), 1),
            }
        )
        t = table[-1]
        print(
            f"{name:<22} NP {t['NP']:5.1f}  NR {t['NR']:5.1f}  F1 {t['F1']:5.1f}  CR {t['CR']:5.1f}  "
            f"candidates NP {t['candidates_NP']:5.1f}  distance {t['distance']:5.1f}"
        )
    least = min(t["distance"] for t in table)
    best = [t for t in table if t["distance"] == least]
    print(
        f"closest to the paper (NP {PAPER['NP']} / NR {PAPER['NR']} / F1 {PAPER['F1']}): "
        + "; ".join(t["setting"] for t in best)
        + (" (tied)" if len(best) > 1 else "")
    )
    (out / "calibration.json").write_text(
        json.dumps(
            {"seeds": [first, end], "preset": args.preset, "paper": PAPER, "table": table, "best": best}, indent=1
        )
        + "\n"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
