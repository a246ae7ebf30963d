"""Offline closed-loop simulation: the same law object and plant as the nodes.

Sampled at the scenario's rate (1 kHz) with zero-order hold, under the
alignment condition: iteration i starts where iteration i-1 ended (no reset).
If the plant does not start on the reference orbit, a lead-in (the law's
``alignment_step``: nothing learned) brings it there first; those samples are
kept apart from the learning iterations.  The law is the one the scenario's
``controller.law`` names (:func:`pm_ilc_controller.baselines.make_law`): the
paper's BLF-ILC by default, or a baseline.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from pm_description.numerics import ARRAY, SCALAR
from pm_description.plant import PlantSimulator
from pm_description.scenario import ControllerSettings, Scenario
from pm_description.trajectory import PeriodicReference

from .baselines import make_law
from .buffers import LearningBuffers
from .law import check_preconditions

__all__ = ["TrialRecord", "simulate", "RECORDED_SIGNALS"]

#: Signals recorded at every sample, each an array (iterations, N) [+ batch].
RECORDED_SIGNALS = ("x1", "x2", "x1r", "x2r", "u", "u_ilc", "u_r", "e1", "e2", "gamma2",
                    "sigma", "theta_hat_1", "theta_hat_2", "margin_e1", "margin_gamma2",
                    "barrier_reached", "barrier_clamped")
_BOOLEAN_SIGNALS = ("barrier_reached", "barrier_clamped")


@dataclass
class TrialRecord:
    """Every sample of a trial: ``signals[name][i, k]`` for iteration i+1, sample k."""

    scenario: Scenario
    settings: ControllerSettings
    reference: PeriodicReference
    signals: dict[str, np.ndarray]
    lead_in: dict[str, np.ndarray] = field(default_factory=dict)
    buffers: LearningBuffers | None = None
    wall_time: float = 0.0

    @property
    def iterations(self) -> int:
        return int(self.signals["x1"].shape[0])

    @property
    def samples(self) -> int:
        return int(self.signals["x1"].shape[1])

    @property
    def dt(self) -> float:
        return self.reference.dt


def simulate(scenario: Scenario, iterations: int, settings: ControllerSettings | None = None,
             batch_shape: tuple[int, ...] = (),
             progress: Callable[[int, dict[str, np.ndarray]], None] | None = None,
             initial_buffers: LearningBuffers | None = None,
             check: bool = True) -> TrialRecord:
    """Run ``iterations`` learning iterations of ``scenario`` offline.

    ``settings`` overrides the scenario's controller settings (arrays of shape
    ``batch_shape`` run a batch of parameter sets at once).  ``progress`` is
    called after each iteration with its index (1-based) and its signals.
    """
    if int(iterations) != iterations or iterations < 1:
        raise ValueError(f"iterations = {iterations!r} must be a whole number >= 1")
    settings = settings if settings is not None else scenario.controller()
    reference = scenario.reference()
    plant = scenario.plant()
    lead = scenario.lead_in(reference)
    x1_0, x2_0 = scenario.initial_state(reference)
    if check:
        check_preconditions(settings, reference, scenario.position_limit,
                            scenario.velocity_limit, plant,
                            initial_state=None if lead is not None else (x1_0, x2_0),
                            sample_period=reference.dt)
    n = reference.samples
    law = make_law(settings, n, batch_shape, initial_buffers=initial_buffers)
    if batch_shape:
        x1_0 = np.full(batch_shape, x1_0)
        x2_0 = np.full(batch_shape, x2_0)
    sim = PlantSimulator(plant, reference.dt, x1_0, x2_0, substeps=scenario.substeps)
    noise = scenario.noise().source(batch_shape)
    # The plant receives what crossed the interface: (P0 + u) * 1000 Pa, within the valve's
    # range, back in kPa -- bit for bit what the simulator node applies.
    valve = scenario.valve()
    valve_ops = SCALAR if batch_shape == () else ARRAY

    def through_valve(u: Any) -> Any:
        return valve.command_through_valve(u, valve_ops)
    started = time.perf_counter()

    def run_phase(x1r: np.ndarray, x2r: np.ndarray, x2r_dot: np.ndarray, learning: bool,
                  store: dict[str, np.ndarray], row: int) -> None:
        step = law.step if learning else None
        align = law.alignment_step
        x1r_l, x2r_l, acc_l = x1r.tolist(), x2r.tolist(), x2r_dot.tolist()
        cols = [(store[name], name) for name in RECORDED_SIGNALS
                if name not in ("x1", "x2", "x1r", "x2r")]
        sx1, sx2, sx1r, sx2r = store["x1"], store["x2"], store["x1r"], store["x2r"]
        for k in range(len(x1r_l)):
            n1, n2 = noise()
            y1 = sim.x1 + n1
            y2 = sim.x2 + n2
            if step is not None:
                out = step(k, y1, y2, x1r_l[k], x2r_l[k], acc_l[k])
            else:
                out = align(y1, y2, x1r_l[k], x2r_l[k], acc_l[k])
            sx1[row, k] = sim.x1
            sx2[row, k] = sim.x2
            sx1r[row, k] = x1r_l[k]
            sx2r[row, k] = x2r_l[k]
            for arr, name in cols:
                arr[row, k] = getattr(out, name)
            sim.step(through_valve(out.u))

    lead_store: dict[str, np.ndarray] = {}
    if lead is not None:
        m = lead.samples
        lead_store = {name: np.zeros((1, m) + batch_shape, dtype=bool if name in
                                     _BOOLEAN_SIGNALS else float) for name in RECORDED_SIGNALS}
        run_phase(lead.x1, lead.x2, lead.x2_dot, False, lead_store, 0)
        lead_store = {k: v[0] for k, v in lead_store.items()}

    signals = {name: np.zeros((iterations, n) + batch_shape,
                              dtype=bool if name in _BOOLEAN_SIGNALS else float)
               for name in RECORDED_SIGNALS}
    for i in range(iterations):
        law.start_iteration()
        run_phase(reference.x1, reference.x2, reference.x2_dot, True, signals, i)
        law.finish_iteration()
        if progress is not None:
            progress(i + 1, {name: arr[i] for name, arr in signals.items()})
    wall = time.perf_counter() - started
    buffers = law.finished.with_scenario(scenario.to_yaml())
    return TrialRecord(scenario, settings, reference, signals, lead_store, buffers, wall)
