"""The composed loop host (pm_bringup.loop_host, ``pm_bringup --host composed``).

* A lockstep trial with the simulator and the controller in one process gives
  the commands, states and law internals of the offline run to 1e-9 and the
  separate-process trial's commands exactly, with every contract topic
  recorded (the recorder sees the same contract), and no command taken twice
  (the own controller's DDS copy is dropped: no stale command at the plant).
* realtime, with the simulator and with the rig driver (and the board emulator),
  the controller takes over at the first sample;
* bring-up gives the composed rig driver its params files, the loop host
  refuses a plant it does not know.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pm_description import interface as api
from pm_ros_common.stamps import stamp_ns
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
        out[host] = (decode(bags / f"host_{host}"), proc, bags / f"host_{host}")
    return out


def test_a_composed_lockstep_trial_is_the_offline_run(trials):
    topics, _proc, _bag = trials["composed"]
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    offline = simulate(scenario, ITERATIONS)
    check_against_offline(topics, offline, api.sample_period_ns(scenario.sample_rate),
                          scenario.nominal_pressure / 1000.0, 0)
    counts = _plant_counts(topics)
    assert counts["trial_complete"] == "true"
    for name in ("stale_commands", "foreign_commands", "malformed_commands"):
        assert counts[name] == "0", f"{name} = {counts[name]} in a composed trial"


def _since_start(topics: dict[str, list], topic: str) -> dict[int, object]:
    """Return a topic's messages by stamp less the trial's first state stamp (its epoch).

    Each trial's epoch is the wall clock at its start: the samples are compared by
    their place on the grid.
    """
    epoch = min(by_stamp(topics["/" + api.STATE.name]))
    return {t - epoch: m for t, m in by_stamp(topics["/" + topic]).items()}


def test_composed_and_separate_trials_give_the_same_commands(trials):
    composed = trials["composed"][0]
    separate = trials["separate"][0]
    for topic in (api.PRESSURE_COMMAND.name, api.STATE.name):
        a, b = _since_start(composed, topic), _since_start(separate, topic)
        assert sorted(a) == sorted(b), f"{topic}: other stamps"
    a = _since_start(composed, api.PRESSURE_COMMAND.name)
    b = _since_start(separate, api.PRESSURE_COMMAND.name)
    diff = max(abs(a[t].fluid_pressure - b[t].fluid_pressure) for t in a)
    assert diff == 0.0, f"commands differ by up to {diff} Pa"
    for topic in (api.CONTROLLER_STATE.name, api.ITERATION_SUMMARY.name, api.REFERENCE.name,
                  api.PRESSURE.name):
        assert len(composed["/" + topic]) == len(separate["/" + topic]), topic
    la = _since_start(composed, api.CONTROLLER_STATE.name)
    lb = _since_start(separate, api.CONTROLLER_STATE.name)
    assert max(np.max(np.abs(np.asarray(la[t].position) - np.asarray(lb[t].position)))
               for t in la) == 0.0


def test_a_lockstep_trial_s_stamps_and_bag_carry_the_time_it_ran(trials):
    """pm_sim's lockstep epoch is the wall clock at sample 0: the bag is not dated 1970."""
    import time
    from pm_bag import read_bag
    for host in ("composed", "separate"):
        topics, _proc, bag = trials[host]
        first = min(by_stamp(topics["/" + api.STATE.name]))
        assert abs(first - time.time_ns()) < 3600 * 10**9, (host, first)
        assert first % api.sample_period_ns(1000.0) == 0, "the epoch is on the dt grid"
        logs = [m.log_time_ns for m in read_bag(bag, log_time_order=False)]
        assert min(logs) > time.time_ns() - 3600 * 10**9, f"{host}: the bag starts {min(logs)}"


#: realtime trials here test the take-over, not learning: the latches that a late command
#: can trip on a loaded machine (test_driver says why) are off
NO_LATCHES = tuple(f"--param=pm_ilc_controller:faults.{kind}=false"
                   for kind in ("barrier", "valve_range", "constraint"))


def _first_stamps(topics: dict[str, list]) -> tuple[int, int]:
    states = sorted(by_stamp(topics["/" + api.STATE.name]))
    # (not by_stamp: a realtime controller may send a second command for the sample it
    # answered last -- its watchdog's or a fault's safe pressure -- with the same stamp)
    commands = sorted(stamp_ns(m.header.stamp) for m in topics["/" + api.PRESSURE_COMMAND.name])
    return states[0], commands[0]


@pytest.mark.parametrize("plant", ["sim", "rig"])
def test_a_composed_realtime_trial_takes_over_at_the_first_sample(tmp_path, plant):
    """The plant's gate waits for the reference and the controller; sample 0 is answered.

    In one process the reference plans the lead-in from sample 0 and hands
    reference_trajectory to the controller before it sees sample 0 (separate
    processes: the controller took over 92 to 2,628 samples later).
    """
    extra = ["--plant", "rig", "--emulate"] if plant == "rig" else []
    proc = run_bringup(tmp_path, f"rt_{plant}", "--iterations", "2", "--clock-mode", "realtime",
                       "--host", "composed", *extra, *NO_LATCHES)
    topics = decode(tmp_path / f"rt_{plant}")
    first_state, first_command = _first_stamps(topics)
    assert first_command == first_state, (
        f"the first command answers {first_command} ns, the first state was {first_state} ns "
        f"({(first_command - first_state) / 1e6:g} samples later)")
    if plant == "sim":
        assert "0 samples held before the first command" in proc.stderr, proc.stderr[-2000:]
    assert "trial complete after" in (tmp_path / f"rt_{plant}" / "logs" /
                                      "pm_loop_host.log").read_text()


def test_bringup_composes_the_rig_driver_with_its_params_files(tmp_path):
    from pm_bringup.bringup import LOOP_HOST, _plant_nodes

    import yaml

    rig_params = tmp_path / "rig.yaml"
    rig_params.write_text("pm_rig_driver:\n  ros__parameters:\n    serial:\n      baud: 115200\n")
    composed = {"pm_ilc_controller": {"trial.iterations": 5},
                "pm_reference": {"start.min_reference_subscribers": 1}}
    emulator, host = _plant_nodes("rig", tmp_path, Path("p.yaml"), {"trial.iterations": 5},
                                  "realtime", {"emulate": True, "params": rig_params}, "/t",
                                  Path("params.yaml"), composed)
    assert emulator.name == "pm_board_emulator" and host.name == LOOP_HOST
    cmd = host.command
    assert cmd[cmd.index("--plant") + 1] == "rig"
    assert cmd.index("--plant") < cmd.index("--ros-args")
    files = [cmd[i + 1] for i, c in enumerate(cmd) if c == "--params-file"]
    assert files == ["p.yaml", str(tmp_path / "rig_params.yaml"),
                     str(tmp_path / "logs" / "host_overrides.yaml")]
    assert yaml.safe_load(Path(files[2]).read_text()) == {
        "/t/pm_ilc_controller": {"ros__parameters": {"trial": {"iterations": 5}}},
        "/t/pm_reference": {"ros__parameters": {"start": {"min_reference_subscribers": 1}}},
        "/t/pm_rig_driver": {"ros__parameters": {"trial": {"iterations": 5},
                                                 "serial": {"port": str(tmp_path / "board.pty")}}}}


def test_the_loop_host_refuses_an_unknown_plant():
    proc = subprocess.run([sys.executable, "-m", "pm_bringup.loop_host", "--plant", "valve",
                           "--ros-args"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "--plant 'valve' must be one of sim, rig" in proc.stderr
