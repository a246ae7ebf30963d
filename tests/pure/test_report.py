"""The trial report page: its sections, its numbers (the analysis' own), nothing from outside.

The page is rendered in a real browser by tests/browser/test_report_in_chromium.py.
"""

from __future__ import annotations

import base64
import math
import html.parser
from pathlib import Path

import pytest

from pm_description import interface as api
from pm_description.scenario import load_scenario, paper_scenario_path
from pm_ilc_controller.metrics import table_columns
from pm_ilc_tools.analysis import load_trial
from pm_ilc_tools.report import FIGURE_TITLES, read_status, render_report, section_id
from support.analysis import run_cli
from support.offline_bag import diagnostic_array, write_offline_bag

ITERATIONS = 2
PARTS = ("trial", "summary", "scenario", "iterations", "energy", "figures", "faults", "bag")


def controller_status(mode: str, level: int, reason: str, fault_kind: str = "",
                      rejected_non_finite: int = 0, faults: int = 0) -> bytes:
    values = {"mode": mode, "reason": reason, "fault_kind": fault_kind,
              "faults_latched": faults, "watchdog_trips": 0,
              "rejected_total": rejected_non_finite, "missing_samples_total": 0,
              "learned_iterations": 0, "rejected_off_grid": 0,
              "rejected_non_finite": rejected_non_finite}
    return diagnostic_array(0, level, "pm_ilc_controller: safety", f"{mode}: {reason}", values)


#: what the bag's status topics say: a start, three rejected samples, a fault, a plant error
STATUSES = (
    ("controller_status", 0, controller_status("waiting", api.LEVEL_WARN, "no reference yet")),
    ("controller_status", 3, controller_status("running", api.LEVEL_OK, "the law is running")),
    ("controller_status", 900, controller_status("running", api.LEVEL_OK, "the law is running")),
    ("sim_status", 1200, diagnostic_array(0, api.LEVEL_ERROR, "pm_sim", "board fault: valve",
                                          {"late_commands": 4, "missing_commands": 1})),
    ("controller_status", 1500, controller_status(
        "fault", api.LEVEL_ERROR, "the plant reported a fault", "plant",
        rejected_non_finite=3, faults=1)),
)


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    return write_offline_bag(tmp_path_factory.mktemp("bags") / "faulty", scenario, ITERATIONS,
                             trial="faulty", statuses=STATUSES)


class _Page(html.parser.HTMLParser):
    """Ids, attributes that point somewhere, tables by id (cells' data-value or text)."""

    def __init__(self) -> None:
        super().__init__()
        self.ids: set[str] = set()
        self.links: list[str] = []
        self.tables: dict[str, list[list[str]]] = {}
        self.tags: set[str] = set()
        self._table: str | None = None
        self._cell: list[str] | None = None
        self._value: str | None = None

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        self.tags.add(tag)
        if "id" in attrs:
            self.ids.add(attrs["id"])
        for name in ("src", "href", "action", "data", "poster"):
            if name in attrs:
                self.links.append(attrs[name])
        if tag == "table" and "id" in attrs:
            self._table = attrs["id"]
            self.tables[self._table] = []
        elif tag == "tr" and self._table:
            self.tables[self._table].append([])
        elif tag == "td" and self._table:
            self._cell, self._value = [], attrs.get("data-value")

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)

    def handle_endtag(self, tag):
        if tag == "td" and self._cell is not None and self._table:
            rows = self.tables[self._table]
            rows[-1].append(self._value if self._value is not None else "".join(self._cell))
            self._cell = None
        elif tag == "table":
            self._table = None


def parse(text: str) -> _Page:
    page = _Page()
    page.feed(text)
    return page


