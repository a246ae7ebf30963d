"""A closed loop of the controller's supervisor and the plant model, sample by sample.

Used by tests/pure/test_hold.py and bench/hold.py: every latched fault kind provoked
on the simulated benchmark plant (paper case 1), then the hold, a reset, learning.
No ROS; time is a fake monotonic clock.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pm_description import interface as api
from pm_description.plant import PlantSimulator
from pm_description.scenario import load_scenario, paper_scenario_path
from pm_ilc_controller.safety import SafetyConfig, safety_parameters
from pm_ilc_controller.supervisor import ControllerSupervisor, IterationSummary

__all__ = ["SCENARIO", "REFERENCE", "N", "DT", "P0", "LIMIT1", "LIMIT2", "FAULTS",
           "ClosedLoop", "provoke", "reset_and_learn"]

SCENARIO = load_scenario(paper_scenario_path("paper_case1"))
REFERENCE = SCENARIO.reference()
N = REFERENCE.samples
DT = REFERENCE.dt
DT_NS = api.sample_period_ns(SCENARIO.sample_rate)
P0 = SCENARIO.nominal_pressure
LIMIT1, LIMIT2 = SCENARIO.position_limit, SCENARIO.velocity_limit


class Log:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def info(self, message: str) -> None:
        self.lines.append(message)

    warning = error = info


class ClosedLoop:
    """The supervisor answering the plant model, sample by sample, on a fake clock."""

    def __init__(self, scenario: Any = SCENARIO, velocity_measured: bool = True,
                 **safety: Any) -> None:
        """``velocity_measured = False``: a length-only rig, whose velocity field is 0."""
        self.velocity_measured = velocity_measured
        values = {name: default for name, default, _ in safety_parameters(scenario)}
        values.update({name.replace("__", "."): v for name, v in safety.items()})
        self.log = Log()
        self.summaries: list[IterationSummary] = []
        self.sup = ControllerSupervisor(scenario, SafetyConfig.from_values(scenario, values),
                                        self.log, lambda: None, self.summaries.append)
        reference = scenario.reference()
        self.sup.set_reference(None, reference, 0, DT_NS)
        self.sup.start()
        self.valve = scenario.valve()
        self.sim = PlantSimulator(scenario.plant(), DT, float(reference.x1[0]),
                                  float(reference.x2[0]))
        self.n = 0
        self.now = 10**9
        self.trace: list[tuple[int, str, float, float, float, float]] = []

    def run(self, samples: int, disturbance_kpa: float = 0.0) -> None:
        """Run ``samples`` samples; ``disturbance_kpa`` is added to what the plant receives.

        It is added after the valve: an external load, not a command; it ends once a
        fault has latched (the 500 kPa one is beyond what any valve command can counter).
        """
        for _ in range(samples):
            x1, x2 = self.sim.x1, self.sim.x2 if self.velocity_measured else 0.0
            self.now += DT_NS
            pressure = self.sup.on_state(self.n * DT_NS, x1, x2, self.now)
            assert pressure is not None
            if self.sup.iteration_complete:
                self.sup.close_iteration()
            self.trace.append((self.n, self.sup.mode, self.sim.x1, self.sim.x2, pressure,
                               self.sup.law_values[0] if self.sup.law_sample_ready else -1.0))
            push = disturbance_kpa if self.sup.mode != "fault" else 0.0   # ends at the fault
            self.sim.step(self.valve.applied_command(pressure) + push)
            self.n += 1

    def run_until_fault(self, max_samples: int, disturbance_kpa: float) -> int:
        for _ in range(max_samples):
            self.run(1, disturbance_kpa)
            if self.sup.mode == "fault":
                return self.n
        raise AssertionError(f"no fault within {max_samples} samples")

    def since(self, n: int) -> np.ndarray:
        return np.array([row[2:] for row in self.trace if row[0] >= n])


def provoke(kind: str, hold_mode: str = "regulate") -> tuple[ClosedLoop, int]:
    """Run 1.5 iterations, provoke a fault of ``kind``; return the loop and its fault sample.

    The disturbance is an external load on the muscle, as a pressure equivalent added to
    what the plant receives (after the valve): 25 kPa latches a barrier fault; with the
    barrier (and valve range) faults off it takes 500 kPa (more than the valve can
    counter) to reach a constraint, and a valve of P0 +- 25 kPa is left by the law
    countering 25 kPa.
    """
    scenario = SCENARIO
    if kind == "valve_range":
        scenario = SCENARIO.with_values(valve__min_pressure=P0 - 25000.0,
                                        valve__max_pressure=P0 + 25000.0)
    loop = ClosedLoop(scenario, hold__mode=hold_mode, faults__barrier=(kind == "barrier"),
                      faults__valve_range=(kind != "constraint"))
    loop.run(N + N // 2)
    assert loop.sup.mode == "running"
    if kind == "plant":
        loop.run(100, 25.0)                        # the muscle pushed off its orbit
        loop.sup.on_plant_status([(api.PLANT_FAULT_LEVEL, "valve overheated")], loop.now)
        assert loop.sup.mode == "fault"
        return loop, loop.n
    return loop, loop.run_until_fault(N, 500.0 if kind == "constraint" else 25.0)


FAULTS = ("constraint", "barrier", "valve_range", "plant")


def reset_and_learn(loop: ClosedLoop, kind: str, hold_s: float = 1.2,
                    after: int = 3 * N) -> tuple[bool, str, int, int | None]:
    """Hold ``hold_s``, reset, run ``after`` samples.

    Returns (accepted, message, reset sample, first learning sample or None).
    """
    if kind == "plant":
        loop.sup.on_plant_status([(0, "ok")], loop.now)
    loop.run(int(hold_s * N))
    accepted, message = loop.sup.reset_fault(loop.now)
    reset_at = loop.n
    loop.run(after)
    learning = [row[0] for row in loop.trace
                if row[0] >= reset_at and row[1] == "running" and row[5] >= 1.0]
    return accepted, message, reset_at, (learning[0] if learning else None)
