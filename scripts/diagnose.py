"""Diagnose one synthetic pair: node -> GT object, correspondences vs truth, hypothesis scores.

usage: python scripts/diagnose.py PAIR_DIR [--config C.json]
"""

import argparse
import json
import sys

import numpy as np

from prose.config import load_config
from prose.eval.metrics import pair_error
from prose.runner import register_pair


def node_gt(parsed) -> dict[int, tuple[int, float]]:
    """Fused node id -> (GT object id by mask overlap, purity)."""
    gt = parsed.capture.masks.reshape(-1)
    fused = parsed.fusion.label_maps.reshape(-1)
    out = {}
    for n in parsed.fusion.graph.nodes:
        ids, cnt = np.unique(gt[fused == n.id], return_counts=True)
        out[n.id] = (int(ids[np.argmax(cnt)]), float(cnt.max() / cnt.sum()))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("pair")
    ap.add_argument("--config")
    a = ap.parse_args()
    res = register_pair(load_config(a.config), f"{a.pair}/reference", f"{a.pair}/source")
    gt = json.load(open(f"{a.pair}/gt.json"))
    names = {o["id"]: o["category"] for o in gt["objects"]}
    moved = set(gt["moved"])
    ng = {r: node_gt(getattr(res, r)) for r in ("reference", "source")}
    for role in ("reference", "source"):
        print(f"--- {role} nodes")
        for n in getattr(res, role).fusion.graph.nodes:
            g, purity = ng[role][n.id]
            print(
                f"  {n.id:3d} {n.label:14s} n={n.n_points:6d} h={n.height:5.2f} "
                f"ext={np.round(np.sort(n.obb.extent), 2)} "
                f"gt={g}:{names.get(g, 'structure')} purity={purity:.2f}"
            )
    print("--- correspondences")
    for m in res.correspondences.matches:
        gr, gs = ng["reference"][m.reference_node][0], ng["source"][m.source_node][0]
        ok = "OK " if gr == gs and gr >= 0 and gr not in moved else ("MOV" if gr == gs and gr in moved else "BAD")
        print(
            f"  {ok} ref {m.reference_node:3d}({gr}) src {m.source_node:3d}({gs}) score {m.score:.3f} selected "
            f"{m.selected}"
        )
    print("--- hypotheses")
    for h in res.registration.hypotheses:
        he = pair_error(h.transform, np.asarray(gt["T_ref_src"]), True)
        print(
            f"   {h.kind:8s} pair ({h.reference_node}, {h.source_node}) corr {h.n_correspondences} inliers "
            f"{h.n_inliers} "
            f"score {h.score:.3f} support {h.n_support}  RRE {he.rre_deg:.1f} RTE {he.rte_m:.2f}"
        )
    for pair, why in res.registration.skipped:
        print(f"   skipped {pair}: {why}")
    e = pair_error(res.registration.transform, np.asarray(gt["T_ref_src"]), res.registration.valid)
    print(
        f"method {res.registration.method} valid {e.valid} RRE {e.rre_deg:.2f} RTE {e.rte_m:.3f} reason "
        f"{res.registration.reason}"
    )
    print(json.dumps(res.timings))


if __name__ == "__main__":
    sys.exit(main())
