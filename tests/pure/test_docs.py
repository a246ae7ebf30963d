"""The docs are true: tables recomputed, cited tests existing, links resolving, nothing private.

The figures and tables committed under docs/ come from the commands that made them; the
README stays short, quotes the test command CI runs, and no page needs a folder of one
machine (the team's ``../shared``, an absolute ``/work/`` path).
"""

from __future__ import annotations

import ast
import csv
import re
from pathlib import Path

import numpy as np
import pytest

from pm_description.scenario import PAPER_CASES, load_scenario, paper_scenario_path
from pm_ilc_controller.metrics import Limits, trial_table
from pm_ilc_controller.simulation import simulate

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("case", PAPER_CASES)
def test_docs_offline_tables_are_what_pm_ilc_offline_computes_now(case):
    """docs/offline/<case>/iterations.csv is `pm_ilc_offline --out docs/offline`'s output."""
    path = ROOT / "docs" / "offline" / case / "iterations.csv"
    rows = list(csv.DictReader(path.open()))
    scenario = load_scenario(paper_scenario_path(case))
    settings = scenario.controller()
    record = simulate(scenario, len(rows))
    fresh = trial_table(record.signals, Limits(settings.kb1, settings.kb2,
                                               scenario.position_limit, scenario.velocity_limit))
    for stored, now in zip(rows, fresh):
        assert int(stored["iteration"]) == now["iteration"]
        np.testing.assert_allclose(float(stored["rms_e1_m"]), now["rms_e1"], rtol=1e-12)
        np.testing.assert_allclose(float(stored["max_gamma2_mps"]), now["max_gamma2"], rtol=1e-12)
        np.testing.assert_allclose(float(stored["max_u_kPa"]), now["max_u"], rtol=1e-12)


def _fault_table() -> list[str]:
    """Return the rows, one header first, of every docs/faults.md table headed "| fault |"."""
    lines = (ROOT / "docs" / "faults.md").read_text().splitlines()
    rows: list[str] = []
    in_table = False
    for line in lines:
        if line.startswith("| fault |"):
            in_table = True
            if not rows:
                rows.append(line)
        elif not line.startswith("| "):
            in_table = False
        elif in_table and "---" not in line:
            rows.append(line)
    return rows


def test_every_test_the_fault_table_names_exists():
    """docs/faults.md: each row cites a test; a renamed or deleted test fails here."""
    rows = _fault_table()
    assert len(rows) > 10
    defined: dict[str, set[str]] = {}
    for path in (ROOT / "tests").rglob("test_*.py"):
        tree = ast.parse(path.read_text())
        defined[path.name] = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    cited = 0
    for row in rows[1:]:
        for file, name in re.findall(r"(test_\w+\.py)::(test_\w+)", row):
            assert name in defined[file], f"docs/faults.md cites {file}::{name}: no such test"
            cited += 1
        for name in re.findall(r"`(test_\w+)`", row):   # a bare name: any test file
            assert any(name in names for names in defined.values()), name
            cited += 1
    assert cited >= len(rows) - 1


def test_the_fault_table_cites_test_files_where_they_are():
    """A citation with a path (tests/ros/test_x.py::...) names the file's real folder."""
    for row in _fault_table()[1:]:
        for path in re.findall(r"`(tests/[\w/]+\.py)(?:::\w+)?`", row):
            assert (ROOT / path).is_file(), f"docs/faults.md cites {path}, which does not exist"


README_MAX_LINES = 200


def test_the_readme_is_short():
    """A newcomer reads README.md in five minutes; the rest is in docs/."""
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines"


def _markdown_files() -> list[Path]:
    """Return every markdown file users read: README.md, docs/, bags/, bench/."""
    files = [ROOT / "README.md"]
    for folder in ("docs", "bags", "bench"):
        files += sorted((ROOT / folder).rglob("*.md"))
    return files


#: A folder of one machine: the team's private ../shared, or an absolute /work/ path.
PRIVATE_PATH = re.compile(r"\.\./shared\b|(?<![\w.~-])/work/")


def test_no_page_refers_to_a_folder_of_one_machine():
    """Nothing users run or read may need ../shared or a /work/ path of this machine."""
    assert len(_markdown_files()) >= 10
    found = [f"{path.relative_to(ROOT)}:{number}: {line.strip()}"
             for path in _markdown_files()
             for number, line in enumerate(path.read_text().splitlines(), 1)
             if PRIVATE_PATH.search(line)]
    assert not found, "\n".join(found)


