"""Configuration: method.md numbers in the defaults, strict validation, presets and files."""

import json

import pytest

from prose.config import (
    CLIENT_PATHS,
    DEPLOYMENT_PATHS,
    PRESETS,
    ConfigError,
    MalformedDocument,
    PipelineConfig,
    RegistrationConfig,
    build_config,
    check_client_options,
    check_request_bounds,
    compose_options,
    field_paths,
    json_object,
    load_config,
)
from prose.config.access import CLIENT_MAX_ITEMS, CLIENT_RANGES, beyond_request_bounds, deployment_paths
from prose.config.base import json_depth
from prose.io.capture import CaptureError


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
    assert reg.early_exit_score is None and reg.fpfh_skip_support is None  # every pair makes its hypotheses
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
        "fpfh_skip_support",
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


# --------------------------------------------------------------------------- the trust boundary


def test_every_field_is_classified_as_client_or_deployment():
    """prose/config/access.py classifies every field exactly once: a new field must be added there."""
    paths = field_paths()
    assert len(paths) == len(set(paths)) > 150
    unclassified = sorted(set(paths) - CLIENT_PATHS - DEPLOYMENT_PATHS)
    assert not unclassified, f"classify these in prose/config/access.py: {unclassified}"
    assert not CLIENT_PATHS & DEPLOYMENT_PATHS
    assert not (CLIENT_PATHS | DEPLOYMENT_PATHS) - set(paths), "prose/config/access.py names fields that do not exist"


def test_endpoints_credentials_models_devices_and_limits_are_deployment_only():
    for path in (
        "vlm.base_url",
        "vlm.api_key_env",
        "vlm.model",
        "vlm.max_concurrency",
        "vlm.timeout_s",
        "vlm.max_retries",
        "capture.max_frames",
        "capture.max_archive_bytes",
        "capture.max_archive_entries",
        "geometry.model.weights",
        "geometry.model.allow_download",
        "geometry.model.device",
        "geometry.model.gpu_memory_gb",
        "geometry.model.window_frames",
        "segmentation.sam3.model",
        "segmentation.sam3.cache_dir",
        "segmentation.sam3.device",
        "segmentation.sam3.window_frames",
    ):
        assert path in DEPLOYMENT_PATHS, path
    assert {"vlm.endpoint", "geometry.backend", "segmentation.backend", "fusion.knn"} <= CLIENT_PATHS


def test_presets_set_only_what_a_request_may_set():
    for name, preset in PRESETS.items():
        assert deployment_paths(preset) == [], name


def test_request_options_setting_a_deployment_field_are_refused_naming_it():
    leak = {"listing": {"backend": "vlm"}, "vlm": {"base_url": "http://127.0.0.1:9/v1", "api_key_env": "PROSE_X"}}
    with pytest.raises(ConfigError, match=r"^options set vlm\.base_url, vlm\.api_key_env: chosen by the deployment"):
        check_client_options(leak)
    with pytest.raises(ConfigError, match=r"^options set capture\.max_archive_bytes: "):
        check_client_options({"capture": {"max_archive_bytes": 1e12, "sample_interval_s": 1.0}})
    with pytest.raises(ConfigError, match=r"geometry\.model\.weights, segmentation\.sam3\.device"):
        check_client_options({"geometry": {"model": {"weights": "/x"}}, "segmentation": {"sam3": {"device": "cpu"}}})
    # Stage parameters, a preset, an endpoint name, and shapes left to validation all pass.
    check_client_options({"preset": "foundation", "fusion": {"knn": 3}, "vlm": {"endpoint": "fast"}, "geometry": 5})


def _value(options: dict, path: str):
    for key in path.split("."):
        options = options.get(key, {}) if isinstance(options, dict) else {}
    return options


def test_request_bounds_are_on_client_fields_and_admit_the_defaults_and_every_preset():
    assert set(CLIENT_RANGES) | set(CLIENT_MAX_ITEMS) <= CLIENT_PATHS
    for name in (None, *PRESETS):
        conf = build_config(preset=name).model_dump(mode="json")
        assert beyond_request_bounds(conf) == [], name
    for path, (low, high) in CLIENT_RANGES.items():  # each bound is within what the model takes
        default = _value(PipelineConfig().model_dump(mode="json"), path)
        assert low <= min(default if isinstance(default, list) else [default]) and high >= 2 * max(
            default if isinstance(default, list) else [default]
        ), path


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"registration": {"ransac_iterations": 10**12}}, "registration.ransac_iterations = 1000000000000 (a request "),
        ({"matcher": {"scale_step": 1e-12}}, "matcher.scale_step = 1e-12 (a request may ask for 0.005 to 1)"),
        ({"matcher": {"scale_range": [1e-9, 5.0]}}, "matcher.scale_range = 1e-09 (a request may ask for 0.01 to 100)"),
        ({"listing": {"frames": 10_000}}, "listing.frames = 10000 (a request may ask for 1 to 64)"),
        ({"segmentation": {"cluster_voxel_m": 1e-4}}, "segmentation.cluster_voxel_m = 0.0001 (a request may ask"),
        ({"geometry": {"down_voxel_m": 0.001}}, "geometry.down_voxel_m = 0.001 (a request may ask for 0.005 to 0.5)"),
        ({"registration": {"icp_distances_m": [0.05] * 100}}, "registration.icp_distances_m lists 100 items"),
    ],
)
def test_request_options_asking_for_more_work_than_a_request_may_are_refused(options, message):
    check_client_options(options)  # no deployment field: the bounds are a check of their own
    with pytest.raises(ConfigError, match=r"^options ask for ") as err:
        check_request_bounds(options)
    assert message in str(err.value)
    # prose register (the caller's own machine) is not bound by the service's request bounds.
    assert build_config(options) is not None


