"""VLM matcher backends by name (prose.stages.correspondence.vlm_backends): 'vlm' built in, the
others through the entry points of group prose.vlm_backends, as pyproject.toml declares them."""

import subprocess
import sys
import tomllib
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest

from prose import chain
from prose.config import ConfigError, MatcherConfig, VLMConfig, build_config
from prose.eval import vlm_sim
from prose.models.vlm import OpenAICompatibleVLM
from prose.stages.correspondence import vlm_backends

ROOT = Path(__file__).resolve().parents[1]


def declared() -> list[EntryPoint]:
    """The entry points of the group exactly as this checkout's pyproject.toml declares them."""
    doc = tomllib.loads((ROOT / "pyproject.toml").read_text())
    group = doc["project"]["entry-points"][vlm_backends.GROUP]
    return [EntryPoint(name, value, vlm_backends.GROUP) for name, value in group.items()]


def fancy_backend(conf, vlm_conf, reference, source):
    return ("fancy", conf.backend, reference, source)


def test_pyproject_declares_the_simulated_backend_of_the_eval_package():
    assert [ep.name for ep in declared()] == ["simulated"]
    assert vlm_backends.backend("simulated", declared()) is vlm_sim.matcher_backend


def test_the_server_client_is_built_in():
    client = vlm_backends.backend("vlm", entries=[])(MatcherConfig(backend="vlm"), VLMConfig(model="m"), None, None)
    assert isinstance(client, OpenAICompatibleVLM) and client.name == "m"


def test_a_backend_from_another_package_is_found_by_its_entry_point():
    entries = declared() + [EntryPoint("fancy", f"{__name__}:fancy_backend", vlm_backends.GROUP)]
    make = vlm_backends.backend("fancy", entries)
    assert make(MatcherConfig(backend="simulated"), VLMConfig(), "ref", "src") == ("fancy", "simulated", "ref", "src")


def test_a_backend_nobody_installed_is_refused_naming_the_group():
    with pytest.raises(
        ConfigError,
        match=r"^matcher.backend = 'nope': no installed package declares this VLM backend "
        r"in the Python entry-point group 'prose.vlm_backends' \(installed: simulated\)",
    ):
        vlm_backends.backend("nope", declared())
    with pytest.raises(ConfigError, match=r"\(installed: none\)"):
        vlm_backends.check(MatcherConfig(backend="simulated"), entries=[])
    vlm_backends.check(MatcherConfig(backend="appearance"), entries=[])  # no VLM backend needed
    vlm_backends.check(MatcherConfig(backend="vlm"), entries=[])


def test_a_missing_backend_is_refused_before_any_stage(monkeypatch, tmp_path):
    monkeypatch.setattr(vlm_backends, "installed", lambda: [])
    monkeypatch.setattr(chain, "probe_capture", lambda path, conf: pytest.fail("no capture may be probed"))
    conf = build_config({"matcher": {"backend": "simulated"}})
    with pytest.raises(ConfigError, match="'simulated': no installed package"):
        chain.check(conf, {"reference": tmp_path, "source": tmp_path})


def test_the_correspondence_stage_imports_no_evaluation_code():
    code = (
        "import sys, prose.stages.correspondence, prose.stages.correspondence.vlm_backends; "
        "print(sorted(m for m in sys.modules if m.startswith('prose.eval')))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
