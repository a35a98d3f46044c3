"""``prose.io.capture`` against hostile documents (issue 13): every number of transforms.json is
bounded and refused naming its field, JSON that Python cannot hold is refused cleanly, and the
cost of an upload (frames, pixels, distinct files) is checked from the document and the image
headers before any pixel is decoded."""

from __future__ import annotations

import json
import struct
import time
import zipfile
import zlib
from pathlib import Path

import pytest
from PIL import ImageFile

from prose.config import CaptureConfig
from prose.io.capture import CaptureError, load_capture, probe_capture
from prose.io.capture import bundle as bundle_module
from prose.io.capture import loader as loader_module
from tests.capture_bundles import H, W, edit, fails, write_bundle, zip_dir

pytestmark = pytest.mark.usefixtures("system_tmp")  # tempfile is left empty after every test


@pytest.fixture
def no_pixels(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail the test if any image is decoded (headers only)."""
    monkeypatch.setattr(ImageFile.ImageFile, "load", lambda self: pytest.fail(f"decoded {self.size}"))


def write_raw(bundle: Path, key: str, literal: str, frame: bool = False) -> None:
    """Set ``key`` of transforms.json (top level, or of frames[0]) to a raw JSON literal."""
    doc = json.loads((bundle / "transforms.json").read_text())
    (doc["frames"][0] if frame else doc)[key] = "@@"
    (bundle / "transforms.json").write_text(json.dumps(doc).replace('"@@"', literal))


# --------------------------------------------------------------------------- numbers (issue 13 item 3)

BIG = "1" + "0" * 400  # 10^400: an integer Python holds, but no float
HUGE = "9" * 5000  # beyond Python's int_max_str_digits (4300): json.loads raises ValueError


@pytest.mark.parametrize(
    ("key", "literal", "frame", "problem"),
    [
        ("fl_x", "1e400", False, r"fl_x is not finite \(inf\)"),
        ("fl_x", BIG, False, r"fl_x = a 401-digit integer is out of range"),
        ("fl_x", HUGE, False, r"not valid JSON \(a number too long to read"),
        ("w", "1e400", False, "w must be a positive whole number, not inf"),
        ("w", BIG, False, "w must be a positive whole number at most 100000, not a 401-digit integer"),
        ("cy", "-" + BIG, True, "cy = a 401-digit integer is out of range"),
        ("k1", "1e400", False, r"k1 is not finite"),
        ("k2", "250", False, r"k2 = 250 is out of range; accepted: -100 to 100"),
        ("timestamp", BIG, True, "timestamp = a 401-digit integer is out of range"),
        ("depth_unit_scale_factor", BIG, False, "depth_unit_scale_factor = a 401-digit integer is out of range"),
        ("depth_unit_scale_factor", "1e-9", False, "depth_unit_scale_factor = 1e-09 is out of range"),
        ("gravity", f"[0, 0, {BIG}]", False, "gravity component = a 401-digit integer is out of range"),
        ("gravity", "[0, 0, 1e400]", False, "gravity .* is not a direction"),
        ("transform_matrix", f"[[1, 0, 0, {BIG}], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]", True, "beyond 1e"),
        ("transform_matrix", "[[1, 0, 0, 1e400], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]", True, "non-finite"),
    ],
)
def test_numbers_bounded_and_named(bundle: Path, key: str, literal: str, frame: bool, problem: str) -> None:
    write_raw(bundle, key, literal, frame)
    with fails("room/transforms.json", problem):
        probe_capture(bundle)


def test_deep_nesting_refused(bundle: Path) -> None:
    (bundle / "transforms.json").write_text('{"frames": ' + "[" * 30_000 + "]" * 30_000 + "}")
    with fails("room/transforms.json", r"not valid JSON \(nested too deeply\)"):
        probe_capture(bundle)


def test_instance_id_of_5000_digits_refused(tmp_path: Path) -> None:
    write_bundle(tmp_path / "room", masks=True)
    (tmp_path / "room/instances.json").write_text(json.dumps({"7": "table", "9" * 5000: "chair"}))
    with fails("room/instances.json", "key '99999.* is not a positive integer instance id"):
        probe_capture(tmp_path / "room")


@pytest.mark.parametrize(
    ("change", "problem"),
    [
        (lambda d: d.update(fl_x=1e6), r"fl_x = 1e\+06 px is not a focal length for a 32x24 image \(0.32 to 3200\)"),
        (lambda d: d.update(fl_y=0.1), "fl_y = 0.1 px is not a focal length"),
        (lambda d: d.update(cx=500.0), r"cx = 500 px is not a principal point for a 32x24 image \(-32 to 64\)"),
    ],
)
def test_intrinsics_checked_against_the_image_size(bundle: Path, change, problem: str) -> None:
    edit(bundle, change)
    with fails("room/transforms.json: frames[0] (images/0000.png)", problem):
        probe_capture(bundle)


# --------------------------------------------------------------------------- cost (issue 13 item 7)


def frames_doc(n: int, frame: str) -> bytes:
    """transforms.json text with ``n`` copies of one frame, built without a Python list of frames."""
    return ('{"fl_x": 30, "fl_y": 30, "cx": 16, "cy": 12, "frames": [' + ",".join([frame] * n) + "]}").encode()


def test_300k_frame_document_refused_before_parsing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The issue's document (300 000 posed frames, 34 MB of JSON in an 845 KB zip): refused from the
    archive's directory by its size, in well under a second, before json.loads sees it."""
    eye = "[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]"
    text = frames_doc(300_000, '{"file_path": "images/000000.png", "transform_matrix": ' + eye + "}")
    upload = tmp_path / "many.zip"
    with zipfile.ZipFile(upload, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("transforms.json", text)
    assert upload.stat().st_size < 1_000_000
    monkeypatch.setattr("prose.io.capture.values.json.loads", lambda *a: pytest.fail("parsed"))
    start = time.process_time()  # CPU time: the machine's load does not count
    with fails("many.zip!transforms.json", f"{len(text)} bytes, more than capture.max_metadata_bytes = 16777216"):
        probe_capture(upload)
    assert time.process_time() - start < 2.0


def test_300k_short_frames_refused_before_any_frame_is_parsed(tmp_path: Path, monkeypatch) -> None:
    """Under the size limit (5 MB), the count is checked right after parsing, before per-frame work."""
    text = frames_doc(300_000, '{"file_path": "a.png"}')
    assert len(text) < CaptureConfig().max_metadata_bytes
    (tmp_path / "many").mkdir()
    (tmp_path / "many/transforms.json").write_bytes(text)
    monkeypatch.setattr(bundle_module, "_parse_frame", lambda *a: pytest.fail("a frame was parsed"))
    start = time.process_time()  # CPU time: the machine's load does not count
    with fails("many/transforms.json", "300000 frames listed, more than capture.max_listed_frames = 20000"):
        probe_capture(tmp_path / "many")
    assert time.process_time() - start < 2.0


def big_png(path: Path, side: int) -> Path:
    """A valid 8-bit grey PNG of side x side black pixels (side a multiple of 1000), written without
    holding them."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    z = zlib.compressobj(1)
    rows = bytes((side + 1) * 1000)  # 1000 rows: filter byte 0, then the row
    idat = b"".join(z.compress(rows) for _ in range(side // 1000)) + z.flush()
    ihdr = struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b""))
    return path


@pytest.mark.usefixtures("no_pixels")
def test_huge_frames_refused_from_their_headers(tmp_path: Path) -> None:
    """Two 12 000 x 12 000 PNG frames (a few KB zipped): refused without decoding a pixel."""
    root = tmp_path / "bomb"
    (root / "images").mkdir(parents=True)
    frames = [{"file_path": big_png(root / f"images/{i}.png", 12_000).name, "transform_matrix": None} for i in range(2)]
    for i, frame in enumerate(frames):
        frame.update(
            file_path=f"images/{i}.png", transform_matrix=[[1, 0, 0, i], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
        )
    (root / "transforms.json").write_text(
        json.dumps({"fl_x": 9e3, "fl_y": 9e3, "cx": 6e3, "cy": 6e3, "frames": frames})
    )
    upload = zip_dir(root, tmp_path / "bomb.zip")
    assert upload.stat().st_size < 500_000
    problem = "image is 12000x12000 = 144000000 pixels, more than capture.max_image_pixels = 40000000"
    for fn in (probe_capture, load_capture):
        with fails("bomb.zip!images/0.png", problem):
            fn(upload)


@pytest.mark.usefixtures("no_pixels")
def test_total_pixels_refused_from_headers(bundle: Path) -> None:
    with fails("room/transforms.json", f"3 frames of {W}x{H} = {3 * W * H} pixels, more than capture.max_total_pixels"):
        probe_capture(bundle, CaptureConfig(max_total_pixels=2 * W * H))
    assert probe_capture(bundle, CaptureConfig(max_total_pixels=3 * W * H)).n_frames == 3


def test_every_frame_needs_its_own_image(tmp_path: Path) -> None:
    """2 000 frames of one image: refused at probe time, naming the first repeat."""
    write_bundle(tmp_path / "room", n=2)
    edit(tmp_path / "room", lambda d: d.update(frames=[dict(d["frames"][0], timestamp=i) for i in range(2000)]))
    with fails("room/transforms.json", r"frames\[1\] and frames\[0\] have the same file_path 'images/0000.png'"):
        probe_capture(tmp_path / "room")


@pytest.mark.usefixtures("no_pixels")
def test_probe_decodes_nothing(tmp_path: Path) -> None:
    write_bundle(tmp_path / "room", masks=True)
    info = probe_capture(zip_dir(tmp_path / "room", tmp_path / "room.zip"))
    assert (info.n_frames, info.has_depth, info.has_masks) == (3, True, True)


def test_extraction_goes_to_the_given_tmp_dir(bundle: Path, tmp_path: Path, monkeypatch) -> None:
    chosen = tmp_path / "store-tmp"
    chosen.mkdir()
    seen: list[Path] = []
    real = loader_module._decode_bundle
    monkeypatch.setattr(
        loader_module, "_decode_bundle", lambda plan, src, *a: seen.append(src.root) or real(plan, src, *a)
    )
    cap = load_capture(zip_dir(bundle, tmp_path / "room.zip"), tmp_dir=chosen)
    assert cap.n_frames == 3 and seen[0].is_relative_to(chosen) and list(chosen.iterdir()) == []


def test_refusals_are_capture_errors_never_others(bundle: Path) -> None:
    """The service turns CaptureError into 422; anything else would be a 500."""
    original = (bundle / "transforms.json").read_text()
    for literal in ("1e400", BIG, HUGE, "NaN", "-Infinity", "[]", "{}", '"x"', "true", "null"):
        (bundle / "transforms.json").write_text(original)
        write_raw(bundle, "fl_x", literal)
        try:
            probe_capture(bundle)
        except CaptureError:
            continue
        pytest.fail(f"fl_x = {literal[:20]} was accepted")
