"""Descriptor back-ends (prose.stages.registration.descriptors): FPFH through the protocol, learned slots refuse at start."""

import numpy as np
import pytest

from prose.stages.registration import descriptors
from prose.config import ConfigError, RegistrationConfig, build_config
from prose.stages.registration.descriptors import DescriptorUnavailable
from tests.helpers import box_surface


def test_fpfh_is_the_default_and_follows_the_protocol():
    backend = descriptors.build(RegistrationConfig())
    assert backend.name == "fpfh"
    pts = box_surface((0, 0, 0), (0.6, 0.4, 0.3), 0.01, np.random.default_rng(0)).astype(np.float64)
    keypoints, feats = backend.describe(pts, 0.025, 200, 1)
    assert keypoints.shape == (200, 3) and feats.shape == (200, 33)
    # Same seed, same subset and values; another seed, another subset.
    again = backend.describe(pts, 0.025, 200, 1)
    assert np.array_equal(keypoints, again[0]) and np.array_equal(feats, again[1])
    assert not np.array_equal(keypoints, backend.describe(pts, 0.025, 200, 2)[0])


def test_learned_descriptor_without_weights_is_refused_with_what_to_do():
    for name in ("fcgf", "geotransformer"):
        conf = RegistrationConfig(descriptor=name)
        with pytest.raises(DescriptorUnavailable, match=f"descriptor '{name}' needs registration.descriptor_weights"):
            descriptors.check(conf)
    assert issubclass(DescriptorUnavailable, ConfigError)  # the CLI reports it as bad configuration (exit 2)


def test_learned_descriptor_weights_must_exist(tmp_path):
    missing = tmp_path / "fcgf.pth"
    with pytest.raises(DescriptorUnavailable, match=f"{missing} is not a file"):
        descriptors.check(RegistrationConfig(descriptor="fcgf", descriptor_weights=str(missing)))


def test_learned_descriptor_names_its_missing_runtime(tmp_path, monkeypatch):
    weights = tmp_path / "fcgf.pth"
    weights.write_bytes(b"\0")
    real = descriptors.importlib.util.find_spec
    monkeypatch.setattr(descriptors.importlib.util, "find_spec", lambda m: None if m == "MinkowskiEngine" else real(m))
    with pytest.raises(DescriptorUnavailable, match="needs the Python module.*MinkowskiEngine"):
        descriptors.check(RegistrationConfig(descriptor="fcgf", descriptor_weights=str(weights)))
    monkeypatch.setattr(descriptors.importlib.util, "find_spec", lambda m: object())  # everything "installed"
    with pytest.raises(DescriptorUnavailable, match="does not wire the fcgf network"):
        descriptors.check(RegistrationConfig(descriptor="fcgf", descriptor_weights=str(weights)))


def test_unavailable_descriptor_fails_before_any_stage(tmp_path, capsys):
    from prose import cli

    conf = tmp_path / "conf.json"
    conf.write_text('{"registration": {"descriptor": "geotransformer"}}')
    assert build_config({"registration": {"descriptor": "geotransformer"}}).registration.descriptor == "geotransformer"
    # The inputs do not even exist: the descriptor check comes first and names the fix.
    assert cli.main(["register", str(tmp_path / "nope-ref"), str(tmp_path / "nope-src"), "--config", str(conf)]) == 2
    assert "descriptor 'geotransformer' needs registration.descriptor_weights" in capsys.readouterr().err
