"""Analysing a recorded trial without a ROS graph: labels, refusals, the docs' table.

The checks on a real recorded trial are in tests/ros/test_analysis_trial.py.
"""

from __future__ import annotations

import csv
import struct
from pathlib import Path

import pytest

from pm_description import interface as api
from pm_description.scenario import load_scenario, paper_scenario_path
from pm_ilc_tools.analysis import (SCENARIO_METADATA, SIGNAL_OF_LABEL, TRIAL_METADATA,
                                   BagAnalysisError, load_trial)
from pm_ilc_controller.metrics import COLUMNS, Limits, trial_table
from pm_bag import Rosbag2Writer
from pm_ilc_controller.simulation import simulate
from support.analysis import assert_rows_close, run_cli

ITERATIONS = 3
TRIAL = "lockstep3"
FIGURES = ("fig_errors.png", "fig_control_first.png", "fig_control_last.png", "fig_states.png",
           "fig_energy.png")
ROOT = Path(__file__).resolve().parents[2]


# --- pure checks ----------------------------------------------------------------------------

def test_every_controller_state_label_is_read_by_name():
    labels = {label for label, *_ in api.CONTROLLER_STATE_FIELDS}
    assert set(SIGNAL_OF_LABEL) | {"iteration", "sample"} == labels


def test_metadata_record_names_are_the_recorders():
    recorder = pytest.importorskip("pm_bag.recorder_node")
    assert (SCENARIO_METADATA, TRIAL_METADATA) == (recorder.SCENARIO_METADATA,
                                                   recorder.TRIAL_METADATA)


def test_paths_that_are_no_bag_are_refused_with_exit_code_2(tmp_path, capsys):
    text_file = tmp_path / "notes.txt"
    text_file.write_text("not a bag at all\n")
    empty = tmp_path / "empty"
    empty.mkdir()
    for path, words in ((tmp_path / "missing", "no such file"), (text_file, "not an MCAP"),
                        (empty, "not a bag")):
        code, out, err = run_cli(capsys, path, "--out", tmp_path / "out")
        assert code == 2, err
        assert str(path) in err and words in err, err
        assert "nothing to analyse" in err


def test_a_foreign_bag_is_refused_naming_what_it_lacks(tmp_path, capsys):
    data = "hello".encode() + b"\0"
    cdr = b"\x00\x01\x00\x00" + struct.pack("<I", len(data)) + data
    with Rosbag2Writer(tmp_path / "foreign", close_at_exit=False) as writer:
        channel = writer.add_topic("/chatter", "std_msgs/msg/String",
                                   message_definition_text="string data", type_hash="")
        writer.write_channel(channel, cdr, 1_000_000_000)
    with pytest.raises(BagAnalysisError) as caught:
        load_trial(tmp_path / "foreign")
    message = str(caught.value)
    for missing in (SCENARIO_METADATA, "/controller_state", "/joint_states", "/reference"):
        assert missing in message, message
    assert "/chatter (std_msgs/msg/String, 1)" in message
    code, _, err = run_cli(capsys, tmp_path / "foreign", "--out", tmp_path / "out")
    assert code == 2 and "not a pm-ilc trial bag" in err


def test_docs_analysis_table_is_the_offline_table_of_its_scenario():
    """docs/analysis/iterations.csv is the offline run's table.

    The file is ``pm_ilc_analyze bags/example --out docs/analysis`` on a 20-iteration
    lockstep bag of paper_case1.
    """
    rows = list(csv.DictReader((ROOT / "docs" / "analysis" / "iterations.csv").open()))
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    settings = scenario.controller()
    fresh = trial_table(simulate(scenario, len(rows)).signals,
                        Limits(settings.kb1, settings.kb2, scenario.position_limit,
                               scenario.velocity_limit))
    header = {name: f"{name}_{unit.replace('/', 'p')}" if unit else name
              for name, _, unit, _ in COLUMNS}
    # Every column is the offline run's, rms_e1_true too: the bag's plant was pm_sim without
    # noise, so its joint_states are the true state.
    assert set(header.values()) <= set(rows[0])
    compared = [name for name, *_ in COLUMNS]
    stored = [{name: float(row[header[name]]) for name in compared} for row in rows]
    for row in stored:
        row["iteration"] = int(row["iteration"])
    assert len(rows) == 20
    assert_rows_close(stored, fresh, columns=compared[1:])
    # and the count column: no sample reached a barrier, as offline
    assert [int(row["barrier_samples"]) for row in rows] == [r["barrier_samples"] for r in fresh]


