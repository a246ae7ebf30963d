"""pm_ilc_sweep: grids parsed and refused with reasons; each set equals its own single run."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from pm_description.scenario import load_scenario, paper_scenario_path
from pm_ilc_tools import sweep_cli
from pm_ilc_controller.law import settings_from_arrays
from pm_ilc_controller.simulation import simulate
from pm_ilc_tools.sweep_cli import SweepError, parse_axis, run_sweep


def test_axes_parse_ranges_lists_and_parameter_names():
    axis = parse_axis("k2=30:70:5")
    assert axis.name == "k2" and axis.values == (30.0, 40.0, 50.0, 60.0, 70.0)
    assert parse_axis("gains.k1=5,8,10").values == (5.0, 8.0, 10.0)
    assert parse_axis("bounds.kb2=0.006").name == "kb2"


@pytest.mark.parametrize("text, words", [
    ("k9=1:2:3", "unknown setting 'k9'"),
    ("theta_bound=1,2", "unknown setting"),
    ("law=1,2", "unknown setting"),
    ("k2", "expected NAME="),
    ("k2=", "expected NAME="),
    ("k2=1:2", "START:STOP:COUNT"),
    ("k2=1:2:0", "COUNT = 0"),
    ("k2=a,b", "not numbers"),
    ("k2=1,nan", "finite"),
    ("k2=1,1", "repeated"),
])
def test_bad_axes_are_refused_with_the_reason(text, words):
    with pytest.raises(SweepError, match=words):
        parse_axis(text)


def test_a_grid_breaking_a_precondition_names_the_grid_point():
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    with pytest.raises(SweepError, match=r"grid point k2 = -5"):
        run_sweep(scenario, [parse_axis("k2=-5,5")], 1, log=None)
    with pytest.raises(SweepError, match=r"Remark 2.*grid point k1 = 15"):
        run_sweep(scenario, [parse_axis("k1=10,15")], 1, log=None)
    with pytest.raises(SweepError, match="each setting once"):
        run_sweep(scenario, [parse_axis("k2=1,2"), parse_axis("gains.k2=3")], 1, log=None)


def test_each_set_of_the_sweep_is_its_own_run():
    """The table's numbers are those of the set simulated alone (one law, two backends)."""
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    axes = [parse_axis("k2=30,60"), parse_axis("k1=6,10")]
    rows, _wall = run_sweep(scenario, axes, 2, log=None)
    assert [(r["k2"], r["k1"]) for r in rows] == [(30, 6), (30, 10), (60, 6), (60, 10)]
    base = scenario.controller()
    for row in rows:
        alone = simulate(scenario, 2, settings=settings_from_arrays(
            base, k2=[row["k2"]], k1=[row["k1"]]), batch_shape=(1,))
        e1 = alone.signals["e1"][..., 0]
        gamma2 = alone.signals["gamma2"][..., 0]
        np.testing.assert_allclose(row["final_rms_e1"], np.sqrt(np.mean(e1[-1] ** 2)),
                                   rtol=1e-12)
        np.testing.assert_allclose(row["margin_gamma2"],
                                   1 - np.max(np.abs(gamma2)) / base.kb2, rtol=1e-12)
        np.testing.assert_allclose(row["margin_e1"], 1 - np.max(np.abs(e1)) / base.kb1,
                                   rtol=1e-12)
        assert row["min_margin"] == min(row["margin_e1"], row["margin_gamma2"])
        assert row["barrier_samples"] == int(np.sum(alone.signals["barrier_reached"]))


def test_keep_signals_false_keeps_the_last_iteration_only():
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    full = simulate(scenario, 2)
    last = simulate(scenario, 2, keep_signals=False)
    assert last.signals["u"].shape == (1, full.samples)
    np.testing.assert_array_equal(last.signals["u"][0], full.signals["u"][1])


def test_the_command_prints_a_table_and_writes_csv_and_plot(tmp_path, capsys):
    code = sweep_cli.main(["--grid", "k2=30:70:3", "--grid", "k1=6,10", "--iterations", "2",
                           "--out", str(tmp_path)])
    assert code == 0
    captured = capsys.readouterr()
    assert "final rms e1" in captured.out and "min margin" in captured.out
    assert "iteration   2/2" in captured.err  # progress
    rows = list(csv.DictReader((tmp_path / "sweep.csv").open()))
    assert len(rows) == 6 and {"k2", "k1", "final_rms_e1", "min_margin"} <= set(rows[0])
    assert (tmp_path / "sweep.png").stat().st_size > 10_000
    code = sweep_cli.main(["--grid", "kb2=0.004:0.006:3", "--iterations", "1", "--quiet",
                           "--out", str(tmp_path / "one")])
    assert code == 0 and (tmp_path / "one" / "sweep.png").is_file()


@pytest.mark.parametrize("argv, words", [
    ([], "give one or two --grid"),
    (["--grid", "k1=6,8", "--grid", "k2=30,40", "--grid", "p=90,100"], "one or two"),
    (["--grid", "k2=1:2:200", "--max-sets", "100"], "more than --max-sets 100"),
    (["--grid", "k2=30,40", "--iterations", "0"], "--iterations 0"),
])
def test_the_command_refuses_bad_grids_with_exit_code_2(argv, words, capsys):
    assert sweep_cli.main(argv) == 2
    assert words in capsys.readouterr().err
