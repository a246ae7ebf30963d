#!/usr/bin/env python3
"""State estimation: its cost per sample, and the issue-12 noise targets, offline.

    .venv/bin/python bench/estimation.py [--iterations 100] [--repeat 5] [--quick]

1. Cost: wall time per sample of the steady-state Kalman filter alone
   (``update`` + ``predict``) and of one law step (:class:`BlfIlcLaw`) without and
   with the filter in front, on Python floats (best of ``--repeat``).
2. Noise: ``--iterations`` learning iterations of both paper cases at sensor noise
   0, 1 um / 0.1 mm/s and 10 um / 1 mm/s (std on x1 / x2, seed 1), the law given
   the raw samples (``estimator.kind = none``) or the filter's state (``kalman``,
   length and velocity); and the shipped ``paper_case1_length_sensor`` (length
   only) at 0, 1 and 10 um.  Per run: whether the noise precondition accepts it
   (refused runs are run anyway, ``check=False``, to show why), the barrier samples
   in the state the law uses (at the clamp, all iterations), whether every
   constraint held (true state), the true RMS e1 at iteration 20 and at the last,
   and max |u|.

No ROS.  The controller is told the noise it runs at (``estimator.position_std``,
``velocity_std``); at noise 0 the filter is told 1 um / 0.1 mm/s (it needs R > 0).
"""

from __future__ import annotations

import argparse
import sys
import time

import common  # noqa: F401 - sets up the import path
from common import Section, load_average, markdown_table, print_sections

NOISE_LEVELS = ((0.0, 0.0), (1e-6, 1e-4), (1e-5, 1e-3))


