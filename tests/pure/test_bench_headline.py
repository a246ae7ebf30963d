"""bench/run_all.py's headline judges issue 14's targets from the parts' data, not by hand.

The parts' sections are built here with known figures (no benchmark runs): each
target is met exactly at its bound and missed just past it, a run too small for a
target judges nothing, and the realtime ratio is against the floor of the same run.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench"
sys.path.insert(0, str(BENCH))

import realtime  # noqa: E402 - from bench/
import run_all  # noqa: E402 - from bench/
from common import Section  # noqa: E402 - from bench/


def _floor(late_ticks: int, seconds: float = 30.0) -> list[Section]:
    entry = {"ticks": int(seconds * 1000), "late_ticks": late_ticks}
    return [Section("floor", "", [], {"normal": dict(entry), "SCHED_FIFO 10": dict(entry)})]


def _realtime(late: dict[str, int], p99_us: int = 200) -> list[Section]:
    return [Section("realtime", "", [], {
        f"{host}_events_rec": {"late_commands_in_window": str(n), "latency_p99_us": str(p99_us),
                               "latency_p50_us": "100", "latency_max_us": "900",
                               "scheduling": "SCHED_FIFO 10", "duration_s": 30, "fault": ""}
        for host, n in late.items()})]


def _run(late: dict[str, int], floor_before: int, floor_after: int, p99_us: int = 200,
         lockstep: dict[str, float] | None = None, completed: int = 5, runs: int = 5,
         offline_factor: float = 150.0, study_s: float = 30.0, study_sets: int = 10_000
         ) -> dict[str, list[Section]]:
    trials = _realtime(late, p99_us)
    before, after = _floor(floor_before), _floor(floor_after)
    lock = lockstep or {"separate": 3000.0, "composed": 5000.0}
    return {
        "realtime": trials, "floor_before": before, "floor_after": after,
        "realtime_floor": [realtime.against_floor(trials, before, after)],
        "lockstep": [Section("lockstep", "", [], {f"{h}_events_rec": v
                                                  for h, v in lock.items()})],
        "robustness": [Section("robustness", "", [], {
            f"{case}_{host}": {"completed": completed, "runs": runs}
            for case in ("paper_case1", "paper_case2") for host in ("separate", "composed")})],
        "offline": [Section("offline", "", [], {"paper_case1": {
            "realtime_factor": offline_factor}})],
        "study": [Section("study", "", [], {"local": {"wall_s": study_s}, "sets": study_sets,
                                            "iterations": 20})],
    }


def _met(section: Section) -> dict[str, str]:
    """Return target -> the 'met' cell of the headline's Markdown table."""
    rows = [line.strip("|").split("|") for line in section.table.splitlines()[2:]]
    return {cells[0].strip(): cells[-1].strip() for cells in rows}


def test_every_target_met_at_its_bound():
    # late 60 against a floor of mean 50 (40 before, 60 after) is exactly 1.2 x
    met = _met(run_all.headline(_run({"separate": 60, "composed": 60}, 40, 60, p99_us=250,
                                     offline_factor=100.0, study_s=60.0), {}))
    assert len(met) == 12 and set(met.values()) == {"yes"}, met


@pytest.mark.parametrize("change,target,missed", [
    ({"late": {"separate": 61, "composed": 10}},
     "realtime late / floor (separate, SCHED_FIFO 10, recording)", 1),
    ({"p99_us": 252}, "realtime p99 state-to-command (composed, SCHED_FIFO 10)", 2),
    ({"lockstep": {"separate": 3000.0, "composed": 4999.0}},
     "lockstep with recording (composed)", 1),
    ({"lockstep": {"separate": 2999.0, "composed": 6000.0}},
     "lockstep with recording (separate)", 1),
    ({"completed": 4}, "robustness: paper_case2 beside a CPU hog (composed)", 4),
    ({"offline_factor": 99.0}, "offline: one run of paper_case1, real-time factor (median)", 1),
    ({"study_s": 60.5}, "study: parameter sets x iterations on 2 workers, wall", 1),
])
def test_a_target_just_missed_is_not_met(change, target, missed):
    """Only the changed figure's rows (every host or case it applies to) turn to 'no'."""
    values = {"late": {"separate": 60, "composed": 60}, **change}
    late = values.pop("late")
    met = _met(run_all.headline(_run(late, 50, 50, **values), {}))
    assert met[target] == "no", met
    assert sum(v == "no" for v in met.values()) == missed, met


def test_the_realtime_ratio_is_against_the_mean_floor_of_the_same_run():
    section = run_all.headline(_run({"separate": 30, "composed": 300}, 10, 30), {})
    row = next(line for line in section.table.splitlines()
               if "realtime late / floor (composed" in line)
    assert "300 late / 20 floor = 15.00 x" in row and row.rstrip("| ").endswith("no")


def test_a_run_smaller_than_a_target_judges_nothing():
    small = _run({"separate": 0, "composed": 0}, 0, 0, runs=1, completed=1, study_sets=81)
    met = _met(run_all.headline(small, {}))
    assert met["robustness: paper_case1 beside a CPU hog (separate)"] == "n/a"
    assert met["study: parameter sets x iterations on 2 workers, wall"] == "n/a"
    # a floor of no late ticks and a trial of none: the ratio is 1, within the target
    assert met["realtime late / floor (separate, SCHED_FIFO 10, recording)"] == "yes"
    quick = _met(run_all.headline(_run({"separate": 60, "composed": 60}, 50, 50), {},
                                  quick=True))
    assert set(quick.values()) == {"n/a"}


def test_a_missing_part_is_n_a_and_a_before_column_appears_with_before():
    after = _run({"separate": 60, "composed": 60}, 50, 50)
    del after["lockstep"]
    section = run_all.headline(after, {"offline": after["offline"]})
    assert section.table.splitlines()[0].split("|")[3].strip() == "before"
    met = _met(section)
    assert met["lockstep with recording (composed)"] == "n/a"
    assert met["offline: one run of paper_case1, real-time factor (median)"] == "yes"
