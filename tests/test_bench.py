"""``prose bench``: plumbing on one tiny rendered pair (tables, JSON, plots, per-stage timings),
the report on hand-made records, the ADT hook, and the TEASER++ adapter with a test double."""

import importlib.machinery
import json
import sys
import types

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from prose import cli
from prose.config import CaptureConfig, ConfigError
from prose.eval import baselines, bench, bench_report
from prose.eval.baselines import available, run_baseline
from prose.eval.metrics import pair_error
from prose.eval.synth import SynthConfig, render_pair
from prose.io.capture import load_capture
from prose.stages.registration.ransac import mutual_nearest
from prose.transforms import rotation_angle_deg
from tests.registration_scenes import make_pair

TINY = '{"n_frames": 4, "width": 128, "height": 96}'


@pytest.mark.slow
def test_bench_on_one_tiny_pair_writes_tables_json_and_plots(tmp_path, capfd):
    out = tmp_path / "b"
    argv = "bench --pairs 1 --seed 5 --methods prose-appearance,fpfh_ransac,teaser_fpfh".split()
    assert cli.main([*argv, "--out", str(out), "--synth-options", TINY]) == 0
    doc = json.loads((out / "bench.json").read_text())
    assert doc["suite"] == "default" and doc["levels"] == ["default"]
    assert doc["methods"]["prose-appearance"]["available"] and doc["methods"]["fpfh_ransac"]["available"]
    [pair] = doc["pairs"]
    assert pair["id"] == "default/5" and pair["synth"] == json.loads(TINY)
    assert set(pair["prepare"]["timings_s"]) == {
        "render",
        "reference_load",
        "reference_geometry",
        "source_load",
        "source_geometry",
    }
    prose = pair["methods"]["prose-appearance"]
    assert list(prose["timings_s"]) == [
        "decode",
        "geometry",
        "segmentation",
        "fusion",
        "correspondence",
        "registration",
    ]
    assert (
        all(v >= 0 for v in prose["timings_s"].values()) and prose["total_s"] >= sum(prose["timings_s"].values()) - 0.05
    )
    assert prose["peak_rss_mb"] > 50
    c = prose["correspondence"]
    assert c["n_correct"] <= min(c["n_predicted"], c["n_gt"])
    base = pair["methods"]["fpfh_ransac"]
    assert set(base["timings_s"]) == {"features", "ransac"} and base["peak_rss_mb"] > 50
    for m in ("prose-appearance", "fpfh_ransac"):  # summaries agree with the per-pair rows
        s = doc["summary"]["default"][m]
        assert s["pairs"] == 1 and s["RR"] == float(pair["methods"][m]["registered"])
    assert doc["summary"]["default"]["prose-appearance"]["correspondence"]["pairs"] == 1
    md = (out / "bench.md").read_text()
    assert "| default | prose-appearance | 1 |" in md and "| default | fpfh_ransac | 1 |" in md
    if available("teaser_fpfh"):  # the usual case: no TEASER++ module on this machine
        assert "teaser_fpfh" not in pair["methods"]
        assert "| all | teaser_fpfh | — | not available |" in md
        assert doc["methods"]["teaser_fpfh"]["reason"] == "Python module teaserpp_python not installed"
    for name in ("rr_vs_overlap.png", "rr_vs_moved.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = capfd.readouterr()  # fd level: the pairs run in child processes
    assert md in printed.out
    assert "[1/11] decode (reference) done in " in printed.err  # the stage progress of the PROSE run
    assert "default/5 prose-appearance: registration done (" in printed.err
    assert not (out / "pairs" / "default-5").exists()  # rendered pairs are removed without --keep


def _row(registered: bool, valid: bool = True, **extra) -> dict:
    row = {
        "valid": valid,
        "registered": registered,
        "rre_deg": 1.0 if registered else 40.0,
        "rte_m": 0.05 if registered else 2.0,
        "reason": None if valid else "ambiguous",
        "timings_s": {"registration": 2.0},
        "total_s": 3.0,
        "peak_rss_mb": 100.0,
    }
    row.update(extra)
    return row


def _record(level: str, seed: int, prose: dict, base: dict, axis=None, synth=None) -> dict:
    return {
        "id": f"{level}/{seed}",
        "level": level,
        "axis": axis,
        "seed": seed,
        "kind": "synthetic",
        "synth": synth or {},
        "methods": {"prose-appearance": prose, "fpfh_ransac": base},
    }


def test_report_counts_failures_and_lists_pairs_to_explain(tmp_path):
    corr = {
        "correspondence": {"n_predicted": 4, "n_gt": 2, "n_correct": 1},
        "correspondence_selected": {"n_predicted": 1, "n_gt": 2, "n_correct": 1},
    }
    records = [
        _record("default", 1, _row(True, **corr), _row(False)),
        _record("default", 2, _row(False, valid=False, **corr), _row(True)),
        _record(
            "overlap-30", 1, {**bench._failed(RuntimeError("boom")), **corr}, _row(False), "overlap", {"overlap": 0.3}
        ),
    ]
    status = {
        "prose-appearance": None,
        "fpfh_ransac": None,
        "teaser_fpfh": "Python module teaserpp_python not installed",
    }
    report = bench.build_report(records, status, "graded")
    s = report["summary"]["default"]["prose-appearance"]
    assert (s["pairs"], s["RR"], s["VR"]) == (2, 0.5, 0.5)
    assert s["correspondence"]["NP"] == pytest.approx(0.25) and s["correspondence_selected"]["NP"] == 1.0
    all_prose = report["summary_all"]["prose-appearance"]
    assert all_prose["RR"] == pytest.approx(1 / 3)  # the errored pair is a failure
    assert report["summary_all"]["fpfh_ransac"]["RR"] == pytest.approx(1 / 3)
    assert [e["pair"] for e in report["explain"]] == ["default/2"]
    md = bench_report.format_report(bench._finite(report))  # also renders from the JSON (NaN -> None)
    assert "- default/2 (prose-appearance): invalid (ambiguous); registered by fpfh_ransac" in md
    assert "| overlap-30 | prose-appearance | 1 | 0 % | 0 % | — / — | — / — | — | — |" in md
    assert "| all | prose-appearance | 3 | 33 % |" in md
    assert "| all | teaser_fpfh | — | not available |" in md
    json.dumps(bench._finite(report), allow_nan=False)  # strict JSON
    plots = bench_report.write_plots(report, tmp_path)
    assert [p.name for p in plots] == ["rr_vs_overlap.png", "rr_vs_moved.png"]
    assert bench_report._axis_values(report, "overlap", "overlap") == [(0.3, "overlap-30"), (0.5, "default")]
    assert bench_report._axis_values(report, "moved", "n_moved") == [(2.0, "default")]


def test_suites_render_the_same_seeds_at_every_level(tmp_path):
    pairs = bench.synthetic_pairs(bench.SUITES["graded"], 7, 2, tmp_path, {"n_frames": 10})
    assert len(pairs) == 2 * len(bench.SUITES["graded"])
    assert [p["seed"] for p in pairs[: len(bench.SUITES["graded"])]] == [7] * len(bench.SUITES["graded"])
    first = {p["level"]: p for p in pairs if p["seed"] == 7}
    assert first["overlap-30"]["synth"] == {"overlap": 0.3, "n_frames": 10}
    assert first["default"]["synth"] == {"n_frames": 10}
    assert {p["level"] for p in bench.synthetic_pairs(bench.SUITES["scale"], 0, 1, tmp_path, {})} == {
        "scale-0.5",
        "scale-2",
    }


def test_unrunnable_methods_say_why(monkeypatch):
    monkeypatch.setitem(bench.METHODS, "prose-nope", bench.Method("prose", {"matcher": {"backend": "nope"}}))
    assert "matcher.backend" in bench.unavailable("prose-nope")
    assert bench.unavailable("prose-appearance") is None
    assert bench.unavailable("fpfh_ransac") is None
    with pytest.raises(ConfigError, match="unknown method.*prose-vlm"):
        main_args = ["bench", "--methods", "prose-vlm"]
        bench.run_bench(cli.build_parser().parse_args(main_args))
    assert cli.main(["bench", "--suite", "adt"]) == 2  # needs --adt


def test_adt_pairs_read_pair_json(tmp_path):
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    data, out = tmp_path / "adt", tmp_path / "out"
    (data / "seq1").mkdir(parents=True)
    # The layout `prose import-adt` writes: windows plus a pairs list.
    (data / "seq1" / "pair.json").write_text(
        json.dumps(
            {
                "version": 1,
                "windows": [],
                "pairs": [
                    {"reference": "window_00", "source": "window_01", "T_ref_src": T.tolist(), "shared_instances": [1]},
                    {"reference": "window_00", "source": "window_02", "T_ref_src": np.eye(4).tolist()},
                ],
            }
        )
    )
    p, q = bench.adt_pairs(data, out)
    assert p["id"] == "adt/seq1/window_00-window_01" and p["kind"] == "adt" and p["level"] == "adt"
    assert p["reference"] == str(data / "seq1" / "window_00") and p["T_ref_src"] == T.tolist()
    assert p["dir"] == str(out / "pairs" / "adt-000") and q["dir"] == str(out / "pairs" / "adt-001")
    (data / "seq2").mkdir()
    (data / "seq2" / "pair.json").write_text(
        json.dumps({"reference": "a", "source": "b", "T_ref_src": [[1, 0], [0, 1]]})
    )
    with pytest.raises(ConfigError, match=r"seq2/pair.json: T_ref_src must be 4x4, got shape \(2, 2\)"):
        bench.adt_pairs(data, out)
    (data / "seq2" / "pair.json").write_text(json.dumps({"pairs": [{"reference": "a"}]}))
    with pytest.raises(
        ConfigError, match="seq2/pair.json: not a pair description .*expected pairs of reference, source and T_ref_src"
    ):
        bench.adt_pairs(data, out)
    (data / "empty").mkdir()
    with pytest.raises(ConfigError, match="no pair.json found"):
        bench.adt_pairs(data / "empty", out)
    with pytest.raises(ConfigError, match="ADT dataset folder not found"):
        bench.adt_pairs(data / "missing", out)


def test_adt_source_is_put_in_a_frame_of_its_own(tmp_path):
    gt = render_pair(tmp_path / "seq", 3, SynthConfig(n_frames=2, width=32, height=24))
    (tmp_path / "seq" / "pair.json").write_text(
        json.dumps({"pairs": [{"reference": "reference", "source": "source", "T_ref_src": gt["T_ref_src"]}]})
    )
    [pair] = bench.adt_pairs(tmp_path / "seq", tmp_path / "out")
    prepared = bench.prepare_pair(pair, None, None)
    G = bench.random_frame(pair["seed"])
    assert rotation_angle_deg(G[:3, :3]) >= 20.0 and 1.0 <= np.linalg.norm(G[:3, 3]) <= 5.0
    np.testing.assert_allclose(np.asarray(prepared["T_ref_src"]) @ G, gt["T_ref_src"], atol=1e-9)
    old = load_capture(tmp_path / "seq" / "source", CaptureConfig())
    new = load_capture(prepared["source"], CaptureConfig())
    np.testing.assert_allclose(new.cam_to_world, G @ old.cam_to_world, atol=1e-6)
    np.testing.assert_allclose(new.gravity, G[:3, :3] @ old.gravity, atol=1e-9)
    np.testing.assert_array_equal(new.depths, old.depths)  # the same files, hard-linked
    assert (tmp_path / "out" / "pairs" / "adt-000" / "clouds.npz").is_file()
    assert prepared["reference"] == str(tmp_path / "seq" / "reference")


class _FakeTeaser(types.ModuleType):
    """Stands in for teaserpp_python: records what the adapter passes and answers with a given
    solution (rotation, translation as TEASER++ gives it, validity)."""

    def __init__(self, R, t, valid=True):
        super().__init__("teaserpp_python")
        self.__spec__ = importlib.machinery.ModuleSpec("teaserpp_python", None)
        self.calls = []
        fake = self

        class Solver:
            ROTATION_ESTIMATION_ALGORITHM = types.SimpleNamespace(GNC_TLS="gnc-tls")

            class Params:
                pass

            def __init__(self, params):
                fake.params = params

            def solve(self, src, dst):
                fake.calls.append((src, dst))

            def getSolution(self):
                return types.SimpleNamespace(rotation=R, translation=t, scale=1.0, valid=valid)

        self.RobustRegistrationSolver = Solver


def _mutual_nn_matches(pair, voxel=0.08):
    """What the adapter must give TEASER++: the mutual-nearest FPFH matches of the two downsampled
    clouds, as (3, K) source points and (3, K) reference points, computed here on their own."""
    ref, ref_feat = baselines._prepare(pair.reference_cloud, voxel)
    src, src_feat = baselines._prepare(pair.source_cloud, voxel)
    i, j = mutual_nearest(np.asarray(src_feat.data).T, np.asarray(ref_feat.data).T).T
    return np.asarray(src.points)[i].T, np.asarray(ref.points)[j].T


def test_teaser_adapter_solves_on_the_mutual_nn_matches_and_the_bench_measures_its_answer(monkeypatch):
    pair = make_pair(0)
    # A known wrong answer: 30 degrees about z and 0.5 m off the truth, the translation as a column.
    R = Rotation.from_euler("z", 30, degrees=True).as_matrix() @ pair.T_gt[:3, :3]
    t = (pair.T_gt[:3, 3] + [0.5, 0.0, 0.0]).reshape(3, 1)
    fake = _FakeTeaser(R, t)
    monkeypatch.setitem(sys.modules, "teaserpp_python", fake)
    assert available("teaser_fpfh") is None
    result = run_baseline("teaser_fpfh", pair.reference_cloud, pair.source_cloud)
    [(src, dst)] = fake.calls
    want_src, want_dst = _mutual_nn_matches(pair)
    assert src.shape[0] == 3 and src.shape[1] >= 3 and src.flags.c_contiguous and dst.flags.c_contiguous
    np.testing.assert_array_equal(src, want_src)  # source first, then reference: TEASER++ maps src onto dst
    np.testing.assert_array_equal(dst, want_dst)
    assert fake.params.noise_bound == pytest.approx(0.08) and fake.params.estimate_scaling is False
    assert fake.params.rotation_estimation_algorithm == "gnc-tls"
    err = pair_error(result.transform, pair.T_gt, result.valid)
    assert err.rre_deg == pytest.approx(30.0, abs=1e-6) and err.rte_m == pytest.approx(0.5, abs=1e-9)
    assert result.valid and not err.registered and result.fitness == src.shape[1]
    assert set(result.timings_s) == {"features", "matching", "teaser"}


@pytest.mark.parametrize("R, valid", [(np.eye(3), False), (np.diag([1.0, 1.0, -1.0]), True)])
def test_teaser_adapter_refuses_an_invalid_or_improper_solution(monkeypatch, R, valid):
    pair = make_pair(0)
    monkeypatch.setitem(sys.modules, "teaserpp_python", _FakeTeaser(R, np.array([1.0, 0.0, 0.0]), valid))
    result = run_baseline("teaser_fpfh", pair.reference_cloud, pair.source_cloud)
    assert not result.valid  # the solver's own flag, or a reflection (det -1)
    np.testing.assert_allclose(result.transform[:3, 3], [1.0, 0.0, 0.0])


def test_teaser_real_module_registers_a_clean_room():
    pytest.importorskip("teaserpp_python")
    pair = make_pair(0)
    result = run_baseline("teaser_fpfh", pair.reference_cloud, pair.source_cloud)
    err = pair_error(result.transform, pair.T_gt, result.valid)
    assert err.rre_deg < 5.0 and err.rte_m < 0.2, err


def test_bench_quiet_runs_the_pairs_without_stage_progress(tmp_path, monkeypatch):
    seen = {}

    def run_pairs(pairs, methods, config_path, preset, keep, on_pair=None, progress=False):
        seen["progress"] = progress
        return []

    monkeypatch.setattr(bench, "run_pairs", run_pairs)
    monkeypatch.setattr(bench, "synthetic_pairs", lambda *a, **k: [])
    for flag, expected in (([], True), (["--quiet"], False)):
        argv = ["bench", "--pairs", "1", "--methods", "prose-appearance", "--out", str(tmp_path / "b"), *flag]
        cli.main(argv)
        assert seen.pop("progress") is expected, flag