def test_the_private_path_pattern_catches_what_it_must():
    for line in ("run ../shared/rosns CMD", "`/work/shared/rosns`", "see (/work/main/x)",
                 "cd /work/wt-docs"):
        assert PRIVATE_PATH.search(line), line
    for line in ("scripts/rosns CMD", "src/pm_x/work/y.py", "../docs/analysis.md"):
        assert not PRIVATE_PATH.search(line), line


#: [text](target) and ![alt](target), not inside inline code.
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def _without_fences(text: str) -> str:
    """Return *text* without its fenced code blocks."""
    return re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)


def _without_code(text: str) -> str:
    """Return *text* with fenced blocks and inline code blanked (links there are no links)."""
    return re.sub(r"`[^`\n]*`", "``", _without_fences(text))


def _heading_anchors(path: Path) -> set[str]:
    """Return the anchors GitHub makes of the headings of *path* (outside code blocks)."""
    anchors = set()
    for line in _without_fences(path.read_text()).splitlines():
        match = re.match(r"#{1,6}\s+(.*)", line)
        if match:
            title = match.group(1).strip().lower().replace("`", "")
            anchors.add(re.sub(r"\s", "-", re.sub(r"[^\w\- ]", "", title)))
    return anchors


def test_the_anchor_rule_is_github_s(tmp_path: Path):
    page = tmp_path / "page.md"
    page.write_text("# Top\n## A trial's folder\n### Watching: `ros2 topic echo`\n"
                    "```bash\n# a comment, no heading\n```\n")
    assert _heading_anchors(page) == {"top", "a-trials-folder", "watching-ros2-topic-echo"}


def test_every_relative_link_in_the_readme_and_docs_points_to_a_file_that_exists():
    """Relative links (pages, figures, source files) and their #anchors resolve in the tree."""
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    checked, broken = 0, []
    for page in pages:
        for target in LINK.findall(_without_code(page.read_text())):
            if re.match(r"[a-z][a-z0-9+.-]*:", target):   # http:, https:, mailto:
                continue
            file_part, _, anchor = target.partition("#")
            path = (page.parent / file_part).resolve() if file_part else page
            checked += 1
            if not path.exists():
                broken.append(f"{page.relative_to(ROOT)}: {target} (no such file)")
            elif anchor and path.suffix == ".md" and anchor not in _heading_anchors(path):
                broken.append(f"{page.relative_to(ROOT)}: {target} (no such heading)")
            elif ROOT not in path.parents and path != ROOT:
                broken.append(f"{page.relative_to(ROOT)}: {target} (outside the repository)")
    assert checked > 30
    assert not broken, "\n".join(broken)


def test_the_readme_links_every_docs_page():
    readme = (ROOT / "README.md").read_text()
    for page in sorted((ROOT / "docs").glob("*.md")):
        assert f"(docs/{page.name})" in readme, f"README.md does not link docs/{page.name}"


README_TEST_COMMAND = ("scripts/setup.sh && scripts/install_browser.sh && "
                       ".venv/bin/python -m pytest tests")


def test_the_readme_test_command_is_the_one_ci_runs():
    """The README's quick start shows the command `.ci/run` runs: set-up, then pytest."""
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"^```bash\n(.*?)^```", readme, flags=re.S | re.M)
    commands = [line.strip() for block in blocks for line in block.splitlines()]
    assert README_TEST_COMMAND in commands
    *setup, test = README_TEST_COMMAND.split(" && ")
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if line.strip() and not line.strip().startswith("#")]
    for step in setup:
        assert step in ci, f".ci/run does not run {step}"
    runs = re.findall(r"(\S*python -m pytest[^|&;\n]*)", "\n".join(ci))
    assert runs, ".ci/run runs no pytest"
    assert all(run.strip() == test for run in runs), runs
    assert f"#   {README_TEST_COMMAND}" in (ROOT / ".ci" / "run").read_text()


def test_the_performance_page_quotes_the_portable_command_run_all_prints():
    """bench/run_all.py writes relative paths and <earlier checkout>, and so does the page."""
    import subprocess
    import sys

    argv = ["--out", str(ROOT / "docs" / "performance.md"), "--before", "/tmp/h6/base",
            "--profile", "--save-json", "/tmp/run.json"]
    probe = subprocess.run([sys.executable, "-c", "import sys, run_all; "
                            "print(run_all.portable_command(sys.argv[1:]))", *argv],
                           cwd=ROOT / "bench", capture_output=True, text=True, timeout=120)
    assert probe.returncode == 0, probe.stderr
    command = probe.stdout.strip()
    assert command == ("scripts/rosns .venv/bin/python bench/run_all.py --out docs/performance.md"
                       " --before <earlier checkout> --profile")
    page = (ROOT / "docs" / "performance.md").read_text().splitlines()
    quoted = [line.strip() for line in page if line.startswith("    scripts/rosns")]
    assert quoted, "the page quotes no run_all command"
    # the page's own run: the same portable form (relative paths; a --before tree named so)
    assert quoted[0].startswith("scripts/rosns .venv/bin/python bench/run_all.py "
                                "--out docs/performance.md"), quoted[0]
    assert "/tmp/" not in quoted[0] and "/work/" not in quoted[0], quoted[0]
    if "--before" in quoted[0]:
        assert "--before <earlier checkout>" in quoted[0]
        assert any("before tree" in line and "<earlier checkout>" in line for line in page)


