"""From frames to one :class:`~prose.models.base.Prediction` per capture (no torch here).

Long captures run in windows of W frames sharing O frames (:func:`plan_windows`), so GPU memory
stays bounded; W comes from the model's published frames-vs-memory figures and
``geometry.model.gpu_memory_gb``. Each window is reconstructed on its own, in its own frame and
(for VGGT) its own scale, then brought into one frame:

- with the capture's poses (``use_capture_poses``): every window is fitted to them by Sim(3)
  (:func:`align_cameras`), so no error accumulates and the result is in the capture's world
  frame, metric when the capture is;
- otherwise: window k is fitted to the already merged windows by a robust Umeyama Sim(3) on
  the overlap frames' pixels that are confident in both (the same pixel of the same frame is
  the same surface point), falling back to the overlap cameras when too few pixels agree.

A non-metric result is then scaled so its median camera height above the floor is
``camera_height_m`` (a hand-held / head-mounted prior), keeping the metre thresholds of later
stages meaningful; it stays flagged non-metric, so registration still estimates scale.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from prose.config import ConfigError, GeometryModelConfig
from prose.gravity import floor_height, up_axis
from prose.io.capture import Capture
from prose.models.base import ModelSpec, Prediction
from prose.models.geometry_math import (
    align_cameras,
    frames_for_memory,
    plan_windows,
    robust_umeyama,
    transform_cameras,
    unproject,
)

MIN_ALIGN_POINTS = 100  # below this many agreeing overlap pixels, windows are fitted on cameras


def window_size(spec: ModelSpec, mconf: GeometryModelConfig) -> int:
    """Frames per window: the configured count, else the most the memory budget allows."""
    if mconf.window_frames is not None:
        window = mconf.window_frames
    else:
        try:
            window = frames_for_memory(mconf.gpu_memory_gb, spec.memory_gb)
        except ValueError as exc:
            raise ConfigError(
                f"geometry.model.gpu_memory_gb = {mconf.gpu_memory_gb}: {exc} ({spec.memory_source})"
            ) from None
    if window <= mconf.window_overlap:
        raise ConfigError(
            f"geometry.model: a window of {window} frames (window_frames / gpu_memory_gb) must be larger "
            f"than window_overlap = {mconf.window_overlap}"
        )
    return window


def confident(pred: Prediction, min_confidence: float, percentile: float) -> Prediction:
    """``pred`` with ``valid`` also requiring confidence >= max(min_confidence, the window's
    ``percentile``-th confidence percentile); depth set to 0 where not valid."""
    values = pred.confidence[pred.valid]
    floor = max(min_confidence, float(np.percentile(values, percentile)) if percentile > 0 and values.size else 0.0)
    valid = pred.valid & (pred.confidence >= floor)
    return Prediction(
        np.where(valid, pred.depth, 0).astype(np.float32), pred.confidence, valid, pred.cam_to_world, pred.intrinsics
    )


def overlap_pairs(a: Prediction, b: Prediction, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """World points of the same pixels valid in both predictions of the same frames: (N, 3)
    in ``a``'s frame and (N, 3) in ``b``'s, at most ``max_points`` (evenly strided)."""
    both = a.valid & b.valid
    total = int(both.sum())
    stride = max(1, total // max_points)
    width = a.depth.shape[2]
    pa, pb = [], []
    for f in range(len(both)):
        pix = np.flatnonzero(both[f].reshape(-1))[::stride]
        if pix.size:
            pa.append(unproject(a.depth[f], a.intrinsics[f], a.cam_to_world[f], pix, width))
            pb.append(unproject(b.depth[f], b.intrinsics[f], b.cam_to_world[f], pix, width))
    if not pa:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(pa), np.concatenate(pb)


def fit_window(
    merged: Prediction, window: Prediction, max_points: int = 20_000
) -> tuple[float, np.ndarray, np.ndarray, dict]:
    """Sim(3) taking ``window`` onto ``merged`` (both the overlap frames only)."""
    dst, src = overlap_pairs(merged, window, max_points)
    if len(src) >= MIN_ALIGN_POINTS:
        s, R, t, inl = robust_umeyama(src, dst)
        res = np.linalg.norm(dst[inl] - (s * src[inl] @ R.T + t), axis=1)
        depth_scale = float(np.median(merged.depth[merged.valid])) if merged.valid.any() else 1.0
        return (
            s,
            R,
            t,
            {
                "aligned_on": "overlap_points",
                "n_pairs": int(len(src)),
                "n_inliers": int(inl.sum()),
                "median_residual_rel": float(np.median(res) / depth_scale),
            },
        )
    if len(window.cam_to_world) < 2:
        raise RuntimeError(
            f"windows share {len(window.cam_to_world)} frame(s) with only {len(src)} agreeing pixels: "
            "too little to align them; raise geometry.model.window_overlap"
        )
    s, R, t, report = align_cameras(window.cam_to_world, merged.cam_to_world)
    return s, R, t, {"aligned_on": "overlap_cameras", "n_pairs": int(len(src)), **report}


def moved(pred: Prediction, s: float, R: np.ndarray, t: np.ndarray) -> Prediction:
    """``pred`` after x -> s R x + t: poses moved, depths scaled by s."""
    return Prediction(
        (pred.depth * s).astype(np.float32),
        pred.confidence,
        pred.valid,
        transform_cameras(pred.cam_to_world, s, R, t),
        pred.intrinsics,
    )


def stitch(
    windows: Iterable[Prediction], spans: list[tuple[int, int]], given_c2w: np.ndarray | None = None
) -> tuple[Prediction, list[dict]]:
    """One prediction for frames 0..spans[-1][1] from per-window ones, in the frame of
    ``given_c2w`` (F, 4, 4) when given, else of the first window. Overlap frames keep the
    earlier window's prediction. ``windows`` may be a generator: each window is merged as
    it arrives, so only one is held besides the result. Returns it and one report per window."""
    F = spans[-1][1]
    out = None
    filled = np.zeros(F, bool)
    reports = []
    for (start, stop), win in zip(spans, windows):
        if out is None:
            H, W = win.depth.shape[1:]
            out = Prediction(
                np.zeros((F, H, W), np.float32),
                np.zeros((F, H, W), np.float32),
                np.zeros((F, H, W), bool),
                np.tile(np.eye(4), (F, 1, 1)),
                np.tile(np.eye(3), (F, 1, 1)),
            )
        frames = np.arange(start, stop)
        if given_c2w is not None:
            s, R, t, rep = align_cameras(win.cam_to_world, given_c2w[frames])
            rep = {"aligned_on": "capture_poses", **rep}
        elif not filled.any():
            s, R, t, rep = 1.0, np.eye(3), np.zeros(3), {"aligned_on": "first_window"}
        else:
            shared = filled[frames]
            s, R, t, rep = fit_window(out.take(frames[shared]), win.take(np.flatnonzero(shared)))
        angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
        reports.append(
            {
                "frames": [int(start), int(stop)],
                **rep,
                "scale": float(s),
                "rotation_deg": angle,
                "translation": [float(x) for x in t],
            }
        )
        win = moved(win, s, R, t)
        new = ~filled[frames]
        dst = frames[new]
        out.depth[dst], out.confidence[dst], out.valid[dst] = win.depth[new], win.confidence[new], win.valid[new]
        out.cam_to_world[dst], out.intrinsics[dst] = win.cam_to_world[new], win.intrinsics[new]
        filled[dst] = True
    if out is None:
        raise ValueError("stitch: no window prediction to merge")
    return out, reports


def camera_height_scale(
    pred: Prediction,
    height_m: float,
    stride: int = 8,
    gravity: np.ndarray | None = None,
    mode: str = "auto",
    where: str = "capture",
) -> tuple[float, dict]:
    """Factor that makes the median camera height above the floor ``height_m``.

    The prediction is first brought near metres (median depth 2 m) so the metre-based gravity
    estimator works; up and the floor come from :func:`prose.gravity.up_axis` (``gravity``: a
    bundle's (3,) gravity in the prediction's world frame, or None; ``mode``: the
    ``geometry.gravity`` setting; ``where`` names the capture) and
    :func:`prose.gravity.floor_height`. Returns the factor and a report; factor 2 m / median
    depth when no floor is found.
    """
    width = pred.depth.shape[2]
    parts = [
        unproject(
            pred.depth[f],
            pred.intrinsics[f],
            pred.cam_to_world[f],
            np.flatnonzero(pred.valid[f].reshape(-1))[::stride],
            width,
        )
        for f in range(len(pred.depth))
    ]
    pts = np.concatenate(parts) if parts else np.zeros((0, 3))
    if len(pts) < 100:
        raise RuntimeError(
            "the geometry model left fewer than 100 confident points in this capture; "
            "lower geometry.model.confidence_percentile or geometry.min_confidence"
        )
    s0 = 2.0 / float(np.median(pred.depth[pred.valid]))
    cams = pred.cam_to_world.copy()
    cams[:, :3, 3] *= s0
    up, source = up_axis(gravity, (pts * s0).astype(np.float32), cams, mode, where)
    floor = floor_height(pts * s0, up)
    cam_height = float(np.median(cams[:, :3, 3] @ up) - floor)
    if cam_height < 0.2:  # cameras at the floor: no usable floor under them
        return s0, {"camera_height_m": height_m, "factor": s0, "measured_height": None, "up_source": source}
    return s0 * height_m / cam_height, {
        "camera_height_m": height_m,
        "factor": s0 * height_m / cam_height,
        "measured_height": cam_height / s0,
        "up_source": source,
    }


def predict_capture(
    adapter, spec: ModelSpec, capture: Capture, mconf: GeometryModelConfig, min_confidence: float
) -> tuple[Prediction, dict, bool]:
    """Run ``adapter`` over the capture in windows and merge them.

    Returns the prediction, an info dict (windows, alignments, scale prior) and whether it is
    in the capture's own world frame (aligned to its poses).
    """
    given_c2w = capture.cam_to_world if mconf.use_capture_poses else None  # the frame of the result
    input_c2w = given_c2w if spec.accepts_poses else None
    input_K = capture.intrinsics if mconf.use_capture_intrinsics and spec.accepts_calibration else None
    use_poses, give_poses, give_K = given_c2w is not None, input_c2w is not None, input_K is not None
    window = window_size(spec, mconf)
    spans = plan_windows(capture.n_frames, window, mconf.window_overlap)
    preds = (
        confident(
            adapter.predict(
                capture.images[start:stop],
                intrinsics=None if input_K is None else input_K[start:stop],
                cam_to_world=None if input_c2w is None else input_c2w[start:stop],
                metric_inputs=capture.metric,
            ),
            min_confidence,
            mconf.confidence_percentile,
        )
        for start, stop in spans
    )
    merged, reports = stitch(preds, spans, given_c2w)
    info = {
        "model": spec.backend,
        "window_frames": window,
        "window_overlap": mconf.window_overlap,
        "memory_source": spec.memory_source,
        "windows": reports,
        "capture_poses_used": bool(use_poses),
        "capture_poses_input": bool(give_poses),
        "capture_intrinsics_input": bool(give_K),
        "scale_prior": None,
        "valid_pixel_fraction": float(merged.valid.mean()),
    }
    if capture.intrinsics is not None:
        # Diagnostic: how far the predicted focal lengths are from the capture's own.
        rel = merged.intrinsics[:, [0, 1], [0, 1]] / capture.intrinsics[:, [0, 1], [0, 1]] - 1
        info["focal_error_rel_median"] = float(np.median(np.abs(rel)))
    metric = capture.metric if use_poses else spec.metric
    if not metric and mconf.camera_height_m is not None and not use_poses:
        factor, info["scale_prior"] = camera_height_scale(merged, mconf.camera_height_m)
        merged = moved(merged, factor, np.eye(3), np.zeros(3))
    return merged, info, use_poses
