"""The trial report opened in headless Chromium: it renders, logs no error, fetches nothing.

Chromium is Debian's ``chromium`` package. ``.ci/run`` installs it
(``scripts/install_browser.sh``), and under CI (``CI=true``) a missing browser
fails this module; elsewhere it is skipped with the reason and the command
that installs it. The screenshot a person can look at is written to
``results/browser/report.png`` (and its path printed).

The committed example, docs/analysis/report.html, is opened the same way, and its
screenshot docs/analysis/report.png (made by ``tests/support/browser.py``, the
command docs/analysis.md gives) must be of that page as it renders now.
"""

from __future__ import annotations

import os
import shutil
import struct
from pathlib import Path

import pytest

from pm_description.scenario import load_scenario, paper_scenario_path
from pm_ilc_tools.analyze_cli import main as analyze
from pm_ilc_tools.report import FIGURE_TITLES, section_id
from support.browser import HeadlessChromium, find_chromium
from support.browser import main as screenshot
from support.offline_bag import write_offline_bag

ROOT = Path(__file__).resolve().parents[2]
SCREENSHOT = ROOT / "results" / "browser" / "report.png"
EXAMPLE = ROOT / "docs" / "analysis" / "report.html"
EXAMPLE_SCREENSHOT = ROOT / "docs" / "analysis" / "report.png"


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR", f"{path} is no PNG"
    return struct.unpack(">II", head[16:24])


@pytest.fixture(scope="module")
def chromium() -> str:
    path = find_chromium()
    if path is None:
        reason = ("no Chromium on PATH (Debian's chromium package: scripts/install_browser.sh, "
                  "or PM_CHROMIUM=/path/to/chromium)")
        if os.environ.get("CI") == "true":
            pytest.fail(f"{reason}; .ci/run installs it, so CI must have it")
        pytest.skip(reason)
    return path


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> Path:
    bags = tmp_path_factory.mktemp("bags")
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    bag = write_offline_bag(bags / "browser_trial", scenario, 2, trial="browser_trial")
    out = tmp_path_factory.mktemp("report")
    assert analyze([str(bag), "--out", str(out)]) == 0
    return out / "report.html"


def test_the_report_renders_with_no_console_error_and_nothing_fetched(chromium, report,
                                                                      tmp_path):
    with HeadlessChromium(chromium) as browser:
        browser.open(report.as_uri())
        shot = browser.screenshot(tmp_path / "report.png")
        assert browser.console_errors() == []
        fetched = browser.requested_urls()
        assert fetched[0] == report.as_uri()
        assert all(url.startswith("data:") for url in fetched[1:]), fetched
        images = browser.evaluate(
            "Array.from(document.images).map(i => [i.complete, i.naturalWidth, i.alt])")
        assert len(images) == 1 + len(FIGURE_TITLES)
        assert all(done and width > 500 for done, width, _alt in images), images
        table = section_id("browser_trial", "iterations")
        rows = browser.evaluate(f"document.querySelectorAll('#{table} tbody tr').length")
        assert rows == 2
        first_cell = browser.evaluate(f"document.querySelector('#{table} tbody td').innerText")
        assert first_cell == "1"
        height = browser.evaluate("document.documentElement.scrollHeight")
        assert height > 3000  # the figures are laid out, not collapsed
    SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(shot, SCREENSHOT)
    print(f"report screenshot: {SCREENSHOT}")


def test_the_harness_sees_a_console_error_and_an_outside_fetch(chromium, tmp_path):
    page = tmp_path / "broken.html"
    page.write_text('<!DOCTYPE html><html><head><link rel="icon" href="data:,"></head><body>'
                    '<img src="missing.png"><script>console.error("boom")</script>'
                    "</body></html>")
    with HeadlessChromium(chromium) as browser:
        browser.open(page.as_uri())
        errors = browser.console_errors()
        assert any("boom" in e for e in errors), errors
        assert any(url.endswith("/missing.png") for url in browser.requested_urls())


def test_the_committed_example_renders_and_its_screenshot_is_of_it(chromium, tmp_path):
    fresh = tmp_path / "report.png"
    assert screenshot([str(EXAMPLE), str(fresh)]) == 0  # no console error, nothing fetched
    width, height = _png_size(fresh)
    committed_width, committed_height = _png_size(EXAMPLE_SCREENSHOT)
    assert committed_width == width == 1280
    # fonts may differ by a few pixels between Chromium builds; a screenshot of another
    # page (a 2-iteration trial, a report without a section) is thousands of pixels off
    assert abs(committed_height - height) <= 0.02 * height, (committed_height, height)
    assert "analysis/report.png" in (ROOT / "docs" / "analysis.md").read_text()


def test_the_screenshot_command_refuses_a_page_with_a_console_error(chromium, tmp_path):
    page = tmp_path / "broken.html"
    page.write_text('<!DOCTYPE html><html><head><link rel="icon" href="data:,"></head>'
                    '<body><script>console.error("boom")</script></body></html>')
    assert screenshot([str(page), str(tmp_path / "broken.png")]) == 1
    assert not (tmp_path / "broken.png").exists()
