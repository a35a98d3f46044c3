"""The HTML report as a person sees it, in headless Chromium (tests/browser.py): a valid
registration of a synthetic pair (3-D views drawn, tables and counts as in the result, no console
error) and a refused one (it says why, in words)."""

from __future__ import annotations

import numpy as np
import pytest

from prose.chain import ROLES
from prose.config import build_config, with_overrides
from prose.io import report
from prose.io.result import Result
from prose.stages.registration import register as registration
from tests.browser import chromium, console_errors, distinct_colours, element_image, save_screenshot, wait_for
from tests.report_pair import parsed_pair

pytestmark = pytest.mark.slow

CAPTURE_RGB = {"reference": (0x1F, 0x77, 0xB4), "source": (0xFF, 0x7F, 0x0E)}


def _coloured_pixels(rgb: np.ndarray, colour: tuple[int, int, int], tol: int = 60) -> int:
    return int((np.abs(rgb.astype(int) - colour).sum(axis=2) < tol).sum())


def _open(driver, path) -> None:
    driver.get(path.resolve().as_uri())
    wait_for(lambda: driver.execute_script("return document.readyState") == "complete", 120, "the report")


def _shown_counts(driver) -> dict[str, int]:
    from selenium.webdriver.common.by import By

    return {e.get_attribute("data-count"): int(e.text) for e in driver.find_elements(By.CSS_SELECTOR, "[data-count]")}


def test_report_renders_in_chromium(pair, registered, tmp_path):
    from selenium.webdriver.common.by import By

    with chromium() as driver:
        _open(driver, pair / "report.html")
        plots = "return document.querySelectorAll('#clouds-before canvas, #clouds-after canvas').length"
        wait_for(lambda: driver.execute_script(plots) >= 2, 60, "the 3-D views")
        shot = save_screenshot(driver, tmp_path / "report.png")
        assert shot.stat().st_size > 10_000
        assert console_errors(driver) == []
        # The 3-D views drew both clouds (WebGL): blue reference and orange source points.
        for div in ("clouds-before", "clouds-after"):
            image = element_image(driver.find_element(By.ID, div))
            assert all(_coloured_pixels(image, c) > 500 for c in CAPTURE_RGB.values()), div
        topdown = element_image(driver.find_element(By.ID, "topdown"))
        assert distinct_colours(topdown) > 50
        assert _shown_counts(driver) == report.counts(registered)
        tables = {
            s: len(driver.find_elements(By.CSS_SELECTOR, f"#{s} table tr")) for s in ("matches", "timings-section")
        }
        assert tables["matches"] >= len(registered["correspondences"]) + 1
        assert tables["timings-section"] == 1 + 4 * 2 + 2 + 1  # header, capture stages, pair stages, total
        verdict = driver.find_element(By.ID, "verdict").text
        assert verdict.startswith("Registered") and "winning hypothesis" in verdict
        moved = driver.find_element(By.ID, "changes").text
        assert f"Moved ({len(registered['changes']['moved'])})" in moved


def test_refused_registration_says_why(pair, registered, tmp_path):
    """A registration refused for too low a score: the page says so in words, draws no 'after'."""
    from selenium.webdriver.common.by import By

    parsed, corr = parsed_pair(pair)
    conf = with_overrides(build_config(), {"registration": {"min_score": 0.99, "fallback_below_score": 0.99}})
    geos = [parsed[r].geometry for r in ROLES]
    reg = registration.register(
        parsed["reference"].graph,
        parsed["source"].graph,
        geos[0].down_points,
        geos[1].down_points,
        corr.candidate_pairs,
        conf.registration,
        metric=(True, True),
    )
    assert not reg.valid
    result = Result.build(conf, parsed, corr, reg, registered["timings_s"])
    page = tmp_path / "refused.html"
    page.write_text(result.report_html(), encoding="utf-8")
    with chromium() as driver:
        _open(driver, page)
        assert console_errors(driver) == []
        verdict = driver.find_element(By.ID, "verdict").text
        assert verdict.startswith("Refused: no transform is returned")
        assert f"because {result.document['reason']}" in verdict
        assert "no change is reported" in verdict
        assert "No transform was returned" in driver.find_element(By.ID, "clouds").text
        assert driver.find_elements(By.ID, "clouds-after") == []
        assert _shown_counts(driver)["moved"] == 0
