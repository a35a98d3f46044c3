"""RGB frames with the device's poses (a bundle without depth, as a headset or phone exports it)
through the whole chain with a model geometry backend: the transform returned is between the two
**device** world frames, metric because the poses are, and every camera of the result is the
device's pose. The network is the numpy double of tests/test_geometry_da3.py shown the frames of
both captures (so it returns their true depth, up to a scale per call that the capture poses undo)."""

import json
import shutil

import numpy as np
import pytest

from prose.config import build_config
from prose.eval.metrics import pair_error
from prose.eval.synth import SynthConfig, render_pair
from prose.io.capture import load_capture
from prose.models import geometry_backends
from prose.models import geometry_math as gm
from prose.models.da3 import DA3
from prose.runner import register_pair
from tests.test_geometry_da3 import da3_double

pytestmark = pytest.mark.slow

PAIR = SynthConfig(width=160, height=120, n_frames=8, overlap=0.8, depth_noise=0.0, depth_dropout=0.0)


def _without_depth(root, out):
    """A copy of the bundle at ``root`` whose frames name no depth file (RGB + intrinsics + poses)."""
    shutil.copytree(root, out, ignore=shutil.ignore_patterns("depth*"))
    doc = json.loads((out / "transforms.json").read_text())
    for frame in doc["frames"]:
        frame.pop("depth_file_path", None)
    (out / "transforms.json").write_text(json.dumps(doc))
    return out


@pytest.fixture(scope="module")
def rgb_pair(tmp_path_factory):
    out = tmp_path_factory.mktemp("rgb-poses")
    gt = render_pair(out / "rgbd", 0, PAIR)
    return {role: _without_depth(out / "rgbd" / role, out / role) for role in ("reference", "source")}, out, gt


def _double_of(rgbd_root, conf):
    """One double for both captures: their frames stacked, each recognised by its pixels."""
    caps = [load_capture(rgbd_root / role, conf.capture, name=role) for role in ("reference", "source")]
    grid = gm.plan_input_grid(caps[0].image_size, conf.geometry.model.input_size or DA3.input_size, DA3.patch, "crop")
    stack = {
        name: np.concatenate([getattr(c, name) for c in caps])
        for name in ("depths", "intrinsics", "cam_to_world", "images")
    }
    return da3_double(
        stack["depths"], stack["intrinsics"], stack["cam_to_world"], stack["images"], grid, scales=[0.6, 1.7]
    )


def test_rgb_with_device_poses_registers_between_the_device_frames(rgb_pair, monkeypatch):
    uploads, out, gt = rgb_pair
    weights = out / "da3-weights"  # a local checkpoint folder, as a deployment names one
    weights.mkdir()
    (weights / "config.json").write_text(json.dumps({"model_name": "da3-small"}))
    conf = build_config({"geometry": {"backend": "da3", "model": {"weights": str(weights), "device": "cpu"}}})
    net = _double_of(out / "rgbd", conf)
    monkeypatch.setattr(geometry_backends, "load_network", lambda gconf: net)

    pair = register_pair(conf, uploads["reference"], uploads["source"])
    doc = pair.document
    assert net.calls, "the model backend ran"
    err = pair_error(np.asarray(doc["transform"]["matrix"]), np.asarray(gt["T_ref_src"]), doc["valid"])
    assert doc["valid"] and err.rre_deg < 5.0 and err.rte_m < 0.2, err
    for role in ("reference", "source"):
        assert doc["inputs"][role]["frame"] == "capture" and doc["inputs"][role]["metric"] is True
        cams = doc["scene_graphs"][role]["cameras"]
        device = load_capture(uploads[role], conf.capture, name=role).cam_to_world
        assert [c["index"] for c in cams] == list(range(len(device)))
        np.testing.assert_allclose([c["cam_to_world"] for c in cams], device, atol=1e-6)
    assert doc["transform"]["scale"] == pytest.approx(1.0, abs=1e-9) and not doc["transform"]["scale_estimated"]
