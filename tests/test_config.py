"""Configuration: method.md numbers in the defaults, strict validation, presets and files."""

import json

import pytest

from prose.config import PRESETS, ConfigError, PipelineConfig, RegistrationConfig, build_config, load_config


def test_defaults_are_the_methods_numbers():
    c = PipelineConfig()
    assert c.fusion.vote_voxel_m == 0.05 and c.fusion.absorb_ratio == 0.5
    assert c.fusion.containment == 0.6 and c.fusion.chamfer_m == 0.03
    assert c.fusion.knn == 5 and c.fusion.edge_radius_m == 1.0
    assert c.registration.ransac_iterations == 10_000 and c.registration.inlier_threshold_m == 0.03
    assert c.registration.seed == 42
    assert c.capture.sample_interval_s == 0.5 and c.capture.default_depth_unit_scale == 0.001


def test_overrides_merge_and_unknown_keys_fail():
    c = build_config({"fusion": {"knn": 3}})
    assert c.fusion.knn == 3 and c.fusion.edge_radius_m == 1.0
    with pytest.raises(ConfigError, match=r"fusion\.kn: Extra inputs are not permitted"):
        build_config({"fusion": {"kn": 3}})
    with pytest.raises(ConfigError, match=r"registration\.inlier_threshold_m: Input should be greater than 0"):
        build_config({"registration": {"inlier_threshold_m": -1}})
    with pytest.raises(ConfigError, match="unknown preset 'nope'"):
        build_config(preset="nope")
    assert build_config(preset="provided-masks").segmentation.backend == "provided"


def test_config_files(tmp_path):
    good = tmp_path / "c.json"
    good.write_text(json.dumps({"matcher": {"min_score": 0.4}}))
    assert load_config(good).matcher.min_score == 0.4
    bad = tmp_path / "bad.json"
    bad.write_text("{nope")
    with pytest.raises(ConfigError, match="bad.json: not valid JSON"):
        load_config(bad)
    with pytest.raises(ConfigError, match="missing.json: configuration file not found"):
        load_config(tmp_path / "missing.json")
    arr = tmp_path / "arr.json"
    arr.write_text("[1]")
    with pytest.raises(ConfigError, match="arr.json: top level must be a JSON object"):
        load_config(arr)


def test_fingerprint_tracks_content():
    assert PipelineConfig().fingerprint() == PipelineConfig().fingerprint()
    assert build_config({"fusion": {"knn": 4}}).fingerprint() != PipelineConfig().fingerprint()


def test_foundation_preset_is_refused_at_start_on_a_machine_without_gpu_or_weights(tmp_path, monkeypatch):
    """The preset chains the model backends; here (no GPU, no weights) the start-up checks refuse
    it before any stage runs, naming the setting to change: SAM 3 for an RGB-D bundle (geometry
    needs no model), the geometry model for an RGB-only capture."""
    import types

    from prose import chain

    conf = build_config(preset="foundation")
    assert (conf.geometry.backend, conf.listing.backend, conf.segmentation.backend, conf.matcher.backend) == (
        "da3",
        "vlm",
        "sam3",
        "vlm",
    )
    paths = {"reference": tmp_path / "ref", "source": tmp_path / "src"}
    monkeypatch.setattr(
        chain, "probe_capture", lambda path, c: types.SimpleNamespace(kind="bundle", has_depth=True, has_masks=False)
    )
    with pytest.raises(ConfigError, match=r"segmentation\.sam3\.(model|device)"):
        chain.check(conf, paths)
    monkeypatch.setattr(
        chain, "probe_capture", lambda path, c: types.SimpleNamespace(kind="video", has_depth=False, has_masks=False)
    )
    with pytest.raises(ConfigError, match=r"geometry\.model\.(weights|device)"):
        chain.check(conf, paths)


def test_method_registration_preset_is_method_md_section_6():
    """Every registration setting in which the defaults depart from method.md §6 is set back."""
    reg = build_config(preset="method-registration").registration
    assert reg.ransac_iterations == 10_000 and reg.ransac_confidence == 1.0  # fixed count, no adaptive stop
    assert reg.inlier_threshold_m == 0.03 and reg.seed == 42
    assert reg.early_exit_score is None  # every pair makes its hypotheses
    assert reg.vote_on == "cloud"  # inlier ratio of the whole source cloud
    assert reg.gravity_hypotheses is False and reg.icp is False and reg.refine is False
    assert reg.min_margin is None  # no ambiguity refusal
    assert reg.fallback_below_score == 0.0  # the fallback only when no hypothesis is usable
    assert reg.min_score == 0.08
    default = RegistrationConfig()
    changed = {k for k, v in reg.model_dump().items() if v != getattr(default, k)}
    assert changed == {
        "ransac_confidence",
        "early_exit_score",
        "vote_on",
        "gravity_hypotheses",
        "icp",
        "refine",
        "min_margin",
        "fallback_below_score",
        "min_score",
    }
    # Nothing outside registration changes.
    assert build_config(preset="method-registration").model_dump(
        exclude={"registration"}
    ) == PipelineConfig().model_dump(exclude={"registration"})


def test_paper_preset_is_the_foundation_chain_with_method_registration():
    paper, foundation = build_config(preset="paper"), build_config(preset="foundation")
    assert paper.registration == build_config(preset="method-registration").registration
    assert paper.model_dump(exclude={"registration", "geometry"}) == foundation.model_dump(
        exclude={"registration", "geometry"}
    )
    assert foundation.geometry.backend == "da3"  # the project's choice (prose/config/pipeline.py says why)
    assert (paper.geometry.backend, paper.listing.backend, paper.segmentation.backend, paper.matcher.backend) == (
        "vggt",
        "vlm",
        "sam3",
        "vlm",
    )
    assert PRESETS["paper"] == {
        **PRESETS["foundation"],
        "geometry": {"backend": "vggt"},
        **PRESETS["method-registration"],
    }


def test_min_margin_accepts_none_but_not_below_one():
    assert RegistrationConfig(min_margin=None).min_margin is None
    with pytest.raises(ConfigError, match=r"registration\.min_margin: Input should be greater than or equal to 1"):
        build_config({"registration": {"min_margin": 0.9}})
    with pytest.raises(ConfigError, match=r"registration\.descriptor: Extra inputs are not permitted"):
        build_config({"registration": {"descriptor": "fpfh"}})  # FPFH is the only descriptor: no option
