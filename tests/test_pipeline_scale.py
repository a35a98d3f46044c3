"""End to end on a non-metric rendered pair: the source rendered at 2x (prose.eval.synth
``source_scale``) goes through geometry's camera-height prior, the appearance matcher's scale
search and Sim(3) registration, and the result document comes back in the captures' frames."""

import numpy as np
import pytest

from prose.config import build_config
from prose.eval.metrics import pair_error
from prose.eval.synth import SynthConfig, render_pair
from prose.io.capture import load_capture
from prose.runner import register_pair
from prose.stages import geometry
from tests.helpers import grid_points

pytestmark = pytest.mark.slow

#: The service tests' small pair (tests/service/conftest.py SMALL_PAIR), source at 2x.
SCALE = 2.0
PAIR = SynthConfig(width=160, height=120, n_frames=8, overlap=0.8, source_scale=SCALE)


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    out = tmp_path_factory.mktemp("scaled")
    gt = render_pair(out, 0, PAIR)
    return out, gt


def test_rgbd_prior_puts_the_cameras_at_the_configured_height(pair):
    out, _ = pair
    conf = build_config().geometry
    src = load_capture(out / "source", build_config().capture, name="source")
    geo = geometry.run(conf, src)
    assert not geo.metric and geo.info["scale_prior"]["up_source"] == "bundle"  # the bundle's gravity
    assert geo.capture_scale == geo.info["scale_prior"]["factor"]
    heights = geo.cam_to_world[:, :3, 3] @ geo.up - geo.floor_height
    assert np.median(heights) == pytest.approx(conf.model.camera_height_m, abs=0.05)
    # The rendered cameras stand 1.4-1.7 m high: the factor undoes most of the 2x.
    assert 0.8 < geo.capture_scale * SCALE < 1.2
    # Depth and camera positions are scaled together: the same pixels, multiplied points.
    plain = geometry.run(
        conf.model_copy(
            update={
                "model": conf.model.model_copy(update={"camera_height_m": None}),
                "max_depth_m": 100.0,
                "min_depth_m": 0.0,
            }
        ),
        src,
    )
    assert "scale_prior" not in plain.info and plain.capture_scale == 1.0
    wide = geometry.run(conf.model_copy(update={"max_depth_m": 100.0, "min_depth_m": 0.0}), src)
    assert np.array_equal(wide.pixel_down >= 0, plain.pixel_down >= 0)
    kept = plain.pixel_down >= 0
    np.testing.assert_allclose(
        grid_points(wide)[kept], grid_points(plain)[kept] * wide.capture_scale, rtol=1e-4, atol=1e-4
    )


def test_metric_capture_is_not_rescaled(pair):
    out, _ = pair
    ref = geometry.run(build_config().geometry, load_capture(out / "reference", build_config().capture))
    assert ref.metric and "scale_prior" not in ref.info and ref.capture_scale == 1.0


def test_non_metric_pair_registers_end_to_end_with_its_scale(pair):
    out, gt = pair
    result = register_pair(build_config(), out / "reference", out / "source")
    doc = result.document
    assert result.correspondences.info["scale"]["estimated"]  # the matcher searched the scale
    assert doc["valid"] and doc["transform"]["scale_estimated"]
    err = pair_error(
        np.asarray(doc["transform"]["matrix"]), np.asarray(gt["T_ref_src"]), doc["valid"], doc["transform"]["scale"]
    )
    # Measured: scale 0.16 % off, RRE 0.08 deg, RTE 1.3 cm.
    assert doc["transform"]["scale"] * SCALE == pytest.approx(1.0, abs=0.02)
    assert err.registered and err.rre_deg < 1.0 and err.rte_m < 0.05, err
    f = doc["inputs"]["source"]["capture_scale"]
    assert f == result.source.geometry.capture_scale != 1.0
    # The document's source scene graph is in the capture's own frame (the artifact's / f).
    node = result.source.fusion.graph.nodes[0]
    np.testing.assert_allclose(
        np.asarray(doc["scene_graphs"]["source"]["nodes"][0]["centroid"]) * f, node.centroid, atol=1e-3
    )
    # Most selected correspondences are true pairs (their centroids agree under the truth).
    T_gt = np.asarray(gt["T_ref_src"])
    ref_nodes = {n["id"]: n for n in doc["scene_graphs"]["reference"]["nodes"]}
    src_nodes = {n["id"]: n for n in doc["scene_graphs"]["source"]["nodes"]}
    selected = [m for m in doc["correspondences"] if m["selected"]]
    close = [
        np.linalg.norm(
            T_gt[:3, :3] @ src_nodes[m["source_node"]]["centroid"]
            + T_gt[:3, 3]
            - ref_nodes[m["reference_node"]]["centroid"]
        )
        < 0.3
        for m in selected
    ]
    assert len(selected) >= 3 and np.mean(close) >= 0.8, close
