"""No 5xx from any input: arbitrary ``options`` and arbitrary ``transforms.json`` through
``POST /register`` (Hypothesis), the API process free of torch, and the 503 of a submission whose
model no worker runs. A real API on a real redis-server, no workers: accepted jobs stay queued.
"""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
import zipfile

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from prose.config import PipelineConfig, field_paths
from tests.capture_bundles import write_bundle
from tests.service.conftest import ROOT, start_service, stop_service

#: Examples per property: the module stays well under a minute on a quiet machine.
EXAMPLES = 40
#: Derandomized (the same examples every run, no example database in the tree) and no shrinking:
#: a failure is reported at once with its example, instead of minutes of shrinking over HTTP.
SETTINGS = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,
    database=None,
    phases=[Phase.explicit, Phase.generate],
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    s = start_service(tmp_path_factory.mktemp("hostile"), {"PROSE_RATE_LIMIT_PER_MINUTE": "0"})
    yield s
    stop_service(s)


@pytest.fixture(scope="module")
def client(svc):
    with svc.client() as c:
        yield c


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> tuple[dict, dict[str, bytes]]:
    """A tiny valid RGB-D bundle: its transforms.json and its other files (name -> bytes)."""
    root = tmp_path_factory.mktemp("bundle") / "room"
    doc = write_bundle(root, n=2)
    files = {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}
    files.pop("transforms.json")
    return doc, files


