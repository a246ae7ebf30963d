"""Q-filter and forgetting of the learned input between iterations (pure, no rclpy).

The learning law (5) integrates ``gamma2 / cos^2(phi2)`` over iterations at
every sample: a component of ``u_ilc`` at any frequency, up to Nyquist, is
kept forever once learned.  Sampled at 1 kHz with a high gain ``p`` the
sample-rate part of it grows from one iteration to the next (with ``p = 2000``
convergence turns into divergence after 60-100 iterations, docs/learning.md).
The usual robustness device of ILC practice is a *Q-filter*: at the iteration
boundary the finished ``u_ilc_i`` is low-passed with zero phase before the
next iteration learns from it::

    u_ilc_i  <-  (1 - lambda) Q[u_ilc_i]

``Q`` is a Butterworth low-pass of order ``n`` and cutoff ``f_c`` run forward
and then backward (zero phase, ``|H|^2`` of the digital Butterworth) over the
*periodic* buffer: circular, since the trajectory is periodic (Property 1) and
``u_ilc(N-1)`` is followed by ``u_ilc(0)``.  On a periodic buffer that is
exactly the steady state of filtering forward then backward, so it is computed
in the frequency domain, one ``rfft`` per iteration: harmonic ``f_k = k / (N dt)``
is multiplied by::

    |H(f_k)|^2 = 1 / (1 + (tan(pi f_k dt) / tan(pi f_c dt))^(2 n))

``lambda`` (``learning.forgetting``, 0 by default) is a forgetting factor.
Both are off by default (``learning.q_filter_cutoff_hz = 0``): then nothing is
computed and the paper's law runs bit for bit.  Only ``u_ilc`` is filtered;
``theta_hat`` of (6) is kept as learned.  What this trades against Theorem 1
is in docs/learning.md: with ``Q != 1`` or ``lambda > 0`` the error no longer
tends to zero but to a bound set by the part of the needed input that ``Q``
removes (``(1 - (1 - lambda) Q) u_r``), in exchange for a learning that stays
bounded whatever the high-frequency model error.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pm_description.scenario import ControllerSettings, ScenarioError

from .buffers import LearningBuffers
from .settings_check import refuse

__all__ = ["LearningFilter", "q_filter_gain", "learning_filter_problems"]


def q_filter_gain(cutoff_hz: Any, order: int, samples: int, sample_period: float) -> np.ndarray:
    """Return ``|H(f_k)|^2`` at the harmonics ``f_k = k / (N dt)``, ``k = 0 .. N // 2``.

    ``cutoff_hz`` may be an array (a batch): the result then has shape
    ``cutoff.shape + (N // 2 + 1,)``.  1 at DC, 1/2 at the cutoff, 0 at Nyquist.
    """
    cutoff = np.asarray(cutoff_hz, dtype=float)[..., None]
    freqs = np.fft.rfftfreq(samples, sample_period)
    ratio = np.tan(math.pi * freqs * sample_period) / np.tan(math.pi * cutoff * sample_period)
    if samples % 2 == 0:  # tan(pi/2): the Nyquist harmonic is removed entirely
        ratio[..., -1] = np.inf
    with np.errstate(over="ignore"):
        return 1.0 / (1.0 + np.abs(ratio) ** (2 * int(order)))


def learning_filter_problems(s: ControllerSettings,
                             sample_period: float | None = None) -> list[str]:
    """Return what is wrong with ``learning.*`` (each problem names the value and the rule)."""
    problems: list[str] = []
    cutoff = np.atleast_1d(np.asarray(s.q_filter_cutoff_hz, dtype=float))
    forgetting = np.atleast_1d(np.asarray(s.forgetting, dtype=float))
    bad = ~np.isfinite(cutoff) | (cutoff < 0.0)
    if sample_period is not None:
        nyquist = 0.5 / sample_period
        bad |= cutoff >= nyquist
        rule = f"0 (off) or in (0, {nyquist:g}) Hz, below Nyquist at dt = {sample_period:g} s"
    else:
        rule = "0 (off) or > 0 Hz"
    if np.any(bad):
        problems.append(f"learning.q_filter_cutoff_hz = {float(cutoff[np.flatnonzero(bad)[0]]):g}"
                        f" must be {rule}")
    bad = ~np.isfinite(forgetting) | (forgetting < 0.0) | (forgetting >= 1.0)
    if np.any(bad):
        problems.append(f"learning.forgetting = {float(forgetting[np.flatnonzero(bad)[0]]):g} "
                        "must be in [0, 1)")
    order = s.q_filter_order
    if isinstance(order, bool) or int(order) != order or not 1 <= int(order) <= 8:
        problems.append(f"learning.q_filter_order = {order!r} must be a whole number in 1..8")
    return problems


class LearningFilter:
    """The Q-filter and forgetting of one law, applied at every iteration boundary.

    Built once (at start-up or on a settings change between iterations): the
    harmonic gains are computed here, so :meth:`apply` costs one ``rfft`` and
    one ``irfft`` of the N-sample buffer per iteration and nothing per sample.
    """

    def __init__(self, settings: ControllerSettings, samples: int,
                 sample_period: float | None, batch_shape: tuple[int, ...] = ()) -> None:
        refuse(learning_filter_problems(settings, sample_period))
        cutoff = np.broadcast_to(np.asarray(settings.q_filter_cutoff_hz, dtype=float),
                                 batch_shape)
        forgetting = np.broadcast_to(np.asarray(settings.forgetting, dtype=float), batch_shape)
        self.samples = int(samples)
        self.filtering = bool(np.any(cutoff > 0.0))
        self.forgetting = bool(np.any(forgetting > 0.0))
        self._scale = (1.0 - forgetting)[..., None]
        self._gain: np.ndarray | None = None
        self._unfiltered: np.ndarray | None = None
        if self.filtering:
            if sample_period is None:
                raise ScenarioError("learning.q_filter_cutoff_hz is set but the law was built "
                                    "without a sample period: pass sample_period to the law")
            gain = q_filter_gain(np.where(cutoff > 0.0, cutoff, 1.0), settings.q_filter_order,
                                 self.samples, sample_period)
            self._gain = gain
            # A parameter set of a batch with the filter off keeps its input bit for bit.
            self._unfiltered = (cutoff <= 0.0)[..., None]

    @property
    def active(self) -> bool:
        """True when the filter or the forgetting changes anything."""
        return self.filtering or self.forgetting

    def filter_input(self, u_ilc: np.ndarray) -> np.ndarray:
        """Return ``(1 - lambda) Q[u_ilc]`` along the last (time) axis."""
        u = np.asarray(u_ilc, dtype=float)
        if self._gain is not None:
            filtered = np.fft.irfft(np.fft.rfft(u, axis=-1) * self._gain, n=self.samples,
                                    axis=-1)
            u = np.where(self._unfiltered, u, filtered) if np.any(self._unfiltered) else filtered
        if self.forgetting:
            u = u * self._scale
        return u

    def apply(self, buffers: LearningBuffers) -> LearningBuffers:
        """Return the buffers the next iteration learns from (``theta_hat`` unchanged)."""
        if not self.active:
            return buffers
        return LearningBuffers(self.filter_input(buffers.u_ilc), buffers.theta_hat,
                               buffers.iteration, buffers.scenario_yaml)
