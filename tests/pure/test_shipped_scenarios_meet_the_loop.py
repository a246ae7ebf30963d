"""Every shipped scenario through the hardened start of the controller (issue 13).

The loop's supervisor now judges the latched reference before it uses it
(``offer_reference``: inside the constraints, on the node's sample period, not far
ahead of the newest stamp) and the controller declares its safety settings; issue 12
shipped new scenarios (the physical plant, the length-only sensor) and settings (the
hold, the Q-filter, the initial learned input, the estimator).  An honest reference must
never be refused: each shipped scenario's own reference and lead-in, as pm_reference
sends them, is taken, in both clock modes, and its first samples are answered by the law.
"""

from __future__ import annotations

import pytest

from pm_description import interface as api
from pm_description.scenario import load_scenario, paper_scenario_path
from pm_ilc_controller.safety import SafetyConfig, safety_parameters
from pm_ilc_controller.supervisor import ControllerSupervisor

from support.hold_loop import Log

#: every scenario shipped in pm_description/config
CONFIG = sorted((p.stem, p) for p in paper_scenario_path("paper_case1").parent.glob("*.yaml"))


@pytest.mark.parametrize("clock_mode", ["realtime", "lockstep"])
@pytest.mark.parametrize("name, path", CONFIG, ids=[name for name, _ in CONFIG])
def test_the_scenario_s_own_reference_is_taken_and_the_law_answers(name, path, clock_mode):
    scenario = load_scenario(path)
    values = {n: default for n, default, _ in safety_parameters(scenario)}
    values["clock_mode"] = clock_mode
    log = Log()
    sup = ControllerSupervisor(scenario, SafetyConfig.from_values(scenario, values), log,
                               lambda: None, lambda summary: None)
    reference = scenario.reference()
    lead = scenario.lead_in(reference)
    dt_ns = api.sample_period_ns(scenario.sample_rate)
    lead_samples = lead.samples if lead is not None else 0
    t0_ns = lead_samples * dt_ns            # pm_reference: the lead-in from the first sample 0
    assert sup.offer_reference((lead, reference, t0_ns, dt_ns), 0, 0), log.lines
    assert sup.references_refused == 0 and sup.has_reference
    sup.start()
    x1, x2 = scenario.initial_state(reference)
    now = 10**9
    for n in range(5):
        now += dt_ns
        pressure = sup.on_state(n * dt_ns, x1, x2, now)
        assert pressure is not None and sup.law_sample_ready, (n, log.lines)
        low, high = scenario.valve().min_pressure, scenario.valve().max_pressure
        assert low <= pressure <= high
    assert sup.mode == "running", sup.reason