def _cost(repeat: int, samples: int = 20_000) -> Section:
    import numpy as np
    from dataclasses import replace
    from pm_description.scenario import ControllerSettings
    from pm_ilc_controller.estimator import SteadyStateKalman
    from pm_ilc_controller.law import BlfIlcLaw

    base = ControllerSettings()
    kalman = replace(base, estimator="kalman", estimator_position_std=1e-5,
                     estimator_velocity_std=1e-3)
    rng = np.random.default_rng(0)
    t = np.arange(samples) * 1e-3
    x1r = (0.015 * np.sin(2 * np.pi * t)).tolist()
    x2r = (0.03 * np.pi * np.cos(2 * np.pi * t)).tolist()
    acc = (-0.06 * np.pi ** 2 * np.sin(2 * np.pi * t)).tolist()
    z1 = (np.asarray(x1r) + rng.normal(0, 1e-5, samples)).tolist()
    z2 = (np.asarray(x2r) + rng.normal(0, 1e-3, samples)).tolist()

    def filter_alone(sensing: str) -> float:
        f = SteadyStateKalman(replace(kalman, estimator_sensing=sensing))
        update, predict = f.update, f.predict
        started = time.perf_counter()
        for k in range(samples):
            update(z1[k], z2[k], x2r[k])
            predict(1.0)
        return (time.perf_counter() - started) / samples

    def law(settings: ControllerSettings) -> float:
        """Return the fastest 1000-sample iteration's time per sample (a shared machine)."""
        n = 1000
        fastest = float("inf")
        law = BlfIlcLaw(settings, n)
        for i in range(samples // n):
            law.start_iteration()
            step = law.step
            started = time.perf_counter()
            for k in range(n):
                j = i * n + k
                step(k, z1[j], z2[j], x1r[j], x2r[j], acc[j])
            fastest = min(fastest, time.perf_counter() - started)
            law.finish_iteration()
        return fastest / n

    rows = []
    for name, run in (("Kalman filter alone, length + velocity",
                       lambda: filter_alone("length_velocity")),
                      ("Kalman filter alone, length only", lambda: filter_alone("length")),
                      ("law step, estimator.kind = none", lambda: law(base)),
                      ("law step, estimator.kind = kalman", lambda: law(kalman))):
        rows.append([name, f"{1e6 * min(run() for _ in range(repeat)):.2f}"])
    return Section("Estimation: cost per sample (Python floats)",
                   markdown_table(["what", "us per sample (best)"], rows),
                   [f"Best of {repeat} passes over {samples} samples (the law: its fastest "
                    "1000-sample iteration).  At 1 kHz a sample has "
                    f"1000 us.  Load average after: {load_average()}."])


def _trial(scenario, iterations: int) -> list[object]:
    import numpy as np
    from pm_ilc_controller.metrics import Limits, trial_table
    from pm_ilc_controller.preconditions import check_preconditions
    from pm_ilc_controller.simulation import simulate

    s = scenario.controller()
    try:
        check_preconditions(s, scenario.reference(), scenario.position_limit,
                            scenario.velocity_limit, scenario.plant(),
                            sample_period=scenario.dt, sensor_noise=scenario.noise())
        verdict = "accepted"
    except ValueError:
        verdict = "refused"
    record = simulate(scenario, iterations, check=False)
    rows = trial_table(record.signals, Limits(s.kb1, s.kb2, scenario.position_limit,
                                              scenario.velocity_limit))
    held = all(r["margin_ks1"] > 0 and r["margin_ks2"] > 0 for r in rows)
    at20 = rows[min(20, iterations) - 1]["rms_e1_true"]
    past = int(np.count_nonzero(record.signals["barrier_reached"]))
    return [verdict, sum(int(r["barrier_samples"]) for r in rows), past, "yes" if held else "no",
            f"{at20:.3e}", f"{rows[-1]['rms_e1_true']:.3e}",
            f"{max(r['max_u'] for r in rows):.1f}", float(np.float64(at20))]


def _noise(iterations: int) -> Section:
    from pm_description.scenario import load_scenario, paper_scenario_path

    rows = []
    runs = [(case, kind) for case in ("paper_case1", "paper_case2")
            for kind in ("none", "kalman")] + [("paper_case1_length_sensor", "kalman")]
    data = {}
    for case, kind in runs:
        base = load_scenario(paper_scenario_path(case))
        length_only = case.endswith("length_sensor")
        for position, velocity in NOISE_LEVELS:
            if length_only:
                velocity = 0.0
            told = (max(position, 1e-6), max(velocity, 1e-4)) if kind == "kalman" \
                else (position, velocity)
            # A first sample within 5 sigma of the noise counts as on the orbit (else the
            # lead-in is planned from the noise: docs/estimation.md).
            tolerances = dict(alignment__position_tolerance=max(5 * position, 1e-6),
                              alignment__velocity_tolerance=max(5 * velocity, 1e-5))
            sc = base.with_values(**tolerances, plant__noise__position_std=position,
                                  plant__noise__velocity_std=velocity, plant__noise__seed=1,
                                  estimator__kind=kind, estimator__position_std=told[0],
                                  estimator__velocity_std=told[1])
            cells = _trial(sc, iterations)
            sensing = "length" if length_only else "length + velocity"
            noise = f"{position * 1e6:g} um / {velocity * 1e3:g} mm/s"
            rows.append([case, sensing, kind, noise] + cells[:-1])
            data[f"{case}/{kind}/{position:g}"] = {"barrier_samples": cells[1],
                                                   "past_the_barrier": cells[2],
                                                   "rms_e1_true_it20": cells[-1]}
    last, early = iterations, min(20, iterations)
    return Section(
        f"Estimation: sensor noise, {iterations} iterations offline",
        markdown_table(["scenario", "sensing", "estimator", "noise (x1 / x2 std)",
                        "precondition", "barrier samples", "past the barrier",
                        "constraints held",
                        f"true rms e1 it {early} [m]", f"true rms e1 it {last} [m]",
                        "max \\|u\\| [kPa]"], rows),
        ["Barrier samples: samples of the state the law uses at the barrier's clamp "
         "(barrier.clamp_ratio), over every iteration; past the barrier: those of them at "
         "or beyond kb1 or kb2 (where a node latches the barrier fault).  Constraints: the "
         "plant's true "
         "|x1| < ks1, |x2| < ks2 throughout.  A refused run is run anyway (check=False) to "
         "show what the precondition prevents.  `.venv/bin/python bench/estimation.py`"
         f".  Load average after: {load_average()}."], data)


def run(iterations: int = 100, repeat: int = 5) -> list[Section]:
    return [_cost(repeat), _noise(iterations)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="2 iterations, 1 repeat")
    args = parser.parse_args(argv)
    if args.quick:
        args.iterations, args.repeat = 2, 1
    print_sections(run(args.iterations, args.repeat))
    return 0


if __name__ == "__main__":
    sys.exit(main())