def zipped(transforms_text: str, files: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("transforms.json", transforms_text)
        for name, data in files.items():
            zf.writestr(name, data)
    return buf.getvalue()


def assert_answered(r) -> None:
    """A 202, or a 4xx problem document; a 503 only as the documented 'no worker can run it'."""
    if r.status_code == 202:
        return
    assert r.headers.get("content-type") == "application/problem+json", (r.status_code, r.text[:500])
    body = r.json()
    assert r.status_code < 500 or body["type"] == "urn:prose:problem:no-worker", (r.status_code, r.text[:500])
    assert body["status"] == r.status_code and body["detail"]


# --------------------------------------------------------------------------- documents of any shape

#: JSON number texts of any size (json.dumps cannot write 1e400 or a 5000-digit integer as text
#: the way a hostile client does).
_NUMBERS = st.one_of(
    st.integers().map(str),
    st.integers(min_value=1, max_value=6000).map(lambda n: "9" * n),
    st.floats(allow_nan=False, allow_infinity=False).map(repr),
    st.integers(min_value=300, max_value=100_000).map(lambda e: f"1e{e}"),
    st.integers(min_value=300, max_value=100_000).map(lambda e: f"-2.5E+{e}"),
    st.sampled_from(["NaN", "Infinity", "-Infinity", "-0", "0.0", "1e-400"]),
)
_SCALARS = st.one_of(_NUMBERS, st.sampled_from(["true", "false", "null"]), st.text(max_size=20).map(json.dumps))
#: Keys a configuration has (so documents reach deep into validation), and arbitrary ones.
_KEYS = st.sampled_from(sorted({p for path in field_paths() for p in path.split(".")} | {"preset", "endpoint"}))


def _compound(children):
    lists = st.lists(children, max_size=4).map(lambda xs: "[" + ", ".join(xs) + "]")
    items = st.tuples(st.one_of(_KEYS, st.text(max_size=8)).map(json.dumps), children)
    objects = st.lists(items, max_size=4).map(lambda kv: "{" + ", ".join(f"{k}: {v}" for k, v in kv) + "}")
    return st.one_of(lists, objects)


_VALUES = st.recursive(_SCALARS, _compound, max_leaves=12)
_DEEP = st.integers(min_value=1, max_value=40_000).map(lambda d: "[" * d + "1" + "]" * d)
#: Whole options documents: an object of sections (known or not) holding anything, or any value.
_SECTIONS = st.sampled_from([*PipelineConfig.model_fields, "preset", "bogus"])
_OPTIONS = st.one_of(
    st.lists(st.tuples(_SECTIONS.map(json.dumps), st.one_of(_VALUES, _DEEP)), max_size=4).map(
        lambda kv: "{" + ", ".join(f"{k}: {v}" for k, v in kv) + "}"
    ),
    _VALUES,
    _DEEP.map(lambda d: '{"fusion": ' + d + "}"),
)


@SETTINGS
@given(options=_OPTIONS)
def test_any_options_document_is_answered_without_a_5xx(client, pair, options):
    files = {r: (f"{r}.zip", pair[r].read_bytes(), "application/zip") for r in ("reference", "source")}
    assert_answered(client.post("/register", files=files, data={"options": options}))


#: Fields of a transforms.json and of its frames that a hostile document may change.
_TOP_FIELDS = st.sampled_from(["fl_x", "fl_y", "cx", "cy", "w", "h", "frames", "depth_unit_scale_factor", "k1"])
_FRAME_FIELDS = st.sampled_from(["file_path", "depth_file_path", "transform_matrix", "timestamp", "fl_x"])


def edited(doc: dict, edits: list[tuple[str, str, str]]) -> str:
    """``doc`` as JSON text with each edit (where: 'top' or 'frame' 0, key, raw JSON text of the
    value) applied; values are spliced in as text, so they may be what no parser returns."""
    doc = json.loads(json.dumps(doc))
    spliced = {}
    for i, (where, key, value) in enumerate(edits):
        frames = doc.get("frames")
        frame0 = frames[0] if isinstance(frames, list) and frames and isinstance(frames[0], dict) else None
        marker = f"\u0000PROSE-{i}\u0000"
        (frame0 if where == "frame" and frame0 is not None else doc)[key] = marker
        spliced[json.dumps(marker)] = value
    text = json.dumps(doc)
    for marker, value in spliced.items():
        text = text.replace(marker, value)
    return text


@SETTINGS
@given(
    edits=st.lists(
        st.tuples(st.sampled_from(["top", "frame"]), st.one_of(_TOP_FIELDS, _FRAME_FIELDS), st.one_of(_VALUES, _DEEP)),
        min_size=1,
        max_size=3,
    )
)
def test_any_transforms_json_is_answered_without_a_5xx(client, pair, bundle, edits):
    doc, files = bundle
    upload = {
        "reference": ("reference.zip", zipped(edited(doc, edits), files), "application/zip"),
        "source": ("source.zip", pair["source"].read_bytes(), "application/zip"),
    }
    assert_answered(client.post("/register", files=upload))


def test_a_bundle_built_around_the_unchanged_transforms_json_is_accepted(client, pair, bundle):
    """The property above starts from a capture the service takes (so its edits are what fails)."""
    doc, files = bundle
    upload = {
        "reference": ("reference.zip", zipped(json.dumps(doc), files), "application/zip"),
        "source": ("source.zip", pair["source"].read_bytes(), "application/zip"),
    }
    r = client.post("/register", files=upload)
    assert r.status_code == 202, r.text
    spliced = json.loads(edited(doc, [("frame", "timestamp", "1e400"), ("top", "fl_x", "-0"), ("top", "fl_x", "2")]))
    assert spliced["frames"][0]["timestamp"] == math.inf and spliced["fl_x"] == 2


# --------------------------------------------------------------------------- no worker, no torch


def test_foundation_videos_with_no_gpu_worker_running_are_503(client, videos):
    files = {r: (f"{r}.mp4", videos[r].read_bytes(), "video/mp4") for r in ("reference", "source")}
    r = client.post("/register", files=files, data={"options": '{"preset": "foundation"}'})
    assert r.status_code == 503 and r.headers["retry-after"] == "30", r.text
    detail = r.json()["detail"]
    assert detail.startswith("no worker on queue gpu can run geometry.backend=da3 with weights depth-anything/DA3-BASE")
    assert "no worker on queue gpu has advertised in the last 15 s" in detail


_TORCH_FREE = """
import json, sys
from pathlib import Path
from fastapi.testclient import TestClient
from jobs.settings import Settings
from service.app import create_app

redis_url, store, video, *paths = sys.argv[1:]
app = create_app(Settings(redis_url=redis_url, store_dir=store, rate_limit_per_minute=0))
codes = []
foundation = {"options": '{"preset": "foundation"}'}
with TestClient(app) as c:
    zips = {r: (r + ".zip", Path(p).read_bytes(), "application/zip") for r, p in zip(("reference", "source"), paths)}
    mp4s = {r: (r + ".mp4", Path(video).read_bytes(), "video/mp4") for r in ("reference", "source")}
    codes.append(c.post("/register", files=mp4s, data=foundation).status_code)
    codes.append(c.post("/register", files=zips, data=foundation).status_code)
    codes.append(c.post("/register", files=zips).status_code)
loaded = sorted(m for m in ("torch", "transformers", "vggt") if m in sys.modules)
print(json.dumps({"codes": codes, "loaded": loaded}))
"""


def test_the_api_process_imports_no_torch(svc, pair, videos, tmp_path):
    """The API creates the app and answers foundation submissions (503: no worker) and a CPU one
    (202) without importing torch or transformers: the model checks are the workers'."""
    out = subprocess.run(
        [sys.executable, "-c", _TORCH_FREE, svc.redis_url, str(tmp_path), str(videos["reference"])]
        + [str(pair["reference"]), str(pair["source"])],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert json.loads(out.stdout.strip().splitlines()[-1]) == {"codes": [503, 503, 202], "loaded": []}
