"""Aria Digital Twin (ADT) sequences as capture bundles (``prose import-adt``, docs/formats.md).

``import_adt(sequence_dir, out, conf)`` reads one ADT sequence (``video.vrs``,
``depth_images.vrs``, ``segmentations.vrs``, ``aria_trajectory.csv``, ``instances.json``,
``metadata.json``) through ``projectaria_tools`` (the ``aria`` extra, imported only here) and
writes capture bundles that ``prose.io.capture.load_capture`` reads: RGB, metric depth, poses,
gravity and the ground-truth instance masks as a ``provided`` segmentation.

Camera. The Aria RGB camera (stream ``214-1``) is a Fisheye624 camera mounted on its side. Every
kept frame is resampled to a linear pinhole camera of ``size_px`` x ``size_px`` with the same
optical centre and axes (RGB bilinear; depth and instance ids nearest-neighbour, so ids are never
blended). With ``upright`` (the default) the image is then turned 90 degrees clockwise, which
brings gravity to the bottom of the picture, and the camera frame turns with it: the upright
camera's axes are ``(x', y', z') = (-y, x, z)`` of the linear one, so pose and pixels stay
consistent. Axes are OpenCV (x right, y down, z forward) like the raw Aria camera frame, and
the pose written is ``T_scene_device @ T_device_camera`` (then that turn), in the bundle's OpenGL
convention.

Depth. ADT depth is z-depth along the optical axis in millimetres (a point is ``d * (x, y, 1)``
on the calibration's unprojected ray). Both cameras share the optical axis, so the rectified map
keeps the same values; it is written as uint16 millimetres.

Frames. The RGB capture times whose depth, segmentation and pose lie within ``max_sync_ms`` of
them are candidates (ADT renders its ground truth at the trajectory's times, about 0.1 ms after
the RGB capture time); they are sampled one every ``interval_s`` exactly as the bundle loader
samples (``prose.io.capture.sample_by_time``), so loading the bundle keeps every frame.

Instances. The room shell (ADT category ``shelter``, e.g. ``ApartmentEnv``: walls, floor,
ceiling) and people are structure: mask value 0. The other ADT object instances get small ids
1..N, ranked by ADT instance id over the whole sequence, so an object has the same id in every
window. ``instances.json`` names them by their ADT category; ``adt.json`` keeps the ADT ids.

Windows. ``windows = n > 1`` cuts the sampled frames into n equal time spans, written as
``OUT/window_00`` ... with ``OUT/pair.json``; every two windows make a pair whose ground truth
is the identity (all windows are in the ADT scene frame). The benchmark puts the source in a
random frame of its own before registering.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from prose.config import validate
from prose.io.adt_sequence import (
    RGB_STREAM,
    ADTError,
    ADTImportConfig,
    ADTSource,
    AriaSequence,
    Instance,
    RectifiedFrame,
)
from prose.io.artifacts import write_json
from prose.io.capture import GL_TO_CV, sample_by_time

PAIR_VERSION = 1
#: Upright turn: the upright camera's axes expressed in the linear camera's, c2w_up = c2w @ _CW90.
_CW90 = np.array([[0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
#: What an import writes into OUT (and only this is removed by ``overwrite``).
_BUNDLE_ENTRIES = ("images", "depth", "masks", "transforms.json", "instances.json", "adt.json")
_PAIR_FILE = "pair.json"


# --------------------------------------------------------------------------- the projectaria_tools side


# --------------------------------------------------------------------------- pure helpers


def split_windows(times_s: np.ndarray, n: int) -> list[np.ndarray]:
    """Indices of ``times_s`` (increasing) in each of ``n`` equal time spans from first to last."""
    times_s = np.asarray(times_s, np.float64)
    if n == 1 or times_s.size == 0:
        return [np.arange(times_s.size)]
    span = (times_s[-1] - times_s[0]) / n
    which = (
        np.zeros(times_s.size, np.int64)
        if span <= 0
        else np.minimum(((times_s - times_s[0]) / span).astype(np.int64), n - 1)
    )
    return [np.flatnonzero(which == k) for k in range(n)]


def object_ids(instances: dict[int, Instance], structure_categories: Sequence[str]) -> dict[int, int]:
    """ADT instance id -> bundle id 1..N for the objects (structure and people are left out)."""
    kept = sorted(
        i for i, inst in instances.items() if inst.kind == "object" and inst.category not in structure_categories
    )
    if len(kept) > 65535:
        raise ADTError(f"{len(kept)} object instances do not fit uint16 masks (at most 65535)")
    return {adt_id: k + 1 for k, adt_id in enumerate(kept)}


def remap_ids(ids: np.ndarray, id_map: dict[int, int]) -> np.ndarray:
    """(H, W) uint64 ADT ids -> (H, W) uint16 bundle ids (0 for unknown, structure and none)."""
    keys = np.array(sorted(id_map), np.uint64)
    if keys.size == 0:
        return np.zeros(ids.shape, np.uint16)
    values = np.array([id_map[int(k)] for k in keys], np.uint16)
    pos = np.clip(np.searchsorted(keys, ids), 0, keys.size - 1)
    return np.where(keys[pos] == ids, values[pos], 0).astype(np.uint16)


def to_upright(frame: RectifiedFrame) -> RectifiedFrame:
    """The frame turned 90 degrees clockwise, its camera with it (module docstring).

    Upright pixel (u', v') shows linear pixel (v', S-1-u'); the camera-to-world gains ``_CW90``.
    """
    turn = lambda a: np.ascontiguousarray(np.rot90(a, k=-1))  # noqa: E731
    return RectifiedFrame(
        frame.t_ns, turn(frame.rgb), turn(frame.depth_mm), turn(frame.ids), frame.T_scene_camera @ _CW90
    )


# --------------------------------------------------------------------------- writing


def _clear(out: Path, overwrite: bool) -> None:
    """Make room in ``out``: refuse earlier output unless ``overwrite``, then remove only that."""
    ours = [out / name for name in (*_BUNDLE_ENTRIES, _PAIR_FILE)] + sorted(out.glob("window_[0-9][0-9]"))
    stale = [p for p in ours if p.exists() or p.is_symlink()]
    if stale and not overwrite:
        raise FileExistsError(
            f"{out}: already holds an import ({stale[0].name}); pass overwrite=True (CLI: --overwrite) to replace it"
        )
    for p in stale:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
    out.mkdir(parents=True, exist_ok=True)


def _write_bundle(
    bundle: Path,
    seq: ADTSource,
    times_ns: np.ndarray,
    id_map: dict[int, int],
    conf: ADTImportConfig,
    window: dict[str, Any] | None,
) -> set[int]:
    """Write one capture bundle of the frames at ``times_ns``; returns the bundle ids seen.

    transforms.json is written last, so a bundle that has one is complete.
    """
    for sub in ("images", "depth", "masks"):
        (bundle / sub).mkdir(parents=True, exist_ok=True)
    frames: list[dict[str, Any]] = []
    seen: set[int] = set()
    for i, t_ns in enumerate(int(t) for t in times_ns):
        fr = seq.frame(t_ns)
        if conf.upright:
            fr = to_upright(fr)
        mask = remap_ids(fr.ids, id_map)
        seen.update(int(v) for v in np.unique(mask) if v > 0)
        name = f"{i:06d}"
        Image.fromarray(fr.rgb).save(bundle / "images" / f"{name}.jpg", quality=conf.jpeg_quality)
        Image.fromarray(fr.depth_mm).save(bundle / "depth" / f"{name}.png", compress_level=1)
        Image.fromarray(mask).save(bundle / "masks" / f"{name}.png", compress_level=1)
        frames.append(
            {
                "file_path": f"images/{name}.jpg",
                "depth_file_path": f"depth/{name}.png",
                "mask_path": f"masks/{name}.png",
                "transform_matrix": (fr.T_scene_camera @ GL_TO_CV).tolist(),
                "timestamp": t_ns / 1e9,
                "timestamp_ns": t_ns,
            }
        )
    by_bundle = {v: k for k, v in id_map.items()}
    write_json(bundle / "instances.json", {str(i): seq.instances[by_bundle[i]].category for i in sorted(seen)})
    write_json(
        bundle / "adt.json", _provenance(seq, conf, window, {i: seq.instances[by_bundle[i]] for i in sorted(seen)})
    )
    f, s = conf.focal(), conf.size_px
    # Linear camera principal point (S-1)/2 with pixel centres on integers = S/2 in prose's convention.
    write_json(
        bundle / "transforms.json",
        {
            "camera_model": "PINHOLE",
            "fl_x": f,
            "fl_y": f,
            "cx": s / 2,
            "cy": s / 2,
            "w": s,
            "h": s,
            "depth_unit_scale_factor": 0.001,
            "metric": True,
            "gravity": seq.gravity.tolist(),
            "frames": frames,
        },
    )
    return seen


def _provenance(
    seq: ADTSource, conf: ADTImportConfig, window: dict[str, Any] | None, present: dict[int, Instance]
) -> dict[str, Any]:
    """adt.json: where the bundle came from and the ADT identity of each bundle id."""
    return {
        "version": PAIR_VERSION,
        "sequence": str(seq.path),
        "scene": seq.scene,
        "stream": RGB_STREAM,
        "config": conf.model_dump(mode="json"),
        "frame": "ADT scene frame (y up), metres",
        "window": window,
        "instances": {
            str(i): {
                "adt_id": inst.adt_id,
                "name": inst.name,
                "prototype": inst.prototype,
                "category": inst.category,
                "motion": inst.motion,
            }
            for i, inst in present.items()
        },
    }


def _windows_of(seq: ADTSource, conf: ADTImportConfig) -> tuple[np.ndarray, list[np.ndarray]]:
    """Sampled frame times (ns) and their split into windows; refuses a window under 2 frames."""
    usable = np.asarray(seq.frame_times_ns(), np.int64)
    kept = usable[sample_by_time(list(usable / 1e9), conf.interval_s)] if usable.size else usable
    parts = split_windows(kept / 1e9, conf.windows)
    counts = [int(p.size) for p in parts]
    if min(counts) < 2:
        span = (usable[-1] - usable[0]) / 1e9 if usable.size else 0.0
        got = f"{counts[0]} frame(s)" if conf.windows == 1 else f"{conf.windows} windows of {counts} frames"
        raise ADTError(
            f"{seq.path}: {got} after sampling one every {conf.interval_s} s ({usable.size} RGB frames have depth, "
            f"segmentation and pose, over {span:.3f} s); a capture needs at least 2 frames: lower interval_s"
            + (" or use fewer windows" if conf.windows > 1 else "")
        )
    return kept, parts


def write_sequence(seq: ADTSource, out: str | Path, conf: ADTImportConfig, overwrite: bool = False) -> dict[str, Any]:
    """Write ``seq`` as one bundle at ``out``, or ``conf.windows`` bundles plus pair.json.

    Returns a summary: {"bundles": [{"path", "n_frames", "instances"}], "pair": path or None}.
    """
    out = Path(out)
    kept, parts = _windows_of(seq, conf)
    _clear(out, overwrite)
    id_map = object_ids(seq.instances, conf.structure_categories)
    if conf.windows == 1:
        seen = _write_bundle(out, seq, kept, id_map, conf, None)
        return {"bundles": [{"path": str(out), "n_frames": int(kept.size), "instances": len(seen)}], "pair": None}
    windows = []
    for k, idx in enumerate(parts):
        times = kept[idx]
        info = {
            "index": k,
            "name": f"window_{k:02d}",
            "start_s": times[0] / 1e9,
            "end_s": times[-1] / 1e9,
            "n_frames": int(times.size),
        }
        seen = _write_bundle(out / info["name"], seq, times, id_map, conf, info)
        windows.append({**info, "instances": sorted(seen)})
    write_json(out / _PAIR_FILE, pair_document(seq, windows))
    return {
        "bundles": [
            {"path": str(out / w["name"]), "n_frames": w["n_frames"], "instances": len(w["instances"])} for w in windows
        ],
        "pair": str(out / _PAIR_FILE),
    }


def pair_document(seq: ADTSource, windows: list[dict[str, Any]]) -> dict[str, Any]:
    """pair.json: the windows and every pair of them, with the identity ground truth."""
    pairs = []
    for a in range(len(windows)):
        for b in range(a + 1, len(windows)):
            shared = sorted(set(windows[a]["instances"]) & set(windows[b]["instances"]))
            pairs.append(
                {
                    "reference": windows[a]["name"],
                    "source": windows[b]["name"],
                    "T_ref_src": np.eye(4).tolist(),
                    "shared_instances": shared,
                }
            )
    return {
        "version": PAIR_VERSION,
        "sequence": str(seq.path),
        "scene": seq.scene,
        "frame": "every window is in the ADT scene frame (y up), so T_ref_src is the identity; "
        "put the source in a random frame of its own before registering",
        "windows": windows,
        "pairs": pairs,
    }


def import_adt(
    sequence_dir: str | Path, out: str | Path, conf: ADTImportConfig | None = None, overwrite: bool = False
) -> dict[str, Any]:
    """Import one ADT sequence folder into ``out`` (see the module docstring and docs/formats.md)."""
    conf = conf or ADTImportConfig()
    return write_sequence(AriaSequence(sequence_dir, conf), out, conf, overwrite)


def main_import_adt(
    sequence_dir: str | Path, out: str | Path, overwrite: bool = False, **overrides: Any
) -> dict[str, Any]:
    """CLI entry (``prose import-adt SEQUENCE_DIR OUT``): ``overrides`` are ADTImportConfig fields."""
    return import_adt(sequence_dir, out, validate(ADTImportConfig, overrides, "ADT import configuration"), overwrite)
