"""The scripted plant of the fault tests, shared by the pure and the process tests.

A deterministic state near the orbit (:func:`state_of`), and the controller's
law run in the test on the samples the controller should have accepted
(:class:`ExpectedLaw`), so every command can be checked bit for bit.
"""

from __future__ import annotations

import math
from typing import Any

from pm_description import interface as api
from pm_ilc_controller.baselines import make_law
from pm_ilc_controller.buffers import LearningBuffers

from .scenarios import case

SCENARIO = case()
REFERENCE = SCENARIO.reference()
N = REFERENCE.samples
P0_KPA = SCENARIO.nominal_pressure / api.PA_PER_KPA
SAFE_PA = 300000.0          # distinct from P0, so a safe command is recognisable
WATCHDOG_S = 0.2


def state_of(n: int) -> tuple[float, float]:
    """Return the scripted plant's state at learning sample n: near the orbit, deterministic."""
    k = n % N
    return (float(REFERENCE.x1[k]) + 2e-4 * math.sin(0.01 * n),
            float(REFERENCE.x2[k]) + 1e-3 * math.cos(0.013 * n))


class ExpectedLaw:
    """The controller's law, run here on the samples it should have accepted."""

    def __init__(self, settings: Any = None, initial_buffers: LearningBuffers | None = None
                 ) -> None:
        self.law = make_law(settings or SCENARIO.controller(), N, initial_buffers=initial_buffers)
        self.iteration = -1

    def pressure(self, n: int, x1: float, x2: float) -> float:
        """Return the absolute pressure [Pa] the controller must answer learning sample n with."""
        i, k = divmod(n, N)
        law = self.law
        if law.in_iteration and i != self.iteration:
            law.hold_until(N)
            law.finish_iteration()
        if not law.in_iteration:
            law.start_iteration()
            self.iteration = i
        if k > law.visited:
            law.hold_until(k)
        out = law.step(k, x1, x2, float(REFERENCE.x1[k]), float(REFERENCE.x2[k]),
                       float(REFERENCE.x2_dot[k]))
        return (P0_KPA + out.u) * api.PA_PER_KPA


#: The hostile ``reference_trajectory`` variants of issue 13 (each refused with its reason).
HOSTILE_REFERENCES = ("amplitude x100", "empty points", "NaN position", "t0 + 1000 s",
                      "inconsistent dt", "another dt")


def hostile_messages(t0_ns: int = 0) -> dict[str, Any]:
    """Return a hostile ``reference_trajectory`` message per variant (HOSTILE_REFERENCES).

    ``t0_ns``: the stamp they carry (a trial's time; "t0 + 1000 s" is 1000 s after it).
    """
    from pm_description.trajectory import PeriodicReference
    from pm_ros_common.reference_codec import trajectory_to_message
    from pm_ros_common.stamps import set_stamp

    big = PeriodicReference(REFERENCE.x1 * 100, REFERENCE.x2 * 100, REFERENCE.x2_dot * 100,
                            REFERENCE.period, tuple(v * 100 for v in REFERENCE.end_state))
    empty = trajectory_to_message(None, REFERENCE, t0_ns)
    empty.points = []
    nan = trajectory_to_message(None, REFERENCE, t0_ns)
    nan.points[7].positions = [math.nan]
    uneven = trajectory_to_message(None, REFERENCE, t0_ns)
    dt_ns = api.sample_period_ns(SCENARIO.sample_rate)
    set_stamp(uneven.points[9].time_from_start, 9 * dt_ns + 1)    # off the grid by 1 ns
    return {"amplitude x100": trajectory_to_message(None, big, t0_ns),
            "empty points": empty,
            "NaN position": nan,
            "t0 + 1000 s": trajectory_to_message(None, REFERENCE, t0_ns + 1000 * 10**9),
            "inconsistent dt": uneven,
            "another dt": trajectory_to_message(
                None, PeriodicReference(REFERENCE.x1[::2], REFERENCE.x2[::2],
                                        REFERENCE.x2_dot[::2], REFERENCE.period,
                                        REFERENCE.end_state), t0_ns)}


def hostile_references() -> dict[str, Any]:
    """Return per variant the decoded reference, or why the codec refuses the message."""
    from pm_description.trajectory import TrajectoryError
    from pm_ros_common.reference_codec import message_to_trajectory

    out: dict[str, Any] = {}
    for name, msg in hostile_messages().items():
        try:
            out[name] = message_to_trajectory(msg)
        except TrajectoryError as exc:
            out[name] = str(exc)
    return out
