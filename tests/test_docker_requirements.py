"""docker/requirements.py: the images' requirement lists, read from pyproject.toml."""

from __future__ import annotations

import importlib.util
import tomllib

import pytest

from tests.service.conftest import ROOT

SPEC = importlib.util.spec_from_file_location("docker_requirements", ROOT / "docker" / "requirements.py")
requirements_module = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(requirements_module)
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


@pytest.mark.parametrize(
    ("line", "name"),
    [
        ("huggingface_hub>=0.23", "huggingface-hub"),
        ("uvloop>=0.19; sys_platform != 'win32'", "uvloop"),
        ("Py.Yaml", "py-yaml"),
    ],
)
def test_requirement_name_is_normalised(line, name):
    assert requirements_module.requirement_name(line) == name


def test_runtime_is_the_project_dependencies():
    assert requirements_module.requirements("runtime", set()) == PROJECT["dependencies"]


def test_an_extra_without_torch_keeps_the_rest_in_order():
    gpu = requirements_module.requirements("gpu", {"torch", "torchvision", "Huggingface-Hub"})
    expected = [r for r in PROJECT["optional-dependencies"]["gpu"] if not r.startswith(("torch", "huggingface_hub"))]
    assert gpu == expected
    assert not any(r.startswith("torch") for r in gpu) and "einops>=0.7" in gpu


def test_not_a_requirement():
    with pytest.raises(ValueError, match="not a requirement"):
        requirements_module.requirement_name(">=1")