# --- barrier_samples from a bag: the clamp, as the node and the offline run count it ---------

def _clamped_case() -> tuple:
    """paper_case2 at a clamp below its first excursion: clamped samples, none past kb2."""
    scenario = load_scenario(paper_scenario_path("paper_case2")).with_values(
        barrier__clamp_ratio=0.95)
    offline = simulate(scenario, 2)
    s = scenario.controller()
    limits = Limits(float(s.kb1), float(s.kb2), scenario.position_limit,
                    scenario.velocity_limit)
    return scenario, offline, [row["barrier_samples"] for row in trial_table(offline.signals,
                                                                             limits)]


def test_a_bag_s_barrier_samples_count_the_clamp_as_the_offline_run_does(tmp_path: Path):
    from support.offline_bag import write_offline_bag

    scenario, offline, expected = _clamped_case()
    assert expected[0] > 0 and not offline.signals["barrier_reached"].any()
    trial = load_trial(write_offline_bag(tmp_path / "clamped", scenario, 2))
    assert [row["barrier_samples"] for row in trial.table()] == expected
    assert not any("barrier_clamped" in note for note in trial.notes)


def test_a_bag_recorded_before_the_clamp_label_counts_past_the_barrier_and_says_so(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    from support.offline_bag import write_offline_bag

    scenario, _offline, expected = _clamped_case()
    old_layout = tuple(f for f in api.CONTROLLER_STATE_FIELDS if f[0] != "barrier_clamped")
    monkeypatch.setattr(api, "CONTROLLER_STATE_FIELDS", old_layout)
    bag = write_offline_bag(tmp_path / "old", scenario, 2)
    monkeypatch.undo()
    trial = load_trial(bag)
    assert [row["barrier_samples"] for row in trial.table()] == [0, 0] != expected
    assert any("no barrier_clamped label" in note for note in trial.notes), trial.notes
    assert not any("lacks the labels" in note for note in trial.notes), trial.notes


def test_a_summary_that_disagrees_with_the_bag_s_samples_fails_the_analysis(tmp_path: Path,
                                                                            capsys):
    """The controller's iteration_summary against the table of the same samples."""
    from support.offline_bag import write_offline_bag

    scenario = load_scenario(paper_scenario_path("paper_case1"))
    s = scenario.controller()
    rows = trial_table(simulate(scenario, 2).signals, Limits(
        float(s.kb1), float(s.kb2), scenario.position_limit, scenario.velocity_limit))
    agreeing = write_offline_bag(tmp_path / "agreeing", scenario, 2, summaries=rows)
    code, out, err = run_cli(capsys, agreeing, "--no-figures", "--no-report",
                             "--out", tmp_path / "a")
    assert code == 0 and "iteration_summary agrees on 2 iterations" in out, err
    wrong = [dict(rows[0]), {**rows[1], "rms_e1": rows[1]["rms_e1"] * 1.75}]
    disagreeing = write_offline_bag(tmp_path / "wrong", scenario, 2, summaries=wrong)
    code, out, err = run_cli(capsys, disagreeing, "--no-figures", "--no-report",
                             "--out", tmp_path / "b")
    assert code == 1, out + err
    assert "iteration_summary agrees" not in out
    assert "iteration_summary disagrees with the bag's samples: a relative difference of " \
           "4.3e-01 over 2 iterations" in err
