"""Robustness studies: gain grids x plant-parameter scalings x noise seeds, in chunks.

A *study* is the full product of

* a grid of controller settings (the sweep's ``--grid`` axes, :func:`parse_axis`),
* scalings of the plant's coefficients (``--scale a=0.8:1.2:5``: the simulated
  plant's ``a`` is the scenario's times each factor), and
* sensor-noise seeds (``--seeds 0:100``: one generator per set),

each combination one *parameter set*.  The sets are cut into chunks of
consecutive indices; a chunk runs all its sets at once through the array form
of the one law (:func:`pm_ilc_controller.simulation.simulate` with
``batch_shape = (sets,)``), in this process (``serial``) or as a task on Dask
(:mod:`distributed`: a LocalCluster, or any scheduler's address).

Results do not depend on the chunking or the scheduler: the law and the plant
are elementwise over a batch (a set's arithmetic is the same whichever batch it
is in), every set draws its noise from its own generator
(:meth:`pm_description.plant.SensorNoise.source_per_set`), and the per-set
figures are reduced along each set's own samples (:class:`SetMetrics`).  So a
study's rows equal bit for bit those of its sets run one by one in this
process (``chunk = 1``); without noise, also those of each set run alone through
the float law (tests/pure/test_study.py pins both).

A plant scaling is the plant deviating from the model the law was designed on:
the preconditions (Remark 2, the bounds) are checked once, before anything
runs, against the scenario's own plant for every grid point, as a controller
would be tuned; the scaled plants are only simulated.
"""

from __future__ import annotations

import importlib
import itertools
import math
import os
import re
import sys
import time
from dataclasses import dataclass, fields, replace
from typing import Any, Callable, Sequence

import numpy as np

from pm_description.plant import BenchmarkParameters, PhysicalParameters
from pm_description.scenario import Scenario, ScenarioError

from pm_ilc_controller.law import settings_from_arrays
from pm_ilc_controller.preconditions import check_preconditions
from pm_ilc_controller.simulation import simulate

from .sweep_cli import GridAxis, SweepError, parse_values

__all__ = ["StudyError", "ScaleAxis", "StudyPlan", "SetMetrics", "StudyResult", "STUDY_COLUMNS",
           "parse_scale", "parse_seeds", "parse_scheduler", "check_plan", "run_chunk",
           "run_study", "default_workers", "summary_rows", "SUMMARY", "SCALABLE"]

#: (column, header, unit) of the per-set results.
STUDY_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("final_rms_e1_true", "final rms e1 (true)", "m"),
    ("final_rms_e1", "final rms e1 (law)", "m"),
    ("margin_e1", "1-max|e1|/kb1", ""),
    ("margin_gamma2", "1-max|g2|/kb2", ""),
    ("min_margin", "min barrier margin", ""),
    ("margin_x1", "1-max|x1|/ks1", ""),
    ("max_u", "max|u|", "kPa"),
    ("barrier_samples", "barrier samples", ""),
    ("constraint_samples", "constraint samples", ""),
    ("diverged", "diverged", ""),
)
_INTEGER_COLUMNS = ("barrier_samples", "constraint_samples", "diverged")

#: Plant coefficients a study may scale, per plant model: every numeric field but the
#: pressures that pick branches and define u (shared with the controller, or a switch
#: the branch logic compares against one number).
_FIXED_PLANT_FIELDS = {"nominal_pressure_kpa", "stiffness_switch_pressure_kpa",
                       "nominal_pressure", "stiffness_switch_pressure"}
SCALABLE: dict[str, tuple[str, ...]] = {
    "benchmark": tuple(f.name for f in fields(BenchmarkParameters)
                       if f.name not in _FIXED_PLANT_FIELDS),
    "physical": tuple(f.name for f in fields(PhysicalParameters)
                      if f.name not in _FIXED_PLANT_FIELDS),
}

_ADDRESS = re.compile(r"^(?:(tcp|tls|inproc|ws|wss|ucx)://)?[A-Za-z0-9_.\-\[\]:]+:(\d{1,5})$")


