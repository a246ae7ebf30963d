"""The composed loop host (pm_bringup.loop_host, ``pm_bringup --host composed``).

* A lockstep trial with the simulator and the controller in one process gives
  the commands, states and law internals of the offline run to 1e-9 and the
  separate-process trial's commands exactly, with every contract topic
  recorded (the recorder sees the same contract), and no command taken twice
  (the own controller's DDS copy is dropped: no stale command at the plant).
* ``--host composed`` with the rig is refused with the reason, before any node starts.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from pm_description import interface as api
from pm_description.scenario import load_scenario, paper_scenario_path
from pm_ilc_controller.simulation import simulate
from support.trials import by_stamp, check_against_offline, decode, run_bringup

pytestmark = pytest.mark.ros

ITERATIONS = 3


def _plant_counts(topics: dict[str, list]) -> dict[str, str]:
    status = topics["/" + api.SIM_STATUS.name][-1].status[0]
    return {v.key: v.value for v in status.values}


@pytest.fixture(scope="module")
def trials(tmp_path_factory):
    bags = tmp_path_factory.mktemp("bags")
    out = {}
    for host in ("composed", "separate"):
        proc = run_bringup(bags, f"host_{host}", "--iterations", str(ITERATIONS),
                           "--host", host)
        out[host] = (decode(bags / f"host_{host}"), proc)
    return out


def test_a_composed_lockstep_trial_is_the_offline_run(trials):
    topics, _proc = trials["composed"]
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    offline = simulate(scenario, ITERATIONS)
    check_against_offline(topics, offline, api.sample_period_ns(scenario.sample_rate),
                          scenario.nominal_pressure / 1000.0, 0)
    counts = _plant_counts(topics)
    assert counts["trial_complete"] == "true"
    for name in ("stale_commands", "foreign_commands", "malformed_commands"):
        assert counts[name] == "0", f"{name} = {counts[name]} in a composed trial"


def test_composed_and_separate_trials_give_the_same_commands(trials):
    composed, _ = trials["composed"]
    separate, _ = trials["separate"]
    for topic in (api.PRESSURE_COMMAND.name, api.STATE.name):
        a, b = by_stamp(composed["/" + topic]), by_stamp(separate["/" + topic])
        assert sorted(a) == sorted(b), f"{topic}: other stamps"
    a = by_stamp(composed["/" + api.PRESSURE_COMMAND.name])
    b = by_stamp(separate["/" + api.PRESSURE_COMMAND.name])
    diff = max(abs(a[t].fluid_pressure - b[t].fluid_pressure) for t in a)
    assert diff == 0.0, f"commands differ by up to {diff} Pa"
    for topic in (api.CONTROLLER_STATE.name, api.ITERATION_SUMMARY.name, api.REFERENCE.name,
                  api.PRESSURE.name):
        assert len(composed["/" + topic]) == len(separate["/" + topic]), topic
    la = by_stamp(composed["/" + api.CONTROLLER_STATE.name])
    lb = by_stamp(separate["/" + api.CONTROLLER_STATE.name])
    assert max(np.max(np.abs(np.asarray(la[t].position) - np.asarray(lb[t].position)))
               for t in la) == 0.0


def test_composed_host_with_the_rig_is_refused_before_anything_starts(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "pm_bringup.bringup", "--plant", "rig",
                           "--emulate", "--host", "composed", "--bags", str(tmp_path),
                           "--trial", "rig_composed"], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "--host composed runs with --plant sim only" in proc.stderr
    assert not (tmp_path / "rig_composed").exists()