def test_commands_in_the_readme_and_docs_run_from_a_checkout():
    """A command starts the venv's programs (.venv/bin/...), never whatever is on PATH."""
    bare = re.compile(r"^(?:[A-Z_]+=\S+\s+)*(?:pm_\w+|python3?)\b")
    found = []
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]:
        blocks = re.findall(r"^```(?:bash|sh)\n(.*?)^```", page.read_text(), flags=re.S | re.M)
        for line in (line.strip() for block in blocks for line in block.splitlines()):
            if bare.match(line):
                found.append(f"{page.relative_to(ROOT)}: {line}")
    assert not found, "\n".join(found)
    assert bare.match("PM_ILC_RT_PRIORITY=10 pm_bringup") and bare.match("python -m pm_bag")
    assert not bare.match(".venv/bin/pm_bringup") and not bare.match("scripts/rosns .venv/bin/x")


# --- numbers copied into the pages from the committed CSVs ----------------------------------

def _csv(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(path.open()))


def _table_rows(text: str, first_cell: str) -> list[list[str]]:
    """Return the cells of the markdown table rows whose first cell starts with ``first_cell``."""
    rows = []
    for line in text.splitlines():
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip().strip("|"))]
        if line.startswith("|") and cells[0].startswith(first_cell):
            rows.append(cells)
    return rows


def test_the_readme_comparison_table_is_the_committed_comparison_csv():
    """Pin the README's headline table and ratios to docs/comparison/comparison.csv.

    (test_baselines recomputes that CSV with pm_ilc_compare, so the chain ends in a command.)
    """
    names = {"blf_ilc": "BLF-ILC", "p_ilc": "P-type ILC", "pd": "PD", "pd_ilc": "PD + P-type ILC"}
    expected = [[names[r["law"]], f"{float(r['rms_e1_it1_m']):.3e} m",
                 f"{float(r['rms_e1_it20_m']):.3e} m", f"{float(r['max_gamma2_over_kb2']):.3f}",
                 r["constraints_held"], r["barrier_samples"]]
                for r in _csv(ROOT / "docs" / "comparison" / "comparison.csv")]
    readme = (ROOT / "README.md").read_text()
    shown = [cells[1:] for cells in _table_rows(readme, "1") + _table_rows(readme, "2")]
    assert shown == expected
    by = {(r["case"], r["law"]): float(r["rms_e1_it20_m"])
          for r in _csv(ROOT / "docs" / "comparison" / "comparison.csv")}
    ratios = [by[(case, "blf_ilc")] / by[(case, "pd")] for case in PAPER_CASES]
    assert (f"error is {ratios[0]:.1f} (case 1) and {ratios[1]:.1f} (case 2) times below the "
            "BLF-ILC's at iteration 20") in " ".join(readme.split())


def test_the_offline_page_table_is_the_committed_iterations_csv():
    """docs/offline.md's RMS e1 per iteration and largest |gamma2|/kb2: the offline CSVs."""
    page = (ROOT / "docs" / "offline.md").read_text()
    tables = {case: _csv(ROOT / "docs" / "offline" / case / "iterations.csv")
              for case in PAPER_CASES}
    for iteration in (1, 5, 10, 20):
        (cells,) = [c for c in _table_rows(page, str(iteration)) if c[0] == str(iteration)]
        assert cells[1:] == [f"{float(tables[c][iteration - 1]['rms_e1_m']):.3e} m"
                             for c in PAPER_CASES]
    (gamma,) = _table_rows(page, "largest")
    for case, cell in zip(PAPER_CASES, gamma[1:]):
        kb2 = load_scenario(paper_scenario_path(case)).controller().kb2
        worst = max(range(len(tables[case])),
                    key=lambda i: float(tables[case][i]["max_gamma2_mps"]))
        ratio = float(tables[case][worst]["max_gamma2_mps"]) / kb2
        assert cell == f"{ratio:.3f} (iteration {worst + 1})"
