"""The pairs a benchmark runs: rendered synthetic pairs and re-framed ADT pairs, each source in a
random frame of its own."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from prose.config import ConfigError
from prose.transforms import rotation_angle_deg


def synthetic_pairs(levels, seed: int, n: int, out: Path, synth_options: dict) -> list[dict]:
    """One spec per (level, seed); ``synth_options`` apply on top of every level."""
    return [
        {
            "id": f"{lv.name}/{s}",
            "level": lv.name,
            "axis": lv.axis,
            "seed": s,
            "kind": "synthetic",
            "synth": {**lv.synth, **synth_options},
            "dir": str(out / "pairs" / f"{lv.name}-{s}"),
        }
        for s in range(seed, seed + n)
        for lv in levels
    ]  # seed-major: a cut-short run still covers every level


def adt_pairs(root: str | Path, out: Path) -> list[dict]:
    """The pairs of every ``pair.json`` under ``root``, as ``prose import-adt`` writes it: a
    ``pairs`` list of ``{"reference", "source", "T_ref_src"}``, bundle folders relative to the
    pair.json's folder (a file holding one such object at its top level also works)."""
    root = Path(root)
    if not root.is_dir():
        raise ConfigError(f"{root}: ADT dataset folder not found")
    pairs: list[dict] = []
    for path in sorted(root.rglob("pair.json")):
        try:
            doc = json.loads(path.read_text())
            entries = doc["pairs"] if "pairs" in doc else [doc]
            described = [(e["reference"], e["source"], np.asarray(e["T_ref_src"], float)) for e in entries]
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise ConfigError(
                f"{path}: not a pair description ({type(exc).__name__}: {exc}); "
                "expected pairs of reference, source and T_ref_src"
            ) from None
        for ref, src, T in described:
            if T.shape != (4, 4):
                raise ConfigError(f"{path}: T_ref_src must be 4x4, got shape {T.shape}")
            k = len(pairs)
            pairs.append(
                {
                    "id": f"adt/{path.parent.relative_to(root).as_posix()}/{ref}-{src}",
                    "level": "adt",
                    "axis": None,
                    "seed": k,
                    "kind": "adt",
                    "dir": str(out / "pairs" / f"adt-{k:03d}"),
                    "reference": str(path.parent / ref),
                    "source": str(path.parent / src),
                    "T_ref_src": T.tolist(),
                }
            )
    if not pairs:
        raise ConfigError(f"{root}: no pair.json found (see docs/benchmarks.md)")
    return pairs


def random_frame(seed: int) -> np.ndarray:
    """(4, 4) seeded random rigid motion: rotation of at least 20°, translation 1-5 m."""
    rng = np.random.default_rng(seed)
    G = np.eye(4)
    while True:
        G[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        if rotation_angle_deg(G[:3, :3]) >= 20.0:
            break
    v = rng.normal(size=3)
    G[:3, 3] = v / np.linalg.norm(v) * rng.uniform(1.0, 5.0)
    return G


def reframe_bundle(bundle: str | Path, out: str | Path, G: np.ndarray) -> Path:
    """A copy of capture bundle folder ``bundle`` at ``out`` whose world frame is moved by ``G``
    ((4, 4) rigid, X_new = G X_old): camera-to-world poses become ``G @ c2w``, the gravity vector
    ``R_G g``. Every other file is hard-linked (copied across file systems).

    method.md's first trap: ADT windows share one frame (identity ground truth), which would
    measure nothing; the benchmark registers a source in a frame of its own."""
    bundle, out = Path(bundle), Path(out)
    if not (bundle / "transforms.json").is_file():
        raise ConfigError(f"{bundle}: the benchmark needs capture bundle folders with transforms.json")
    for f in bundle.rglob("*"):
        if f.is_file() and f != bundle / "transforms.json":
            dst = out / f.relative_to(bundle)
            dst.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(f, dst)
            except OSError:
                shutil.copy2(f, dst)
    doc = json.loads((bundle / "transforms.json").read_text())
    for frame in doc["frames"]:
        frame["transform_matrix"] = (G @ np.asarray(frame["transform_matrix"], float)).tolist()
    if "gravity" in doc:
        doc["gravity"] = (G[:3, :3] @ np.asarray(doc["gravity"], float)).tolist()
    (out / "transforms.json").write_text(json.dumps(doc, indent=1) + "\n")
    return out
