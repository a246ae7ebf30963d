"""Offline closed-loop simulation: the same law object and plant as the nodes.

``x1``, ``x2`` are the plant's true state; the law is given them with the
scenario's sensor noise (``plant.noise.*``, drawn exactly as the simulator node
draws it) and runs its estimator on that (``estimator.*``), so its ``e1``, ``e2``,
``gamma2`` are the errors of the state it used; ``e1_true = x1 - x1r``.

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
from operator import attrgetter
from typing import Any, Callable, Sequence

import numpy as np

from pm_description.numerics import ARRAY, SCALAR
from pm_description.plant import Plant, PlantSimulator
from pm_description.scenario import ControllerSettings, Scenario
from pm_description.trajectory import PeriodicReference

from .baselines import make_law
from .buffers import LearningBuffers
from .preconditions import check_preconditions, initial_learned_input

__all__ = ["TrialRecord", "simulate", "RECORDED_SIGNALS"]

#: Signals recorded at every sample, each an array (iterations, N) [+ batch].
RECORDED_SIGNALS = ("x1", "x2", "x1r", "x2r", "e1_true", "u", "u_ilc", "u_r", "e1", "e2", "gamma2",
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
             check: bool = True, keep_signals: bool = True,
             true_plant: Plant | None = None,
             noise_seeds: Sequence[int] | None = None,
             signals: Sequence[str] | None = None) -> TrialRecord:
    """Run ``iterations`` learning iterations of ``scenario`` offline.

    ``settings`` overrides the scenario's controller settings (arrays of shape
    ``batch_shape`` run a batch of parameter sets at once).  ``progress`` is
    called after each iteration with its index (1-based) and its signals.
    ``keep_signals=False`` keeps only the last iteration's signals (the record's
    ``signals[name]`` then has one row; ``progress`` still sees every iteration):
    a large sweep needs ``N x sets`` values per signal instead of
    ``iterations x N x sets``.
    Without ``initial_buffers`` the law starts from ``learning.initial_input``
    (zero, the paper's, by default).

    ``true_plant`` is simulated instead of the scenario's plant (its coefficients
    may be arrays of ``batch_shape``: a robustness study's plant scalings); the
    precondition check and a model-based ``initial_input`` keep using the
    scenario's plant, the model the law was designed on.  ``noise_seeds`` (a
    batch only: one seed per set) gives each set its own noise generator,
    :meth:`~pm_description.plant.SensorNoise.source_per_set`, so that a set's
    noise does not depend on the batch it runs in.  ``signals`` names the
    :data:`RECORDED_SIGNALS` to record (all by default; ``x1`` always): a large
    batch that needs a few spends less time storing the rest.
    """
    if int(iterations) != iterations or iterations < 1:
        raise ValueError(f"iterations = {iterations!r} must be a whole number >= 1")
    # x1 always: the record's shape (iterations, samples) is read from it
    recorded = RECORDED_SIGNALS if signals is None else ("x1",) + tuple(
        name for name in signals if name != "x1")
    unknown = sorted(set(recorded) - set(RECORDED_SIGNALS))
    if unknown or not recorded:
        raise ValueError(f"signals = {list(recorded)!r}: each must be one of {RECORDED_SIGNALS}")
    settings = settings if settings is not None else scenario.controller()
    reference = scenario.reference()
    plant = scenario.plant()
    x1_0, x2_0 = scenario.initial_state(reference)
    if noise_seeds is None:
        draw_noise = scenario.noise().source(batch_shape)
    elif batch_shape != (len(noise_seeds),):
        raise ValueError(f"noise_seeds: {len(noise_seeds)} seeds for batch_shape = {batch_shape} "
                         "(one seed per set of a batch (S,))")
    else:
        draw_noise = scenario.noise().source_per_set(noise_seeds)
    first_noise: list[tuple[Any, Any]] = []
    if batch_shape == () and scenario.noise().enabled:
        # As pm_reference does, plan the lead-in from the first *measured* sample: with
        # noise even a plant on the orbit is measured off it.  That sample's noise is the
        # first draw, used again when sample 0 is measured (the simulator draws it once).
        # (A batch, a sweep, keeps the plan from the true state: one plan for all sets.)
        first_noise.append(draw_noise())
        n1, n2 = first_noise[0]
        lead = scenario.with_values(initial_state__mode="explicit",
                                    initial_state__position=x1_0 + n1,
                                    initial_state__velocity=x2_0 + n2).lead_in(reference)
    else:
        lead = scenario.lead_in(reference)

    def noise() -> tuple[Any, Any]:
        return first_noise.pop() if first_noise else draw_noise()

    if check:
        check_preconditions(settings, reference, scenario.position_limit,
                            scenario.velocity_limit, plant,
                            initial_state=None if lead is not None else (x1_0, x2_0),
                            sample_period=reference.dt, sensor_noise=scenario.noise())
    n = reference.samples
    if initial_buffers is None and settings.initial_input != "zero":
        u0 = initial_learned_input(settings.initial_input, plant, reference)
        initial_buffers = LearningBuffers(np.broadcast_to(u0, batch_shape + (n,)).copy(),
                                          np.zeros(batch_shape + (n, 2)))
    law = make_law(settings, n, batch_shape, initial_buffers=initial_buffers,
                   sample_period=reference.dt)
    if batch_shape:
        x1_0 = np.full(batch_shape, x1_0)
        x2_0 = np.full(batch_shape, x2_0)
    sim = PlantSimulator(true_plant if true_plant is not None else plant, reference.dt,
                         x1_0, x2_0, substeps=scenario.substeps)
    # The plant receives what crossed the interface: (P0 + u) * 1000 Pa, within the valve's
    # range, back in kPa -- bit for bit what the simulator node applies.
    valve = scenario.valve()
    valve_ops = SCALAR if batch_shape == () else ARRAY
    through_valve = valve.command_through_valve
    law_signals = tuple(name for name in recorded
                        if name not in ("x1", "x2", "x1r", "x2r", "e1_true"))
    # one C call: the LawSample fields, as a tuple
    read_sample: Callable[[Any], tuple[Any, ...]] = (
        attrgetter(*law_signals) if len(law_signals) > 1
        else (lambda out, get=attrgetter(*law_signals): (get(out),)) if law_signals
        else (lambda out: ()))
    started = time.perf_counter()

    def run_phase(x1r: np.ndarray, x2r: np.ndarray, x2r_dot: np.ndarray, learning: bool,
                  store: dict[str, np.ndarray], row: int) -> None:
        step = law.step
        align = law.alignment_step
        sim_step = sim.step
        x1r_l, x2r_l, acc_l = x1r.tolist(), x2r.tolist(), x2r_dot.tolist()
        # Samples are collected as tuples and written into the arrays once per phase
        # (the same values; a per-sample array store per signal cost more than the law).
        states: list[tuple[Any, Any]] = []
        outputs: list[tuple[Any, ...]] = []
        keep_state = states.append
        keep_output = outputs.append
        for k in range(len(x1r_l)):
            x1 = sim.x1
            x2 = sim.x2
            n1, n2 = noise()
            if learning:
                out = step(k, x1 + n1, x2 + n2, x1r_l[k], x2r_l[k], acc_l[k])
            else:
                out = align(x1 + n1, x2 + n2, x1r_l[k], x2r_l[k], acc_l[k])
            keep_state((x1, x2))
            keep_output(read_sample(out))
            sim_step(through_valve(out.u, valve_ops))

        def put(name: str, column: Any) -> None:
            if name not in store:
                return
            target = store[name]
            if (batch_shape and isinstance(column, tuple) and column
                    and all(np.shape(v) == batch_shape for v in column)):
                # a batch's samples, each an array (S,): written in place, no temporary
                np.stack(column, out=target[row], casting="same_kind")
                return
            values = np.asarray(column)  # (N,) or (N,) + batch_shape
            target[row] = values.reshape(values.shape + (1,) * (target.ndim - 1 - values.ndim))

        x1_column, x2_column = zip(*states) if states else ((), ())
        put("x1", x1_column)
        put("x2", x2_column)
        put("x1r", x1r)
        put("x2r", x2r)
        if "e1_true" in store:
            x1_true = np.asarray(x1_column, dtype=float)
            put("e1_true", x1_true - x1r.reshape(x1r.shape + (1,) * (x1_true.ndim - 1)))
        for name, column in zip(law_signals, zip(*outputs)):
            put(name, column)

    lead_store: dict[str, np.ndarray] = {}
    if lead is not None:
        m = lead.samples
        lead_store = {name: np.zeros((1, m) + batch_shape, dtype=bool if name in
                                     _BOOLEAN_SIGNALS else float) for name in recorded}
        run_phase(lead.x1, lead.x2, lead.x2_dot, False, lead_store, 0)
        lead_store = {k: v[0] for k, v in lead_store.items()}

    rows = iterations if keep_signals else 1
    signals = {name: np.zeros((rows, n) + batch_shape,
                              dtype=bool if name in _BOOLEAN_SIGNALS else float)
               for name in recorded}
    for i in range(iterations):
        row = i if keep_signals else 0
        law.start_iteration()
        run_phase(reference.x1, reference.x2, reference.x2_dot, True, signals, row)
        law.finish_iteration()
        if progress is not None:
            progress(i + 1, {name: arr[row] for name, arr in signals.items()})
    wall = time.perf_counter() - started
    buffers = law.finished.with_scenario(scenario.to_yaml())
    return TrialRecord(scenario, settings, reference, signals, lead_store, buffers, wall)
