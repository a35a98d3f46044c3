"""Issue 12's measure: an RGB-D pair whose depth maps are 256x192 beside 640x480 RGB (an iPhone
LiDAR export) registers within 5 deg / 0.2 m, as the full-resolution pair does.

The measurement behind the default ``capture.depth_resample`` (docs/formats.md):

    python -m tests.test_capture_lowres --seeds 0 1 2 --frames 30
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from prose.config import PipelineConfig, build_config
from prose.eval.metrics import PairError, pair_error
from prose.eval.synth import SynthConfig, render_pair
from prose.io.capture import load_capture
from prose.runner import register_pair
from tests.capture_bundles import downsample_depth

LOW = (256, 192)
#: A small rendered pair at the issue's RGB size (fewer frames than the default 30 to keep it short).
PAIR = SynthConfig(width=640, height=480, n_frames=12, overlap=0.8)


def lowres_copy(pair: Path, out: Path, size: tuple[int, int] = LOW) -> Path:
    """A copy of a rendered pair whose depth PNGs are rewritten at ``size``."""
    shutil.copytree(pair, out)
    for role in ("reference", "source"):
        downsample_depth(out / role, size)
    return out


def register(pair: Path, gt: dict, conf: PipelineConfig) -> PairError:
    doc = register_pair(conf, pair / "reference", pair / "source").document
    T = np.asarray(doc["transform"]["matrix"])
    return pair_error(T, np.asarray(gt["T_ref_src"]), doc["valid"], doc["transform"]["scale"])


def with_resample(method: str) -> PipelineConfig:
    return build_config(overrides={"capture": {"depth_resample": method}})


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("lowres")
    gt = render_pair(out / "full", 0, PAIR)
    return out, gt


def test_downsampled_depth_is_loaded_at_image_resolution(rendered) -> None:
    out, _ = rendered
    low = lowres_copy(out / "full", out / "low-load")
    full_cap, low_cap = (load_capture(p / "reference") for p in (out / "full", low))
    assert low_cap.depths.shape == full_cap.depths.shape == (PAIR.n_frames, 480, 640)
    both = (full_cap.depths > 0) & (low_cap.depths > 0)
    error = np.abs(low_cap.depths - full_cap.depths)[both]
    # Nearest: most pixels carry the depth of a full-resolution pixel at most 1.25 px away.
    assert np.median(error) < 0.01 and both.sum() > 0.8 * (full_cap.depths > 0).sum()
    np.testing.assert_array_equal(low_cap.intrinsics, full_cap.intrinsics)  # the RGB's K


@pytest.mark.slow
def test_lowres_depth_pair_registers_like_the_full_resolution_pair(rendered) -> None:
    out, gt = rendered
    low = lowres_copy(out / "full", out / "low")
    full_err, low_err = register(out / "full", gt, build_config()), register(low, gt, build_config())
    assert full_err.registered, full_err
    assert low_err.registered and low_err.rre_deg < 5.0 and low_err.rte_m < 0.2, low_err


def measure(seeds: list[int], frames: int, root: Path) -> None:
    """RRE / RTE of the full-resolution pair and of its 256x192 copy under each depth_resample,
    and the per-pixel depth error of each against the full-resolution depth."""
    conf = SynthConfig(width=640, height=480, n_frames=frames)
    for seed in seeds:
        full = root / f"seed{seed}" / "full"
        gt = render_pair(full, seed, conf)
        low = root / f"seed{seed}" / "low"
        if not low.exists():
            lowres_copy(full, low)
        start = time.perf_counter()
        print(
            f"seed {seed}: full-resolution {register(full, gt, build_config())} ({time.perf_counter() - start:.0f} s)"
        )
        reference = load_capture(full / "reference").depths
        for method in ("nearest", "edge_aware"):
            depths = load_capture(low / "reference", with_resample(method).capture).depths
            both = (reference > 0) & (depths > 0)
            err = np.abs(depths - reference)[both]
            print(
                f"seed {seed}: 256x192 {method}: {register(low, gt, with_resample(method))}; depth |error| median "
                f"{np.median(err) * 1000:.1f} mm, > 5 cm {np.mean(err > 0.05):.2%}, coverage "
                f"{both.sum() / (reference > 0).sum():.1%}"
            )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--out", type=Path, default=Path("/tmp/prose-lowres"))
    args = parser.parse_args()
    measure(args.seeds, args.frames, args.out)