class StudyError(ValueError):
    """A study that cannot be run (the message names the value and the rule)."""


@dataclass(frozen=True)
class ScaleAxis:
    name: str                    # field of the plant model's parameters
    values: tuple[float, ...]    # factors on the scenario's value

    @property
    def column(self) -> str:
        return f"scale.{self.name}"


def parse_scale(text: str, model: str) -> ScaleAxis:
    """``NAME=START:STOP:COUNT`` or ``NAME=F1,F2,...`` (factors > 0) -> a :class:`ScaleAxis`.

    NAME is a coefficient of the scenario's plant model, as ``plant.<model>.<field>``
    or the field alone.
    """
    name, sep, spec = text.partition("=")
    name = name.strip()
    if not sep or not name or not spec.strip():
        raise StudyError(f"--scale {text!r}: expected NAME=START:STOP:COUNT or NAME=F1,F2,...")
    prefix = f"plant.{model}."
    field_name = name[len(prefix):] if name.startswith(prefix) else name
    if field_name not in SCALABLE[model]:
        raise StudyError(f"--scale {text!r}: {name!r} is not a coefficient of the scenario's "
                         f"plant (plant.model = {model}); scalable: "
                         f"{', '.join(SCALABLE[model])}")
    try:
        values = parse_values("--scale", text, spec)
    except SweepError as exc:
        raise StudyError(str(exc)) from None
    bad = [v for v in values if not v > 0.0]
    if bad:
        raise StudyError(f"--scale {text!r}: factor {bad[0]:g} must be > 0 (a scaling of the "
                         "coefficient, not a change of its sign)")
    return ScaleAxis(field_name, values)


def parse_seeds(text: str) -> tuple[int, ...]:
    """``START:STOP`` (``range(START, STOP)``) or ``S1,S2,...``: distinct seeds >= 0."""
    rule = "expected START:STOP (seeds START .. STOP-1) or S1,S2,... (whole numbers >= 0)"
    try:
        if ":" in text:
            parts = text.split(":")
            if len(parts) != 2:
                raise StudyError(f"--seeds {text!r}: {rule}")
            start, stop = int(parts[0]), int(parts[1])
            if stop <= start:
                raise StudyError(f"--seeds {text!r}: STOP = {stop} must be > START = {start}")
            seeds = tuple(range(start, stop))
        else:
            seeds = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError as exc:
        if isinstance(exc, StudyError):
            raise
        raise StudyError(f"--seeds {text!r}: {rule}") from None
    if not seeds:
        raise StudyError(f"--seeds {text!r}: no seeds; {rule}")
    if any(s < 0 for s in seeds):
        raise StudyError(f"--seeds {text!r}: seed {min(seeds)} must be >= 0")
    if len(set(seeds)) != len(seeds):
        raise StudyError(f"--seeds {text!r}: repeated seeds")
    return seeds


def parse_scheduler(text: str) -> str:
    """Return ``text`` if it is ``serial``, ``local`` or a scheduler ``[SCHEME://]HOST:PORT``."""
    match = _ADDRESS.match(text)
    if text in ("serial", "local") or (match and 0 < int(match.group(2)) < 65536):
        return text
    raise StudyError(f"--scheduler {text!r}: expected 'serial' (this process), 'local' (a Dask "
                     "LocalCluster) or a Dask scheduler address [SCHEME://]HOST:PORT, e.g. "
                     "tcp://10.0.0.5:8786 (port 1..65535)")


