"""Scenarios the tests build from the shipped paper cases."""

from __future__ import annotations

from pm_description.scenario import Scenario, load_scenario, paper_scenario_path


def case(name: str = "paper_case1", **values) -> Scenario:
    """Return a shipped paper case with some parameters overridden (``section.name=value``)."""
    return load_scenario(paper_scenario_path(name)).with_values(**values)
