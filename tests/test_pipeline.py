"""End to end on a rendered synthetic pair: CLI, result document, artifacts, input refusal."""

import json
import zipfile

import numpy as np
import pytest

from prose import chain, cli, runner
from prose.config import build_config
from prose.eval.metrics import pair_error
from prose.io.capture import Capture
from prose.io.result import Result
from prose.stages.correspondence.correspondences import Correspondences
from prose.stages.fusion import Fusion
from prose.stages.geometry import Geometry
from prose.stages.segmentation import Segmentation
from tests.report_pair import stage_dirs

pytestmark = pytest.mark.slow


def test_end_to_end_recovers_the_transform(pair, registered):
    gt = json.loads((pair / "gt.json").read_text())
    T_gt = np.asarray(gt["T_ref_src"])
    assert np.degrees(np.arccos((np.trace(T_gt[:3, :3]) - 1) / 2)) > 20  # the source is in its own frame
    err = pair_error(np.asarray(registered["transform"]["matrix"]), T_gt, registered["valid"])
    assert registered["valid"] and registered["reason"] is None
    assert err.rre_deg < 5.0 and err.rte_m < 0.2, err
    assert registered["registration"]["method"] == "pairs"


def test_result_document_schema(registered):
    doc = registered
    assert doc["schema"] == "prose.result/1"
    T = np.asarray(doc["transform"]["matrix"])
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
    from scipy.spatial.transform import Rotation

    R = Rotation.from_quat(doc["transform"]["rotation_quat_xyzw"]).as_matrix()
    np.testing.assert_allclose(R, T[:3, :3], atol=1e-6)
    np.testing.assert_allclose(doc["transform"]["translation"], T[:3, 3])
    assert doc["transform"]["scale"] == 1.0
    assert set(doc["backends"]) == {"geometry", "segmentation", "matcher", "descriptor"}
    for role in ("reference", "source"):
        g = doc["scene_graphs"][role]
        ids = [n["id"] for n in g["nodes"]]
        assert ids == list(range(len(ids))) and len(ids) >= 5
        assert {"id", "label", "centroid", "obb", "n_points", "frames"} <= set(g["nodes"][0])
        assert all(e["source"] < e["target"] and e["relation"] in ("above", "below", "near") for e in g["edges"])
        assert abs(np.linalg.norm(g["up"]) - 1) < 5e-5  # serialised to 5 decimals
        for stage in ("decode", "geometry", "segmentation", "fusion"):
            assert doc["timings_s"][role][stage] >= 0
    ref_ids = {n["id"] for n in doc["scene_graphs"]["reference"]["nodes"]}
    src_ids = {n["id"] for n in doc["scene_graphs"]["source"]["nodes"]}
    sel = [c for c in doc["correspondences"] if c["selected"]]
    assert len(sel) >= 2
    assert all(c["reference_node"] in ref_ids and c["source_node"] in src_ids for c in doc["correspondences"])
    assert len({c["reference_node"] for c in sel}) == len(sel)  # one-to-one


