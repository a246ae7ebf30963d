"""Figures read at a glance: integer iteration ticks, log |e1|, legends off the barriers, marks."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pm_ilc_tools import figures
from pm_ilc_tools.compare_cli import draw_comparison, run_offline, violating_iterations
from pm_ilc_tools.energy import trial_energy
from pm_description.scenario import load_scenario, paper_scenario_path
from pm_ilc_controller.simulation import simulate


def _legends_clear_of_axes(fig) -> None:
    renderer = fig.canvas.get_renderer()
    for ax in fig.axes:
        legend = ax.get_legend()
        if legend is None:
            continue
        box, area = legend.get_window_extent(renderer), ax.get_window_extent(renderer)
        assert box.x0 >= area.x1, f"legend of {ax.get_title()!r} lies on the axes"


def _iteration_ticks_are_integers(ax) -> None:
    ticks = [t for t in ax.get_xticks() if ax.get_xlim()[0] <= t <= ax.get_xlim()[1]]
    assert ticks and all(float(t).is_integer() for t in ticks), ticks


def _series(count=8):
    it = np.arange(1, count + 1)
    return {"a": {"iteration": it, "rms_e1": 1e-4 / it, "max_e1": 2e-4 / it}}


def test_convergence_ticks_are_whole_iterations_and_the_legend_is_off_the_axes(drawn):
    figures.convergence(_series(), Path("x.png"))
    (fig,) = drawn
    _iteration_ticks_are_integers(fig.axes[0])
    _legends_clear_of_axes(fig)


def test_violations_are_marked_at_their_iterations(drawn):
    figures.convergence(_series(), Path("x.png"), columns=("rms_e1",),
                        marks={"a": {"constraint": [2, 5], "barrier": [7]}})
    ax = drawn[0].axes[0]
    points = {tuple(c.get_offsets()[:, 0].tolist()) for c in ax.collections}
    assert points == {(2.0, 5.0), (7.0,)}
    labels = ax.get_legend_handles_labels()[1]
    assert figures.VIOLATION_MARKS["constraint"][0] in labels


def test_the_errors_figure_has_a_log_e1_panel_and_its_legends_clear_the_barriers(drawn):
    t = np.arange(100) * 0.01
    e1 = np.outer(np.logspace(-3, -6, 20), np.sin(2 * np.pi * t) + 1.5)
    figures.error_profiles(t, e1, e1, e1, 0.0048, 0.006, Path("x.png"), "test")
    (fig,) = drawn
    scales = [ax.get_yscale() for ax in fig.axes]
    assert scales == ["linear", "log", "linear"]
    # on the log panel the last iteration is not squashed onto the first
    lines = fig.axes[1].get_lines()
    assert lines[0].get_ydata().min() / lines[-2].get_ydata().max() > 100
    _legends_clear_of_axes(fig)


def test_the_comparison_tells_the_coinciding_baselines_apart_and_marks_their_violations(
        drawn):
    scenarios = [load_scenario(paper_scenario_path(c)) for c in ("paper_case1", "paper_case2")]
    results = run_offline(scenarios, ["blf_ilc", "p_ilc"], 3, log=None)
    draw_comparison(results, Path("x.png"))
    ax = drawn[0].axes[0]
    lines = {line.get_label(): line for line in ax.get_lines()}
    twin = [name for name in lines if "identical to paper_case1" in name]
    assert twin == ["paper_case2, P-type ILC (identical to paper_case1): RMS $e_1$"]
    first = lines["paper_case1, P-type ILC: RMS $e_1$"]
    assert lines[twin[0]].get_markerfacecolor() == "none" != first.get_markerfacecolor()
    assert lines[twin[0]].get_markersize() > first.get_markersize()
    p_type = next(r for r in results if r.law == "p_ilc")
    violated = violating_iterations(p_type.rows)["constraint"]
    assert violated, "the P-type baseline violates the constraints in these runs"
    marked = sorted(x for c in ax.collections for x in c.get_offsets()[:, 0].tolist())
    assert set(violated) <= set(marked)
    blf = next(r for r in results if r.law == "blf_ilc")
    assert violating_iterations(blf.rows) == {"constraint": [], "barrier": []}
    _iteration_ticks_are_integers(ax)
    _legends_clear_of_axes(drawn[0])


def test_the_energy_figure_draws_e_and_the_bound_of_26(drawn):
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    record = simulate(scenario, 4)
    energy = trial_energy(scenario, range(1, 5), record.signals)
    figures.energy({"case1": energy}, Path("x.png"))
    (fig,) = drawn
    top, bottom = fig.axes
    total = next(line for line in top.get_lines() if line.get_label() == "$E_i(T)$")
    np.testing.assert_array_equal(total.get_ydata(), energy.total)
    bound = next(line for line in bottom.get_lines() if "bound of (26)" in line.get_label())
    np.testing.assert_array_equal(bound.get_ydata(), -energy.dissipation[1:])
    _iteration_ticks_are_integers(bottom)
    _legends_clear_of_axes(fig)


def test_the_energy_change_panel_keeps_every_point_inside_its_frame(drawn):
    """On the symlog axis of (b) the extreme points are not cut by the frame."""
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    record = simulate(scenario, 4)
    energy = trial_energy(scenario, range(1, 5), record.signals)
    figures.energy({"case1": energy}, Path("x.png"))
    (fig,) = drawn
    bottom = fig.axes[1]
    points = np.concatenate([line.get_ydata() for line in bottom.get_lines()
                             if len(line.get_xdata()) > 2])
    points = points[np.isfinite(points)]
    assert points.size >= 6
    # where each point is, as a share of the panel's height (0: bottom frame, 1: top)
    shown = bottom.transLimits.transform(
        np.column_stack([np.full(points.size, 2.0), bottom.transScale.transform(
            np.column_stack([np.zeros(points.size), points]))[:, 1]]))[:, 1]
    assert shown.min() >= 0.04 and shown.max() <= 0.96, shown


def test_the_energy_figure_of_a_single_iteration_has_no_change_to_draw(drawn):
    """One iteration (a bag cut in the second): panel (b) is empty, and drawn."""
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    energy = trial_energy(scenario, range(1, 2), simulate(scenario, 1).signals)
    figures.energy({"case1": energy}, Path("x.png"))
    (fig,) = drawn
    low, high = fig.axes[1].get_ylim()
    assert np.isfinite(low) and np.isfinite(high) and low < 0.0 < high