def test_compose_options_stacks_presets_and_the_deployment_under_the_request():
    deployment = {"preset": "foundation", "vlm": {"base_url": "http://vlm/v1"}, "fusion": {"knn": 4}}
    assert compose_options(deployment, {"fusion": {"knn": 3}}) == {
        **PRESETS["foundation"],
        "vlm": {"base_url": "http://vlm/v1"},
        "fusion": {"knn": 3},
    }
    # A request's preset replaces the deployment's: 'cpu' means the defaults, under the deployment's options.
    assert compose_options(deployment, {"preset": "cpu"}) == {
        "vlm": {"base_url": "http://vlm/v1"},
        "fusion": {"knn": 4},
    }
    assert compose_options({}, {"preset": "rgb-vggt", "geometry": {"down_voxel_m": 0.05}}) == {
        "geometry": {"backend": "vggt", "down_voxel_m": 0.05}
    }
    with pytest.raises(ConfigError, match=r"unknown preset \['x'\]; known: cpu, foundation"):
        compose_options({}, {"preset": ["x"]})


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{"fusion": {"knn": ' + "9" * 5000 + "}}", "options: an integer of 5000 digits; at most 18"),
        ('{"a": -' + "1" * 19 + "}", "options: an integer of 19 digits; at most 18"),
        ("[" * 30_000 + "]" * 30_000, "options: nested deeper than 32 levels"),
        ('{"a": ' * 33 + "1" + "}" * 33, "options: nested deeper than 32 levels"),
        ('{"a": 1e400}', "options: the number 1e400 is out of range"),
        ('{"a": -1' + "0" * 400 + ".5}", "options: the number -1000000000000000000... is out of range"),
        ('{"a": NaN}', "options: NaN is not a number JSON allows"),
        ('{"a": -Infinity}', "options: -Infinity is not a number JSON allows"),
        ("{nope", "options: not valid JSON"),
        ("[1]", "options: must be a JSON object"),
    ],
)
def test_json_object_refuses_what_lies_beyond_its_bounds(text, message):
    with pytest.raises(MalformedDocument) as caught:
        json_object(text, "options")
    assert str(caught.value).startswith(message)


def test_json_object_takes_what_lies_within_its_bounds():
    deep = '{"a": ' * 31 + "[1]" + "}" * 31
    assert json_object(deep, "o")["a"]["a"]["a"] is not None
    assert json_object('{"s": "[[[[{{{{\\"", "n": -' + "9" * 18 + ', "f": 1e18}', "o") == {
        "s": '[[[[{{{{"',
        "n": -int("9" * 18),
        "f": 1e18,
    }
    assert json_depth('{"a": "]]]]"}') == 1


def test_no_configuration_field_takes_nan_or_infinity():
    for value in ("inf", "-inf", "nan", float("inf")):
        with pytest.raises(ConfigError, match=r"capture\.sample_interval_s: Input should be a finite number"):
            build_config({"capture": {"sample_interval_s": value}})


def test_service_admission_checks_the_capture_only_and_names_the_models(tmp_path, monkeypatch):
    """models=False (the service's admission) probes the capture and checks that the backends can
    use it, but runs no model check (no torch): the needs go to the workers' advertisements."""
    import types

    from prose import chain
    from prose.models.availability import ModelNeed, model_needs

    conf = build_config(preset="foundation")
    paths = {"reference": tmp_path / "ref", "source": tmp_path / "src"}
    video = types.SimpleNamespace(kind="video", has_depth=False, has_masks=False)
    monkeypatch.setattr(chain, "probe_capture", lambda path, c: video)
    assert chain.check(conf, paths, models=False) == {"reference": video, "source": video}
    assert model_needs(conf, has_depth=False) == [
        ModelNeed("geometry", "da3", "depth-anything/DA3-BASE"),
        ModelNeed("segmentation", "sam3", "facebook/sam3"),
    ]
    assert model_needs(build_config(preset="paper"), has_depth=False)[0] == ModelNeed(
        "geometry", "vggt", "facebook/VGGT-1B"
    )
    assert model_needs(conf, has_depth=True) == [ModelNeed("segmentation", "sam3", "facebook/sam3")]
    assert model_needs(build_config(), has_depth=False) == []
    # An RGB-only capture with the rgbd backend stays a capture error at admission.
    with pytest.raises(CaptureError, match="RGB-only"):
        chain.check(build_config(), paths, models=False)