def test_artifacts_round_trip(pair, registered):
    art, dirs = pair / "artifacts", stage_dirs(pair)
    assert sorted(p.name for p in art.iterdir() if p.is_dir()) == [
        "correspondence",
        "decode",
        "fusion",
        "geometry",
        "registration",
        "segmentation",
    ]
    assert all(d.is_dir() for d in dirs.values())
    capture = Capture.load(dirs[("decode", "reference")])
    geo = Geometry.load(dirs[("geometry", "reference")])
    assert capture.images.shape[:3] == (geo.n_frames, *geo.image_size)
    grid = (geo.n_frames, (geo.image_size[0] + 1) // 2, (geo.image_size[1] + 1) // 2)  # the default stride, 2
    assert geo.pixel_down.shape == geo.pixel_depth.shape == grid and geo.n_points == (geo.pixel_down >= 0).sum()
    seg = Segmentation.load(dirs[("segmentation", "reference")])
    fused = Fusion.load(dirs[("fusion", "reference")])
    assert seg.label_maps.shape == fused.label_maps.shape == grid
    graph = fused.graph
    doc_graph = dict(registered["scene_graphs"]["reference"])
    cameras = doc_graph.pop("cameras")
    assert graph.to_json() == doc_graph
    # Every frame's camera, in the capture's own frame: the bundle's poses (metric RGB-D).
    assert [c["frame"] for c in cameras] == list(capture.frame_names) and registered["inputs"]["reference"][
        "frame"
    ] == "capture"
    np.testing.assert_allclose([c["cam_to_world"] for c in cameras], capture.cam_to_world, atol=1e-6)
    np.testing.assert_allclose([c["intrinsics"] for c in cameras], capture.intrinsics, atol=1e-5)
    # Canonical ids: the fused label maps use exactly the graph's node ids.
    assert set(np.unique(fused.label_maps)) - {-1} == {n.id for n in graph.nodes}
    node = graph.nodes[0]
    assert node.best_frame in node.frames
    assert len(graph.node_points(node.id)) == node.n_points
    corr = Correspondences.load(dirs[("correspondence", "pair")])
    assert {(m.reference_node, m.source_node) for m in corr.matches} == {
        (c["reference_node"], c["source_node"]) for c in registered["correspondences"]
    }
    result = Result.load(art)  # the job folder's files, as the service's finalize writes them
    assert result.document == registered
    assert set(result.registration.supporting_pairs) == {
        (c["reference_node"], c["source_node"]) for c in registered["correspondences"] if c["selected"]
    }
    points, colors = result.clouds["reference"]
    assert points.shape == (len(geo.down_points), 3) and colors.dtype == np.uint8


def test_artifacts_folder_is_reused_by_a_rerun(pair, registered, monkeypatch):
    """A second run on the same inputs and configuration loads every stage instead of computing
    it (the geometry, segmentation, fusion, matching and registration functions are not called)."""
    for module, name in (
        (chain.geometry, "run"),
        (chain.segmentation, "run"),
        (chain.fusion, "run"),
        (chain.correspondence, "run"),
        (chain.registration, "register"),
    ):
        monkeypatch.setattr(module, name, lambda *a, **k: pytest.fail("a finished stage ran again"))
    again = runner.register_pair(build_config(), pair / "reference", pair / "source", artifacts=pair / "artifacts")
    assert again.document["transform"] == registered["transform"]
    assert again.document["correspondences"] == registered["correspondences"]


def test_rgb_only_upload_fails_before_any_stage(pair, tmp_path, capsys):
    images = tmp_path / "frames.zip"
    with zipfile.ZipFile(images, "w") as z:
        for i in range(3):
            z.write(pair / "reference" / "images" / f"{i:06d}.jpg", f"{i:06d}.jpg")
    out = tmp_path / "r.json"
    assert cli.main(["register", str(pair / "reference"), str(images), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "RGB-only" in err and "'rgbd' needs them" in err
    assert not out.exists()


def test_bad_config_and_missing_input_exit_2(pair, tmp_path, capsys):
    conf = tmp_path / "c.json"
    conf.write_text(json.dumps({"registration": {"ransac_iterations": 0}}))
    assert cli.main(["register", str(pair / "reference"), str(pair / "source"), "--config", str(conf)]) == 2
    assert "registration.ransac_iterations" in capsys.readouterr().err
    assert cli.main(["register", str(tmp_path / "nope"), str(pair / "source")]) == 2
    assert "nope" in capsys.readouterr().err


def test_provided_masks_register_and_are_required(pair, tmp_path, capsys):
    out = tmp_path / "provided.json"
    assert (
        cli.main(
            ["register", str(pair / "reference"), str(pair / "source"), "-o", str(out), "--preset", "provided-masks"]
        )
        == 0
    )
    doc = json.loads(out.read_text())
    gt = json.loads((pair / "gt.json").read_text())
    err = pair_error(np.asarray(doc["transform"]["matrix"]), np.asarray(gt["T_ref_src"]), doc["valid"])
    assert doc["backends"]["segmentation"] == "provided"
    assert err.registered, err
    labels = {n["label"] for n in doc["scene_graphs"]["reference"]["nodes"]}
    assert labels <= {o["category"] for o in gt["objects"]}  # nodes carry the shipped names
    # A bundle without masks is refused before any stage runs.
    import shutil

    bare = tmp_path / "bare"
    shutil.copytree(pair / "source", bare)
    meta = json.loads((bare / "transforms.json").read_text())
    for frame in meta["frames"]:
        frame.pop("mask_path", None)
    (bare / "transforms.json").write_text(json.dumps(meta))
    assert cli.main(["register", str(pair / "reference"), str(bare), "--preset", "provided-masks"]) == 2
    assert "segmentation.backend='provided' but the capture ships no masks" in capsys.readouterr().err