def default_workers() -> int:
    """Return the cores this process may run on (the LocalCluster's default workers)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class StudyPlan:
    """What a study runs: set ``i`` is the ``i``-th of product(grid, scales, seeds)."""

    scenario: Scenario
    grid: tuple[GridAxis, ...]
    scales: tuple[ScaleAxis, ...]
    seeds: tuple[int, ...]
    iterations: int

    @property
    def shape(self) -> tuple[int, ...]:
        return (tuple(len(a.values) for a in self.grid) + tuple(len(a.values) for a in self.scales)
                + (len(self.seeds),))

    @property
    def sets(self) -> int:
        return math.prod(self.shape)

    @property
    def grid_points(self) -> int:
        return math.prod(len(a.values) for a in self.grid)

    def columns(self, start: int, stop: int) -> dict[str, np.ndarray]:
        """Return the settings, factors and seed of sets ``start .. stop-1``, an array each."""
        coords = np.unravel_index(np.arange(start, stop), self.shape)
        out: dict[str, np.ndarray] = {}
        axes: list[Any] = [*self.grid, *self.scales]
        for axis, index in zip(axes, coords):
            key = axis.column if isinstance(axis, ScaleAxis) else axis.name
            out[key] = np.asarray(axis.values, dtype=float)[index]
        out["seed"] = np.asarray(self.seeds, dtype=np.int64)[coords[-1]]
        return out

    def grid_index(self) -> np.ndarray:
        """For every set, the index of its grid point (0 .. grid_points-1)."""
        per_point = self.sets // self.grid_points
        return np.repeat(np.arange(self.grid_points), per_point)


def _grid_settings(plan: StudyPlan, columns: dict[str, np.ndarray]) -> Any:
    base = plan.scenario.controller()
    if not plan.grid:
        return base
    return settings_from_arrays(base, **{a.name: columns[a.name] for a in plan.grid})


def check_plan(plan: StudyPlan) -> None:
    """Refuse a study before anything runs: the preconditions at every grid point.

    Checked against the scenario's plant (the model the law is designed on), once
    per grid point; scalings and seeds do not change what is checked.
    """
    scenario = plan.scenario
    noise = scenario.noise()
    if len(plan.seeds) > 1 and not noise.enabled:
        raise StudyError(f"--seeds gives {len(plan.seeds)} seeds but the scenario's sensor noise "
                         "is off (plant.noise.position_std = plant.noise.velocity_std = 0): "
                         "seeds change nothing; set one, e.g. "
                         "--set plant.noise.position_std=2e-5")
    reference = scenario.reference()
    points = list(itertools.product(*(a.values for a in plan.grid)))
    settings = scenario.controller()
    if plan.grid:
        settings = settings_from_arrays(settings, **{a.name: np.array([p[i] for p in points])
                                                     for i, a in enumerate(plan.grid)})
    lead = scenario.lead_in(reference)
    try:
        check_preconditions(settings, reference, scenario.position_limit,
                            scenario.velocity_limit, scenario.plant(),
                            initial_state=None if lead is not None
                            else scenario.initial_state(reference),
                            sample_period=reference.dt, sensor_noise=noise)
    except ScenarioError as exc:
        text = str(exc)
        for i, point in enumerate(points):
            tag = f"(parameter set {i})"
            if tag in text:
                text = text.replace(tag, "(grid point " + ", ".join(
                    f"{a.name} = {v:g}" for a, v in zip(plan.grid, point)) + ")")
        raise StudyError(f"study refused: {text}") from None


class SetMetrics:
    """Per-set figures of a batch, fed one iteration's signals ``(N, S)`` at a time.

    Every reduction runs along one set's own samples (a max, an integer count, or a
    mean over a contiguous row), so a set's figures do not depend on the batch.
    """

    #: the signals :meth:`add` reads
    SIGNALS = ("x1", "x2", "e1", "e1_true", "gamma2", "u", "barrier_reached")

    def __init__(self, sets: int, kb1: Any, kb2: Any, position_limit: float,
                 velocity_limit: float) -> None:
        self.kb1 = np.broadcast_to(np.asarray(kb1, dtype=float), (sets,))
        self.kb2 = np.broadcast_to(np.asarray(kb2, dtype=float), (sets,))
        self.position_limit = position_limit
        self.velocity_limit = velocity_limit
        self.worst_e1 = np.zeros(sets)
        self.worst_gamma2 = np.zeros(sets)
        self.worst_x1 = np.zeros(sets)
        self.worst_u = np.zeros(sets)
        self.barrier = np.zeros(sets, dtype=np.int64)
        self.constraint = np.zeros(sets, dtype=np.int64)
        self.rms_e1 = np.full(sets, np.nan)
        self.rms_e1_true = np.full(sets, np.nan)

    @staticmethod
    def _rms(signal: np.ndarray) -> np.ndarray:
        rows = np.ascontiguousarray(signal.T)  # (S, N): one set's samples contiguous
        return np.sqrt(np.mean(np.square(rows), axis=1))

    def add(self, _iteration: int, signals: dict[str, np.ndarray]) -> None:
        np.maximum(self.worst_e1, np.max(np.abs(signals["e1"]), axis=0), out=self.worst_e1)
        np.maximum(self.worst_gamma2, np.max(np.abs(signals["gamma2"]), axis=0),
                   out=self.worst_gamma2)
        x1 = signals["x1"]
        np.maximum(self.worst_x1, np.max(np.abs(x1), axis=0), out=self.worst_x1)
        np.maximum(self.worst_u, np.max(np.abs(signals["u"]), axis=0), out=self.worst_u)
        self.barrier += np.count_nonzero(signals["barrier_reached"], axis=0)
        outside = ((np.abs(x1) >= self.position_limit)
                   | (np.abs(signals["x2"]) >= self.velocity_limit))
        self.constraint += np.count_nonzero(outside, axis=0)
        self.rms_e1 = self._rms(signals["e1"])
        self.rms_e1_true = self._rms(signals["e1_true"])

    def result(self) -> dict[str, np.ndarray]:
        with np.errstate(invalid="ignore", divide="ignore"):
            margin_e1 = 1.0 - self.worst_e1 / self.kb1
            margin_gamma2 = 1.0 - self.worst_gamma2 / self.kb2
        return {"final_rms_e1_true": self.rms_e1_true, "final_rms_e1": self.rms_e1,
                "margin_e1": margin_e1, "margin_gamma2": margin_gamma2,
                "min_margin": np.minimum(margin_e1, margin_gamma2),
                "margin_x1": 1.0 - self.worst_x1 / self.position_limit,
                "max_u": self.worst_u.copy(), "barrier_samples": self.barrier.copy(),
                "constraint_samples": self.constraint.copy(),
                "diverged": np.zeros(len(self.worst_u), dtype=np.int64)}


def _diverged_row() -> dict[str, np.ndarray]:
    row = {name: np.array([np.nan]) for name, _h, _u in STUDY_COLUMNS}
    for name in _INTEGER_COLUMNS:
        row[name] = np.array([0], dtype=np.int64)
    row["diverged"] = np.array([1], dtype=np.int64)
    return row


def run_chunk(plan: StudyPlan, start: int, stop: int) -> dict[str, Any]:
    """Run sets ``start .. stop-1`` at once; their figures (:data:`STUDY_COLUMNS`) by name.

    Also ``errors`` (below) and ``cpu_s``, the CPU time the chunk took (its thread's):
    what the study costs whatever else the machine runs.
    """
    cpu = time.thread_time()
    out = _run_span(plan, start, stop)
    out["cpu_s"] = time.thread_time() - cpu
    return out


def _run_span(plan: StudyPlan, start: int, stop: int) -> dict[str, Any]:
    """Run sets ``start .. stop-1`` at once (:func:`run_chunk`).

    A set whose run fails (non-finite state: the law refuses it) would stop its whole
    batch; then every set of the chunk is run alone, and the failing ones are marked
    ``diverged`` (NaN figures), so that what a set gets never depends on its chunk.
    ``errors`` lists ``(set index, message)``.  The preconditions are
    :func:`check_plan`'s: not checked again here.
    """
    if not 0 <= start < stop <= plan.sets:
        raise ValueError(f"chunk [{start}, {stop}) outside the study's {plan.sets} sets")
    scenario = plan.scenario
    columns = plan.columns(start, stop)
    sets = stop - start
    settings = _grid_settings(plan, columns)
    plant = scenario.plant()
    true_plant = None
    if plan.scales:
        params = replace(plant.params, **{a.name: getattr(plant.params, a.name)
                                          * columns[a.column] for a in plan.scales})
        true_plant = replace(plant, params=params)
    metrics = SetMetrics(sets, settings.kb1, settings.kb2, scenario.position_limit,
                         scenario.velocity_limit)
    noise = scenario.noise()
    try:
        simulate(scenario, plan.iterations, settings=settings, batch_shape=(sets,),
                 progress=metrics.add, check=False, keep_signals=False, true_plant=true_plant,
                 noise_seeds=columns["seed"].tolist() if noise.enabled else None,
                 signals=SetMetrics.SIGNALS)
    except ValueError as exc:
        if sets == 1:
            out: dict[str, Any] = _diverged_row()
            out["errors"] = [(start, str(exc))]
            return out
        parts = [_run_span(plan, i, i + 1) for i in range(start, stop)]
        merged: dict[str, Any] = {name: np.concatenate([p[name] for p in parts])
                                  for name, _h, _u in STUDY_COLUMNS}
        merged["errors"] = [e for p in parts for e in p["errors"]]
        return merged
    out = metrics.result()
    out["errors"] = []
    return out


@dataclass
class StudyResult:
    plan: StudyPlan
    columns: dict[str, np.ndarray]   # every set: its inputs and STUDY_COLUMNS
    errors: list[tuple[int, str]]
    wall_time: float
    chunks: int
    cpu_time: float                  # s, summed over the chunks (run_chunk's cpu_s)
    where: str                       # "serial", "LocalCluster(2 workers)", an address

    @property
    def sets(self) -> int:
        return self.plan.sets

    def rows(self) -> list[dict[str, Any]]:
        names = list(self.columns)
        return [{n: self.columns[n][i].item() for n in names} for i in range(self.sets)]


def _chunks(sets: int, chunk: int) -> list[tuple[int, int]]:
    return [(s, min(s + chunk, sets)) for s in range(0, sets, chunk)]


def _dask_client(scheduler: str, workers: int, connect_timeout: float) -> tuple[Any, Any, str]:
    import logging

    from distributed import Client, LocalCluster

    if scheduler == "local":
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None,
                               # a task's error reaches future.result(); the rest (a
                               # heartbeat racing the shutdown) is noise on the console
                               silence_logs=logging.CRITICAL)
        return Client(cluster), cluster, f"LocalCluster ({workers} worker processes)"
    try:
        client = Client(scheduler, timeout=connect_timeout)
    except (OSError, TimeoutError) as exc:
        raise StudyError(f"--scheduler {scheduler!r}: no Dask scheduler answered within "
                         f"{connect_timeout:g} s ({type(exc).__name__}: {exc}); the address must "
                         "be a running scheduler's (dask scheduler prints it)") from None
    count = len(client.scheduler_info().get("workers", {}))
    return client, None, f"{scheduler} ({count} workers)"


def run_study(plan: StudyPlan, chunk: int = 1000, scheduler: str = "local",
              workers: int | None = None, connect_timeout: float = 10.0,
              log: Any = sys.stderr,
              on_chunk: Callable[[int, int, int], None] | None = None) -> StudyResult:
    """Run ``plan`` in chunks of ``chunk`` sets; ``scheduler`` as :func:`parse_scheduler`.

    Progress (chunks done / total, sets per second) goes to ``log`` (None: quiet).
    """
    if int(chunk) != chunk or chunk < 1:
        raise StudyError(f"--chunk {chunk!r} must be a whole number >= 1 (sets per task)")
    workers = default_workers() if workers is None else workers
    if int(workers) != workers or workers < 1:
        raise StudyError(f"--workers {workers!r} must be a whole number >= 1")
    scheduler = parse_scheduler(scheduler)
    check_plan(plan)
    spans = _chunks(plan.sets, int(chunk))
    results: dict[int, dict[str, Any]] = {}
    started = time.perf_counter()

    def done(index: int, result: dict[str, Any]) -> None:
        results[index] = result
        finished = sum(spans[i][1] - spans[i][0] for i in results)
        elapsed = time.perf_counter() - started
        if log is not None:
            print(f"[pm_ilc_study] chunk {len(results)}/{len(spans)} done: {finished}/"
                  f"{plan.sets} sets, {finished / max(elapsed, 1e-9):,.0f} sets/s "
                  f"({elapsed:.1f} s)", file=log, flush=True)
        if on_chunk is not None:
            on_chunk(len(results), len(spans), finished)

    if scheduler == "serial":
        where = "serial (this process)"
        for index, (lo, hi) in enumerate(spans):
            done(index, run_chunk(plan, lo, hi))
    else:
        from distributed import as_completed

        client, cluster, where = _dask_client(scheduler, int(workers), connect_timeout)
        try:
            # every worker imports the law before the clock starts: start-up, not the study
            client.run(importlib.import_module, __name__)
            started = time.perf_counter()
            futures = {client.submit(run_chunk, plan, lo, hi, pure=False): index
                       for index, (lo, hi) in enumerate(spans)}
            for future in as_completed(futures):
                done(futures[future], future.result())
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    wall = time.perf_counter() - started
    columns = plan.columns(0, plan.sets)
    for name, _h, _u in STUDY_COLUMNS:
        columns[name] = np.concatenate([results[i][name] for i in range(len(spans))])
    errors = [e for i in range(len(spans)) for e in results[i]["errors"]]
    cpu = sum(results[i]["cpu_s"] for i in range(len(spans)))
    return StudyResult(plan, columns, errors, wall, len(spans), cpu, where)


def _percentiles(values: np.ndarray, qs: Sequence[float]) -> list[float]:
    finite = values[np.isfinite(values)]
    if not finite.size:
        return [math.nan] * len(qs)
    return [float(v) for v in np.percentile(finite, qs)]


#: (header, function of one group's columns) of the summary table.
SUMMARY: tuple[tuple[str, Callable[[dict[str, np.ndarray]], float]], ...] = (
    ("rms e1 p50 [m]", lambda c: _percentiles(c["final_rms_e1_true"], [50])[0]),
    ("rms e1 p95 [m]", lambda c: _percentiles(c["final_rms_e1_true"], [95])[0]),
    ("rms e1 max [m]", lambda c: _percentiles(c["final_rms_e1_true"], [100])[0]),
    ("margin min", lambda c: _percentiles(c["min_margin"], [0])[0]),
    ("margin p5", lambda c: _percentiles(c["min_margin"], [5])[0]),
    ("margin p50", lambda c: _percentiles(c["min_margin"], [50])[0]),
    ("at barrier", lambda c: float(np.mean(c["barrier_samples"] > 0))),
    ("constraint hit", lambda c: float(np.mean(c["constraint_samples"] > 0))),
    ("diverged", lambda c: float(np.mean(c["diverged"] > 0))),
)


def summary_rows(result: StudyResult, per_grid_point: bool) -> list[tuple[str, int, list[float]]]:
    """(group label, sets, SUMMARY values): every grid point if asked, then all sets."""
    plan, columns = result.plan, result.columns
    groups: list[tuple[str, np.ndarray]] = []
    if per_grid_point and plan.grid:
        index = plan.grid_index()
        for g, point in enumerate(itertools.product(*(a.values for a in plan.grid))):
            label = ", ".join(f"{a.name}={v:g}" for a, v in zip(plan.grid, point))
            groups.append((label, index == g))
    groups.append(("all", np.ones(plan.sets, dtype=bool)))
    out = []
    for label, mask in groups:
        group = {name: values[mask] for name, values in columns.items()}
        out.append((label, int(np.count_nonzero(mask)), [f(group) for _h, f in SUMMARY]))
    return out
