"""What a pair writes: the random source frame, the rendered frames of each capture (RGB, depth,
masks), transforms.json, instances.json and the ground truth of gt.json."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from prose.eval.synth.config import FRAME_INTERVAL_S, GT_VERSION, SynthConfig
from prose.eval.synth.layout import _centre
from prose.eval.synth.objects import _Object, _unit
from prose.eval.synth.render import _cast, _corrupt_depth, _intrinsics, _NoiseBank, _pixel_directions, _Scene, _shade
from prose.eval.synth.room import _Room
from prose.io.capture import GL_TO_CV

_MIN_ROTATION_DEG = 20.0  # the source frame is always visibly rotated


def _source_frame(rng: np.random.Generator, conf: SynthConfig) -> np.ndarray:
    """(4, 4) rigid G = [R_G, t_G]: the source world is ``s * G`` applied to the reference world."""
    while True:
        if conf.rotation == "full":
            q = _unit(rng.normal(size=4))  # uniform on SO(3)
            w, x, y, z = q
            R = np.array(
                [
                    [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
                ]
            )
        else:
            a = rng.uniform(-math.pi, math.pi)
            R = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        if math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1))) >= _MIN_ROTATION_DEG:
            break
    G = np.eye(4)
    G[:3, :3] = R
    G[:3, 3] = _unit(rng.normal(size=3)) * rng.uniform(*conf.translation_m)
    return G


def _to_source(G: np.ndarray, scale: float, c2w: np.ndarray) -> np.ndarray:
    """Camera poses in the source world: rotation R_G R_c (still rigid), translation scaled."""
    out = G @ c2w
    out[..., :3, 3] *= scale
    return out


def _write_capture(bundle: Path, scene: _Scene, c2w: np.ndarray, conf: SynthConfig, rng, scale: float) -> np.ndarray:
    """Render and write every frame of one capture; returns (max_id + 1,) mask pixel counts.

    ``c2w`` is in the reference world (the scene's); depth is multiplied by ``scale`` on writing.
    """
    for sub in ("images", "depth", "masks"):
        (bundle / sub).mkdir(parents=True, exist_ok=True)
    K = _intrinsics(conf.width, conf.height, conf.fov_deg)
    dirs_cam = _pixel_directions(K, conf.width, conf.height)
    shape = (conf.height, conf.width)
    counts = np.zeros(int(scene.object_id.max()) + 1, np.int64)
    chunk = max(1, 1_500_000 // len(dirs_cam))  # ~1.5 M rays per cast keeps memory small
    noise = _NoiseBank(rng, 3 * chunk * len(dirs_cam), conf.image_noise)
    for start in range(0, len(c2w), chunk):
        hits = _cast(scene, c2w[start : start + chunk], dirs_cam)
        n = len(hits.depth) // len(dirs_cam)
        rgb = _shade(scene, hits, noise.take(len(hits.gid))).reshape(n, *shape, 3)
        masks = (np.take(scene.object_id, np.maximum(hits.gid, 0)) * (hits.gid >= 0)).reshape(n, *shape)
        depth = _corrupt_depth(hits.depth.reshape(n, *shape), rng, conf)
        counts += np.bincount(masks.ravel(), minlength=len(counts))
        for k in range(n):
            _write_frame(bundle, start + k, rgb[k], depth[k] * scale, masks[k], conf)
    return counts


def _write_frame(
    bundle: Path, index: int, rgb: np.ndarray, depth_m: np.ndarray, mask: np.ndarray, conf: SynthConfig
) -> None:
    name = f"{index:06d}"
    image = Image.fromarray(rgb)
    if conf.image_format == "jpg":
        image.save(bundle / "images" / f"{name}.jpg", quality=conf.jpeg_quality)
    else:
        image.save(bundle / "images" / f"{name}.png", compress_level=1)
    mm = np.rint(depth_m * 1000.0)
    mm[mm > 65535] = 0
    # Low zlib levels: PNG compression would otherwise dominate the run time.
    Image.fromarray(mm.astype(np.uint16)).save(bundle / "depth" / f"{name}.png", compress_level=1)
    Image.fromarray(mask.astype(np.uint16)).save(bundle / "masks" / f"{name}.png", compress_level=1)


def _transforms(c2w_cv: np.ndarray, conf: SynthConfig, gravity: np.ndarray, metric: bool) -> dict[str, Any]:
    K = _intrinsics(conf.width, conf.height, conf.fov_deg)
    doc: dict[str, Any] = {
        "fl_x": K[0, 0],
        "fl_y": K[1, 1],
        "cx": K[0, 2],
        "cy": K[1, 2],
        "w": conf.width,
        "h": conf.height,
        "depth_unit_scale_factor": 0.001,
        "metric": metric,
    }
    if conf.gravity:
        doc["gravity"] = gravity.tolist()
    doc["frames"] = [
        {
            "file_path": f"images/{i:06d}.{conf.image_format}",
            "depth_file_path": f"depth/{i:06d}.png",
            "mask_path": f"masks/{i:06d}.png",
            "transform_matrix": (c2w_cv[i] @ GL_TO_CV).tolist(),
            "timestamp": i * FRAME_INTERVAL_S,
        }
        for i in range(len(c2w_cv))
    ]
    return doc


def _instances(objects: list[_Object], counts: np.ndarray) -> dict[str, str]:
    """id -> category for the objects that appear in the capture's masks."""
    return {
        str(o.id): o.category for o in sorted(objects, key=lambda o: o.id) if o.id < len(counts) and counts[o.id] > 0
    }


def _ground_truth(
    seed: int, conf: SynthConfig, room: _Room, src_objects, changes, G, counts, overlap
) -> dict[str, Any]:
    moved, removed = changes
    s = conf.source_scale
    S = np.diag([s, s, s, 1.0]) @ G  # reference world -> source world
    T = np.eye(4)
    T[:3, :3] = G[:3, :3].T / s
    T[:3, 3] = -G[:3, :3].T @ G[:3, 3]
    src = {o.id: o for o in src_objects}
    objects = []
    box = lambda v: None if v is None else [v.min(1).tolist(), v.max(1).tolist()]  # noqa: E731
    for o in sorted(room.objects, key=lambda o: o.id):
        v_ref = o.world_vertices()
        v_src = S[:3, :3] @ src[o.id].world_vertices() + S[:3, 3:] if o.id in src else None
        # One centre per object state, taken in the reference world (z up) and mapped: an AABB
        # centre taken in the rotated source frame would not be the same point.
        c_src = (S[:3, :3] @ _centre(src[o.id]) + S[:3, 3]).tolist() if o.id in src else None
        objects.append(
            {
                "id": o.id,
                "category": o.category,
                "in_reference": True,
                "in_source": o.id in src,
                "moved": o.id in moved,
                "removed": o.id in removed,
                "center_reference": _centre(o).tolist(),
                "center_source": c_src,
                "aabb_reference": box(v_ref),
                "aabb_source": box(v_src),
                "pixels_reference": int(counts[0][o.id]),
                "pixels_source": int(counts[1][o.id]) if o.id in src else 0,
            }
        )
    return {
        "version": GT_VERSION,
        "seed": seed,
        "config": conf.model_dump(mode="json"),
        "T_ref_src": T.tolist(),
        "scale_ref_src": 1.0 / s,
        "objects": objects,
        "moved": moved,
        "removed": removed,
        "up_reference": [0.0, 0.0, 1.0],
        "up_source": (G[:3, :3] @ [0.0, 0.0, 1.0]).tolist(),
        "room_size": list(room.size),
        "overlap": {"target": conf.overlap, "measured": overlap[0], "yaw_offset_deg": overlap[1]},
    }