@pytest.fixture(scope="module")
def report(bag, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    from pm_ilc_tools.analyze_cli import main

    assert main([str(bag), "--out", str(out)]) == 0
    return out / "report.html"


def test_the_page_has_every_section_of_the_trial(report):
    page = parse(report.read_text())
    assert {section_id("faulty", part) for part in PARTS} | {"convergence"} <= page.ids


def test_the_table_is_the_analysis_table_to_the_last_bit(report, bag):
    page = report.read_text()
    rows = parse(page).tables[section_id("faulty", "iterations")]
    expected = load_trial(bag).table()
    # This bag has no simulator's status (a rig's, as the analysis sees it), so no true
    # state: rms_e1_true is NaN in every row, so the page leaves the
    # column out and says so; the counts (barrier_samples) are a column of their own.
    assert all(math.isnan(r["rms_e1_true"]) for r in expected)
    names = [name for name, *_ in table_columns(expected) if name != "rms_e1_true"]
    assert "barrier_samples" in names
    assert len(rows) == 1 + len(expected)  # the header row has no cells
    assert [[float(v) for v in row] for row in rows[1:]] == [
        [float(r[n]) for n in names] for r in expected]
    assert "Not known from this bag, so not shown: rms e1 true" in page
    assert [int(row[names.index("barrier_samples")]) for row in rows[1:]] == [
        r["barrier_samples"] for r in expected]


def test_a_column_of_known_values_is_shown_and_an_unknown_one_is_said(bag):
    """The same table with a true error known in one row keeps the column (NaN where unknown)."""
    from pm_ilc_tools.report import iteration_table

    table = load_trial(bag).table()
    known = [dict(r) for r in table]
    known[0]["rms_e1_true"] = 1.25e-5
    with_true = iteration_table("t", known)
    assert "Not known from this bag" not in with_true and "rms e1 true [m]" in with_true
    assert 'data-value="1.25e-05"' in with_true and 'data-value="nan"' in with_true
    without = iteration_table("t", table)
    assert "rms e1 true [m]" not in without and "barrier</th>" in without


def test_the_energy_table_is_the_analysis_energy(report, bag):
    rows = parse(report.read_text()).tables[section_id("faulty", "energy-table")]
    expected = load_trial(bag).energy().rows()
    keys = ("iteration", "v1_e1", "v1_gamma2", "v2", "v3", "energy", "dissipation")
    assert [[float(v) for v in row] for row in rows[1:]] == [
        [float(r[k]) for k in keys] for r in expected]


def test_the_page_needs_nothing_from_outside(report):
    text = report.read_text()
    page = parse(text)
    assert "http://" not in text and "https://" not in text and "url(" not in text
    assert "script" not in page.tags and "iframe" not in page.tags
    assert page.links and all(link.startswith(("data:", "#")) for link in page.links), \
        [link[:40] for link in page.links if not link.startswith(("data:", "#"))]
    images = [link for link in page.links if link.startswith("data:image/png;base64,")]
    assert len(images) == 1 + len(FIGURE_TITLES)  # convergence + the trial's figures
    for image in images:
        assert base64.b64decode(image.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"


def test_faults_and_rejected_samples_come_from_the_status_topics(report, bag):
    status = read_status(bag)
    assert [(e.mode, e.level, e.fault_kind) for e in status.controller_events] == [
        ("waiting", api.LEVEL_WARN, ""), ("running", api.LEVEL_OK, ""),
        ("fault", api.LEVEL_ERROR, "plant")]  # the repeated "running" is said once
    assert [(e.level, e.mode) for e in status.plant_events] == [
        (api.LEVEL_ERROR, "board fault: valve")]
    assert status.rejected == {"off_grid": "0", "non_finite": "3"}
    page = parse(report.read_text())
    assert ["non_finite", "3"] in page.tables[section_id("faulty", "rejected")]
    assert ["faults_latched", "1"] in page.tables[section_id("faulty", "counts")]
    text = report.read_text()
    assert "board fault: valve" in text and "the plant reported a fault" in text


def test_the_bags_metadata_is_on_the_page(report, bag):
    topics = parse(report.read_text()).tables[section_id("faulty", "topics")]
    assert {row[0] for row in topics[1:]} == {"/joint_states", "/reference",
                                              "/controller_state", "/controller_status",
                                              "/sim_status"}
    count = sum(1 for topic, *_ in STATUSES if topic == "controller_status")
    row = next(row for row in topics if row and row[0] == "/controller_status")
    assert row[1:3] == ["diagnostic_msgs/msg/DiagnosticArray", str(count)]


def test_several_bags_give_one_page_with_a_section_each(bag, tmp_path, capsys):
    other = tmp_path / "second"
    import shutil

    shutil.copytree(bag, other)
    code, _out, err = run_cli(capsys, bag, other, "--out", tmp_path / "out", "--no-figures")
    assert code == 0, err
    page = parse((tmp_path / "out" / "report.html").read_text())
    assert {section_id("faulty", "trial"), section_id("second", "trial")} <= page.ids
    assert not list((tmp_path / "out").glob("*.png"))  # --no-figures: no files, page has them
    assert sum(link.startswith("data:image/png") for link in page.links) == \
        1 + 2 * len(FIGURE_TITLES)


def test_no_report_without_a_trial():
    with pytest.raises(ValueError, match="at least one trial"):
        render_report([], None)


def test_a_bring_up_bag_in_its_trial_s_namespace_gives_the_same_page(tmp_path):
    """pm_bringup records /<trial>/joint_states, ...: the page finds every topic there."""
    from pm_ilc_tools.analyze_cli import main

    scenario = load_scenario(paper_scenario_path("paper_case1"))
    bag = write_offline_bag(tmp_path / "bags" / "spaced", scenario, ITERATIONS,
                            trial="spaced", statuses=STATUSES, namespace="/spaced")
    assert main([str(bag), "--out", str(tmp_path / "out"), "--no-figures"]) == 0
    page = parse((tmp_path / "out" / "report.html").read_text())
    topics = page.tables[section_id("spaced", "topics")]
    assert {row[0] for row in topics[1:]} == {"/spaced/joint_states", "/spaced/reference",
                                              "/spaced/controller_state",
                                              "/spaced/controller_status",
                                              "/spaced/sim_status"}
    assert ["non_finite", "3"] in page.tables[section_id("spaced", "rejected")]
    assert ["faults_latched", "1"] in page.tables[section_id("spaced", "counts")]
    rows = page.tables[section_id("spaced", "iterations")]
    assert len(rows) == 1 + ITERATIONS


def test_a_lockstep_bag_s_start_is_said_as_sample_time_and_the_trial_s_date_is_shown(report):
    from pm_ilc_tools.report import describe_log_start

    assert describe_log_start(0) == "0 ns (sample time: a lockstep trial's clock starts at 0)"
    assert "1970" not in describe_log_start(1_000_000)
    assert describe_log_start(1_700_000_000_000_000_000) == \
        "1700000000000000000 ns (2023-11-14T22:13:20.000+00:00)"
    assert describe_log_start(None) == "unknown"
    text = report.read_text()
    # the offline bag: started_unix_ns and its stamps' epoch are both 1.7e18 ns
    assert "<dt>trial started (wall clock)</dt><dd>1700000000000000000 ns " \
        "(2023-11-14T22:13:20.000+00:00)</dd>" in text
