"""Analysis of a recorded trial from its bag alone: the per-iteration table, figures, re-run.

A bag written by ``pm_recorder`` (``bags/<trial>/``) holds every sample of the
loop and, as MCAP metadata records, the scenario it ran (``pm_ilc.scenario``)
and the trial's name (``pm_ilc.trial``).  :func:`load_trial` turns it back
into arrays, one row per learning iteration, without simulating anything:

* ``x1, x2`` from ``joint_states``; ``x1r, x2r, x2r_dot`` from ``reference``;
* ``rms_e1_true`` (the plant's true error) from the true state where the plant was
  simulated (:func:`pm_description.interface.true_state_spec`: ``pm_sim``'s
  ``true_joint_states`` while its noise was on, else ``joint_states``; the plant was
  the simulator when its ``sim_status`` says ``pm_sim``), on the grid of
  ``reference_trajectory``'s t0 (:func:`pm_ilc_controller.metrics.true_error_rms`,
  the function bring-up's ``summary.csv`` uses too); NaN for a rig's bag;
* ``u, u_ilc, u_r, e1, e2, gamma2, sigma, theta_hat_1, theta_hat_2,
  margin_e1, margin_gamma2, barrier_reached`` and the iteration/phase labels
  from ``controller_state``, always by label name
  (:data:`pm_description.interface.CONTROLLER_STATE_FIELDS`), never by index;
* messages matched by header stamp (the sample time);
* learning iterations are the samples labelled ``iteration >= 1``; the lead-in
  (``iteration == 0``) is kept apart as the alignment phase.

The table (:meth:`RecordedTrial.table`) is :func:`pm_ilc_controller.metrics.iteration_metrics`
over those arrays -- the function the offline run and the controller use, so a
lockstep bag gives the offline table of its scenario.  :func:`draw_trial_figures`
and :func:`draw_convergence` draw with :mod:`pm_ilc_tools.figures`.

What a bag may lack, and what is still done
-------------------------------------------
* no footer/summary (the recorder was killed, the file was cut): read with the
  streaming reader up to the last complete chunk, reported as truncated;
* ``reference`` missing: ``x1r = x1 - e1`` and ``x2r = x2 - e2`` (the table
  does not need them; figures do); no re-run (``x2r_dot`` is unknown);
* ``joint_states`` missing: ``x1 = x1r + e1``, ``x2 = x2r + e2``; no re-run;
* both missing: the state-constraint columns are NaN;
* ``controller_state`` missing: nothing learning-related can be computed --
  the bag is refused (:class:`BagAnalysisError`);
* an incomplete last iteration (its last phase sample is not in the bag) is
  reported and left out; every complete iteration is analysed.

:func:`rerun` runs the law (``baselines.make_law``: the trial's ``controller.law``, built from
the stored scenario) on the recorded states and reference, sample by sample as
``controller_node`` does (``alignment_step`` in the lead-in, ``hold_until``
over samples it never answered), and compares with the recorded ``u``,
``u_ilc`` and ``u_r``: a check of the recorded trial against the code.

No rclpy: decoding uses rosbags' type store (:func:`pm_bag.iter_decoded`
with ``backend="rosbags"``), so a bag can be analysed without ROS installed.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from mcap.exceptions import McapError

from pm_description import interface as api
from pm_description.scenario import SIM_NODE, Scenario, ScenarioError, parse_scenario
from pm_description.trajectory import TrajectoryError

from pm_ilc_controller.baselines import make_law
from pm_ilc_controller.preconditions import desired_input_profile
from pm_ilc_controller.metrics import COLUMNS, Limits, iteration_metrics, summary_rows, \
    true_error_rms, write_csv
from pm_bag import bag_info, iter_decoded

__all__ = ["BagAnalysisError", "RecordedTrial", "RerunReport", "load_trial", "rerun",
           "format_rerun", "bag_label", "combined_csv", "draw_trial_figures",
           "draw_convergence", "SIGNAL_OF_LABEL", "REQUIRED_TOPICS", "SCENARIO_METADATA",
           "TRIAL_METADATA"]


#: The metadata records ``pm_recorder`` writes (``recorder_node.SCENARIO_METADATA`` and
#: ``TRIAL_METADATA``; that module imports rclpy, so the names are repeated here and a
#: test keeps them equal).
SCENARIO_METADATA = "pm_ilc.scenario"
TRIAL_METADATA = "pm_ilc.trial"


class BagAnalysisError(Exception):
    """A path that cannot be analysed: not a bag, not a pm-ilc trial, nothing learnable."""


def _topic(spec: api.TopicSpec) -> str:
    return "/" + spec.name.lstrip("/")


STATE_TOPIC = _topic(api.STATE)
REFERENCE_TOPIC = _topic(api.REFERENCE)
CONTROLLER_STATE_TOPIC = _topic(api.CONTROLLER_STATE)
SUMMARY_TOPIC = _topic(api.ITERATION_SUMMARY)
#: The topics the analysis reads (a pm-ilc trial bag has all of them).
REQUIRED_TOPICS = (CONTROLLER_STATE_TOPIC, STATE_TOPIC, REFERENCE_TOPIC, SUMMARY_TOPIC)
TRUE_STATE_TOPIC = _topic(api.TRUE_STATE)
TRAJECTORY_TOPIC = _topic(api.REFERENCE_TRAJECTORY)
SIM_STATUS_TOPIC = _topic(api.SIM_STATUS)
#: What the true error needs besides (rms_e1_true is NaN without them).
TRUE_ERROR_TOPICS = (TRUE_STATE_TOPIC, TRAJECTORY_TOPIC, SIM_STATUS_TOPIC)

#: ``controller_state`` label -> signal name (the names of :data:`simulation.RECORDED_SIGNALS`).
SIGNAL_OF_LABEL: dict[str, str] = {
    "u_kpa": "u",
    "u_ilc_kpa": "u_ilc",
    "u_r_kpa": "u_r",
    "e1_m": "e1",
    "e2_m_per_s": "e2",
    "gamma2_m_per_s": "gamma2",
    "sigma_m_per_s": "sigma",
    "theta_hat_1_per_s2": "theta_hat_1",
    "theta_hat_2_per_s": "theta_hat_2",
    "margin_e1": "margin_e1",
    "margin_gamma2": "margin_gamma2",
    "barrier_reached": "barrier_reached",
    "barrier_clamped": "barrier_clamped",
}
ITERATION_LABEL = "iteration"
SAMPLE_LABEL = "sample"
#: Labels without which no row of the table can be computed.
_ESSENTIAL_LABELS = (ITERATION_LABEL, SAMPLE_LABEL, "u_kpa", "e1_m", "e2_m_per_s",
                     "gamma2_m_per_s")
STATE_SIGNALS = ("x1", "x2")
REFERENCE_SIGNALS = ("x1r", "x2r", "x2r_dot")
#: Every per-sample array of a :class:`RecordedTrial`.
SIGNALS = STATE_SIGNALS + REFERENCE_SIGNALS + tuple(SIGNAL_OF_LABEL.values())
_ERRORS_OF = {"x1": ("x1r", "e1"), "x2": ("x2r", "e2")}  # x = x_r + e


# --------------------------------------------------------------------------------------
# The recorded trial
# --------------------------------------------------------------------------------------

@dataclass
class RecordedTrial:
    """A trial as its bag recorded it.

    ``signals[name][i, k]`` is phase sample ``k`` of the ``i``-th complete
    learning iteration (label ``iterations[i]``), NaN where the bag has no
    ``controller_state`` sample (``present[i, k]`` False).  ``lead_in[name]``
    holds the alignment phase (iteration 0) in stamp order, with its phase
    index in ``lead_in["sample"]``.  ``state_recorded`` / ``reference_recorded``
    mark where x1, x2 / x1r, x2r, x2r_dot come from their own topics (elsewhere
    they are derived from the errors, or NaN).  ``label`` is the bag's folder name
    (:func:`bag_label`); ``trial_metadata`` is the recorder's ``pm_ilc.trial``
    record (trial name, start time, use_sim_time).
    """

    bag: Path
    label: str
    scenario: Scenario
    limits: Limits
    dt: float
    samples: int
    iterations: np.ndarray
    signals: dict[str, np.ndarray]
    present: np.ndarray
    state_recorded: np.ndarray
    reference_recorded: np.ndarray
    lead_in: dict[str, np.ndarray]
    trial_metadata: dict[str, str]
    scenario_path: str
    topic_counts: dict[str, int]
    truncated: bool
    notes: list[str] = field(default_factory=list)
    incomplete_iteration: tuple[int, int] | None = None
    recorded_summary: dict[int, dict[str, float]] = field(default_factory=dict)
    #: rms_e1_true per iteration (:func:`pm_ilc_controller.metrics.true_error_rms`)
    true_errors: dict[int, float] = field(default_factory=dict)

    @property
    def iteration_count(self) -> int:
        """Complete learning iterations analysed."""
        return int(self.iterations.size)

    @property
    def lead_in_samples(self) -> int:
        return int(self.lead_in["sample"].size)

    @property
    def times(self) -> np.ndarray:
        """Time within the period of each phase sample, s."""
        return np.arange(self.samples) * self.dt

    def iteration_signals(self, index: int) -> dict[str, np.ndarray]:
        """Return the recorded samples (missing ones left out) of the ``index``-th iteration."""
        keep = self.present[index]
        return {name: values[index][keep] for name, values in self.signals.items()}

    def table(self) -> list[dict[str, Any]]:
        """Return one :func:`metrics.iteration_metrics` row per complete iteration.

        ``rms_e1_true`` is :attr:`true_errors`' (NaN where the plant's true state is
        unknown).
        """
        rows = [iteration_metrics(self.iteration_signals(i), self.limits, int(label))
                for i, label in enumerate(self.iterations)]
        for row in rows:
            row["rms_e1_true"] = self.true_errors.get(row["iteration"], math.nan)
        return rows

    def energy(self) -> Any:
        """E_i(T) of (9) per complete iteration (:func:`pm_ilc_tools.energy.trial_energy`)."""
        from .energy import trial_energy

        return trial_energy(self.scenario, self.iterations, self.signals, self.lead_in["u"])

    def summary_difference(self, rows: Sequence[Mapping[str, Any]] | None = None
                           ) -> tuple[float, int] | None:
        """Compare :meth:`table` with the controller's own ``iteration_summary``.

        Return the largest relative difference between the two, and over how many
        iterations; None if none compares.

        Only iterations without missing samples compare: over a sample it never
        answered, the controller's summary keeps the previous iteration's values.
        ``rms_e1_true`` does not: the controller never knows the plant's true state.
        """
        rows = self.table() if rows is None else rows
        worst, compared = 0.0, 0
        for i, row in enumerate(rows):
            recorded = self.recorded_summary.get(int(row["iteration"]))
            if recorded is None or not self.present[i].all():
                continue
            compared += 1
            for name, *_ in COLUMNS[1:]:
                if name == "rms_e1_true":
                    continue
                a, b = float(row[name]), recorded.get(name, math.nan)
                if math.isnan(a) and math.isnan(b):
                    continue
                scale = max(abs(a), abs(b), 1e-300)
                worst = max(worst, abs(a - b) / scale if math.isfinite(a - b) else math.inf)
        return (worst, compared) if compared else None


def bag_label(bag: Path) -> str:
    """Return the name a bag goes by in tables and figures: its folder's name.

    For a ``.mcap`` file given directly, the folder's name if the file is the
    folder's ``<folder>_0.mcap``, else the file's stem.
    """
    if bag.is_file() and bag.name == f"{bag.parent.name}_0.mcap":
        return bag.parent.name
    return bag.name if bag.is_dir() else bag.stem


def _scenario_limits(scenario: Scenario) -> Limits:
    settings = scenario.controller()
    return Limits(float(settings.kb1), float(settings.kb2), scenario.position_limit,
                  scenario.velocity_limit)


# --------------------------------------------------------------------------------------
# Opening and checking a bag
# --------------------------------------------------------------------------------------

def _open_bag(bag: Path) -> dict[str, Any]:
    """:func:`bag_info` of ``bag``, or BagAnalysisError saying why it is not a bag."""
    if not bag.exists():
        raise BagAnalysisError(f"{bag}: no such file or folder")
    try:
        info = bag_info(bag)
    except FileNotFoundError as exc:  # a folder without (exactly one) .mcap file
        raise BagAnalysisError(f"{bag}: not a bag ({exc})") from None
    except (OSError, ValueError, EOFError, struct.error, McapError) as exc:
        raise BagAnalysisError(f"{bag}: not an MCAP file ({type(exc).__name__}: {exc})") from None
    if info["profile"] is None:
        raise BagAnalysisError(f"{bag}: not an MCAP file ({info.get('error') or 'no header'})")
    if info["profile"] != "ros2":
        raise BagAnalysisError(f"{bag}: an MCAP file with profile {info['profile']!r}, not a "
                               "ROS 2 bag (profile 'ros2')")
    return info


def _resolve_topics(info: Mapping[str, Any]) -> dict[str, str]:
    """Contract topic -> the bag's topic: exact name, else one namespaced ``/<ns>/<name>``."""
    found: dict[str, str] = {}
    names = list(info["topics"])
    for wanted in REQUIRED_TOPICS + TRUE_ERROR_TOPICS:
        if wanted in info["topics"]:
            found[wanted] = wanted
            continue
        candidates = [n for n in names if n.endswith(wanted)]
        if len(candidates) == 1:
            found[wanted] = candidates[0]
    return found


def _describe_topics(info: Mapping[str, Any]) -> str:
    if not info["topics"]:
        return "no topics"
    return ", ".join(f"{name} ({t['type']}, {t['message_count']})"
                     for name, t in info["topics"].items())


def _stored_scenario(bag: Path, info: Mapping[str, Any]) -> tuple[Scenario | None, str]:
    """Return the scenario of the bag's ``pm_ilc.scenario`` record and its recorded path.

    None when the bag has no such record (not written by ``pm_recorder``).
    """
    record = info["metadata"].get(SCENARIO_METADATA)
    if record is None:
        return None, ""
    text, path = record.get("yaml", ""), record.get("path", "")
    if not text.strip():
        raise BagAnalysisError(
            f"{bag}: its {SCENARIO_METADATA} record holds no scenario YAML (the recorder ran "
            f"without scenario_file; path recorded: {path!r}): kb1, kb2, ks1, ks2 are unknown")
    try:
        scenario = parse_scenario(text, source_path=Path(path) if path else None,
                                  extra_sections=("pm_recorder", "pm_bringup"))
        scenario.controller()
    except ScenarioError as exc:
        raise BagAnalysisError(f"{bag}: the scenario stored in the bag is refused: {exc}") from None
    return scenario, path


def _period_samples(bag: Path, scenario: Scenario) -> int:
    try:
        return scenario.reference().samples
    except (ScenarioError, TrajectoryError, OSError) as exc:
        raise BagAnalysisError(f"{bag}: the stored scenario's reference cannot be built, so the "
                               f"samples per period are unknown: {exc}") from None


# --------------------------------------------------------------------------------------
# Decoding
# --------------------------------------------------------------------------------------

def _stamp(message: Any) -> int:
    stamp = message.header.stamp
    return int(stamp.sec) * api.NANOSECONDS_PER_SECOND + int(stamp.nanosec)


@dataclass
class _Decoded:
    """Per-topic samples keyed by header stamp, straight from the bag."""

    states: dict[int, tuple[float, float]] = field(default_factory=dict)
    references: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    # controller_state: stamp -> (label layout, values)
    law: dict[int, tuple[tuple[str, ...], np.ndarray]] = field(default_factory=dict)
    summaries: dict[int, dict[str, float]] = field(default_factory=dict)
    true_states: dict[int, float] = field(default_factory=dict)   # stamp -> true x1
    t0_ns: int | None = None          # the first reference_trajectory's stamp
    simulated: bool = False           # a sim_status of pm_sim was recorded
    problems: list[str] = field(default_factory=list)
    #: topic -> stamps (iterations, for the summaries) that came twice with different
    #: contents: two publishers' worth of samples, a second trial's (a resend is identical)
    conflicts: dict[str, int] = field(default_factory=dict)
    #: joint_states stamps recorded more than once with the same contents
    repeated_states: int = 0
    #: the bag's joint_states topic when those are too many for one trial ('' if not)
    repeated_topic: str = ""


def _same(a: Any, b: Any) -> bool:
    """Return True when two decoded samples are the same (NaN equal to NaN)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return bool(np.array_equal(a, b, equal_nan=True))
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return bool(a == b or (a != a and b != b))


def _put(decoded: _Decoded, table: dict[int, Any], key: int, value: Any, topic: str) -> bool:
    """Store one sample; a second, different one at the same key counts as a conflict.

    Return True when the key was there already.
    """
    old = table.get(key)
    if old is not None and not _same(old, value):
        decoded.conflicts[topic] = decoded.conflicts.get(topic, 0) + 1
    table[key] = value
    return old is not None


#: identical repeats of joint_states stamps a trial can hold: a lockstep plant resends the
#: awaited sample once to each new controller (a restart); two plants repeat them all
REPEATED_STATES_FRACTION = 0.01


def _decode(bag: Path, topics: Mapping[str, str]) -> _Decoded:
    decoded = _Decoded()
    wanted = {bag_topic: contract for contract, bag_topic in topics.items()}
    joint_index: dict[tuple[str, ...], int] = {}
    bad_joint = 0
    for item in iter_decoded(bag, list(wanted), backend="rosbags"):
        contract = wanted[item.topic]
        msg = item.message
        if contract == CONTROLLER_STATE_TOPIC:
            # not checked for conflicts: a restarted controller answers a resent sample anew
            decoded.law[_stamp(msg)] = (tuple(msg.name), np.asarray(msg.position, dtype=float))
        elif contract == STATE_TOPIC:
            names = tuple(msg.name)
            j = joint_index.get(names)
            if j is None:
                j = joint_index[names] = names.index(api.JOINT_NAME) if api.JOINT_NAME in \
                    names else -1
            if j < 0 or len(msg.position) <= j or len(msg.velocity) <= j:
                bad_joint += 1
                continue
            decoded.repeated_states += _put(decoded, decoded.states, _stamp(msg), (
                float(msg.position[j]), float(msg.velocity[j])), item.topic)
        elif contract == REFERENCE_TOPIC:
            if len(msg.points) != 1:
                continue
            point = msg.points[0]
            _put(decoded, decoded.references, _stamp(msg), (
                float(point.positions[0]), float(point.velocities[0]),
                float(point.accelerations[0])), item.topic)
        elif contract == SUMMARY_TOPIC:
            for row in summary_rows(msg.status):
                _put(decoded, decoded.summaries, int(row[ITERATION_LABEL]), row, item.topic)
        elif contract == TRUE_STATE_TOPIC:
            if list(msg.name) == [api.JOINT_NAME] and len(msg.position) == 1:
                _put(decoded, decoded.true_states, _stamp(msg), float(msg.position[0]),
                     item.topic)
        elif contract == TRAJECTORY_TOPIC:
            if decoded.t0_ns is None:
                decoded.t0_ns = _stamp(msg)
        elif contract == SIM_STATUS_TOPIC:
            decoded.simulated |= any(status.name == SIM_NODE for status in msg.status)
    if decoded.repeated_states > REPEATED_STATES_FRACTION * max(1, len(decoded.states)):
        decoded.repeated_topic = topics.get(STATE_TOPIC, STATE_TOPIC)
    if bad_joint:
        decoded.problems.append(f"{bad_joint} {STATE_TOPIC} messages have no joint "
                                f"{api.JOINT_NAME!r} with position and velocity: ignored")
    return decoded


def _true_errors(decoded: _Decoded, scenario: Scenario, samples: int) -> tuple[dict[int, float],
                                                                               str]:
    """Return rms_e1_true per iteration from the bag's true state, and a note if it has none.

    The true state is the one :func:`pm_description.interface.true_state_spec` names
    for the trial's plant (simulated: ``plant: sim`` in the trial's metadata, or without
    it a ``pm_sim`` ``sim_status`` in the bag) and
    its stored scenario's noise.
    """
    spec = api.true_state_spec(decoded.simulated, scenario.noise().enabled)
    if spec is None:
        return {}, ("rms_e1_true is NaN: the plant was no simulator (no pm_sim "
                    f"{SIM_STATUS_TOPIC}), its true state is unknown")
    if decoded.t0_ns is None:
        return {}, f"rms_e1_true is NaN: no {TRAJECTORY_TOPIC} in the bag (t0 unknown)"
    true = (decoded.true_states if spec is api.TRUE_STATE
            else {stamp: x[0] for stamp, x in decoded.states.items()})
    if not true:
        return {}, f"rms_e1_true is NaN: no {_topic(spec)} in the bag"
    stamps = np.fromiter(true, dtype=np.int64, count=len(true))
    x1 = np.fromiter(true.values(), dtype=float, count=len(true))
    dt_ns = api.sample_period_ns(scenario.sample_rate)
    x1r = scenario.reference().x1[:samples]
    return true_error_rms(stamps, x1, decoded.t0_ns, dt_ns, x1r), ""


@dataclass
class _LawColumns:
    """``controller_state`` in stamp order, one array per label (NaN where a message lacks it)."""

    stamps: np.ndarray
    columns: dict[str, np.ndarray]
    missing_labels: list[str]  # labels some message layout lacks
    malformed: int  # messages whose name and position differ in length (all NaN)


def _law_columns(law: Mapping[int, tuple[tuple[str, ...], np.ndarray]]) -> _LawColumns:
    """controller_state as columns by label name.

    Messages are grouped by label layout, so each layout's label -> index map
    is computed once and its values are taken column-wise.
    """
    items = sorted(law.items())
    stamps = np.array([stamp for stamp, _ in items], dtype=np.int64)
    labels = (ITERATION_LABEL, SAMPLE_LABEL) + tuple(SIGNAL_OF_LABEL)
    columns = {label: np.full(stamps.size, np.nan) for label in labels}
    by_layout: dict[tuple[str, ...], list[int]] = {}
    malformed = 0
    for row, (_, (layout, values)) in enumerate(items):
        if values.size != len(layout):
            malformed += 1
            continue
        by_layout.setdefault(layout, []).append(row)
    missing: set[str] = set()
    for layout, rows in by_layout.items():
        values = np.array([items[row][1][1] for row in rows])
        index = {name: j for j, name in enumerate(layout)}
        for label in labels:
            if label in index:
                columns[label][rows] = values[:, index[label]]
            else:
                missing.add(label)
    return _LawColumns(stamps, columns, sorted(missing), malformed)


# --------------------------------------------------------------------------------------
# load_trial
# --------------------------------------------------------------------------------------

def _check_trial_bag(bag: Path, info: Mapping[str, Any], topics: Mapping[str, str]
                     ) -> tuple[Scenario, str, list[str]]:
    """Return the stored scenario, its recorded path and notes on what the bag lacks.

    Raises :class:`BagAnalysisError` for a bag that is not a pm-ilc trial
    (no ``pm_ilc.scenario`` record) or has no ``controller_state``.
    """
    scenario, scenario_path = _stored_scenario(bag, info)
    missing_topics = [t for t in REQUIRED_TOPICS if t not in topics]
    lacking_topics = f"no topic {', '.join(missing_topics)}" if missing_topics else ""
    if scenario is None:
        raise BagAnalysisError(
            f"{bag}: not a pm-ilc trial bag (not written by pm_recorder): no "
            f"{SCENARIO_METADATA} metadata record, so kb1, kb2, ks1, ks2 and the period are "
            "unknown" + (f"; {lacking_topics}" if lacking_topics else "")
            + f". It holds {_describe_topics(info)}")
    if CONTROLLER_STATE_TOPIC not in topics:
        raise BagAnalysisError(
            f"{bag}: {lacking_topics}: nothing learning-related (iterations, e1, gamma2, u) "
            f"can be computed without {CONTROLLER_STATE_TOPIC}. It holds "
            f"{_describe_topics(info)}")
    notes: list[str] = []
    if not info["complete"]:
        notes.append(f"truncated: the MCAP has no summary/footer ({info.get('error') or 'cut'}); "
                     f"read with the streaming reader up to byte {info.get('valid_bytes')}, "
                     f"{info['message_count']} messages")
    if bag.is_dir() and not (bag / "metadata.yaml").is_file():
        notes.append("metadata.yaml is missing (`python -m pm_bag "
                     f"recover {bag}` rebuilds the bag)")
    consequences = {
        STATE_TOPIC: "x1, x2 derived as x1r + e1, x2r + e2; no --rerun",
        REFERENCE_TOPIC: "x1r, x2r derived as x1 - e1, x2 - e2; no --rerun (x2r_dot unknown)",
        SUMMARY_TOPIC: "no cross-check against the controller's own table",
    }
    notes += [f"no {topic} in the bag: {consequences[topic]}" for topic in missing_topics]
    return scenario, scenario_path, notes


@dataclass
class _PerStamp:
    """Every signal at each ``controller_state`` stamp (stamp order)."""

    stamps: np.ndarray
    signals: dict[str, np.ndarray]  # SIGNALS, plus "iteration" and "sample"
    state_recorded: np.ndarray  # x1, x2 from joint_states (else derived or NaN)
    reference_recorded: np.ndarray  # x1r, x2r, x2r_dot from reference (else derived or NaN)


def _per_stamp(decoded: _Decoded, law: _LawColumns) -> _PerStamp:
    """controller_state joined with joint_states and reference by header stamp.

    Where one of x, x_r is missing it is derived from the other and the error
    (``x = x_r + e``); where both are, it stays NaN.
    """
    stamps = law.stamps
    state = np.array([decoded.states.get(t, (math.nan,) * 2) for t in stamps.tolist()],
                     dtype=float).reshape(-1, 2)
    reference = np.array([decoded.references.get(t, (math.nan,) * 3) for t in stamps.tolist()],
                         dtype=float).reshape(-1, 3)
    signals = {name: law.columns[label] for label, name in SIGNAL_OF_LABEL.items()}
    signals.update(x1=state[:, 0], x2=state[:, 1], x1r=reference[:, 0], x2r=reference[:, 1],
                   x2r_dot=reference[:, 2], iteration=law.columns[ITERATION_LABEL],
                   sample=law.columns[SAMPLE_LABEL])
    state_ok = ~np.isnan(state).any(axis=1)
    reference_ok = ~np.isnan(reference).any(axis=1)
    for x, (xr, e) in _ERRORS_OF.items():
        signals[x] = np.where(state_ok, signals[x], signals[xr] + signals[e])
        signals[xr] = np.where(reference_ok, signals[xr], signals[x] - signals[e])
    return _PerStamp(stamps, signals, state_ok, reference_ok)


@dataclass
class _Iterations:
    """The learning samples arranged (iteration, phase sample)."""

    labels: np.ndarray
    signals: dict[str, np.ndarray]
    present: np.ndarray
    state_recorded: np.ndarray
    reference_recorded: np.ndarray
    incomplete: tuple[int, int] | None  # (label, samples) of a last iteration left out

    def drop_last(self) -> None:
        self.labels, self.present = self.labels[:-1], self.present[:-1]
        self.state_recorded = self.state_recorded[:-1]
        self.reference_recorded = self.reference_recorded[:-1]
        self.signals = {name: values[:-1] for name, values in self.signals.items()}


def _learning_iterations(bag: Path, data: _PerStamp, samples: int) -> _Iterations:
    """Return the samples labelled iteration >= 1, by (iteration, phase).

    An incomplete last iteration is left out.
    """
    iteration, phase = data.signals["iteration"], data.signals["sample"]
    learning = iteration >= 1
    bad_phase = learning & ~((phase >= 0) & (phase < samples) & (phase == np.round(phase)))
    if bad_phase.any():
        first = int(np.flatnonzero(bad_phase)[0])
        raise BagAnalysisError(f"{bag}: {CONTROLLER_STATE_TOPIC} at stamp "
                               f"{int(data.stamps[first])} ns has sample = {phase[first]!r}, "
                               f"outside 0..{samples - 1} of the stored scenario's period")
    labels = np.unique(iteration[learning]).astype(int)
    shape = (labels.size, samples)
    result = _Iterations(labels, {name: np.full(shape, np.nan) for name in SIGNALS},
                         np.zeros(shape, dtype=bool), np.zeros(shape, dtype=bool),
                         np.zeros(shape, dtype=bool), None)
    for i, label in enumerate(labels):
        rows = np.flatnonzero(iteration == label)
        k = phase[rows].astype(int)
        result.present[i, k] = True
        result.state_recorded[i, k] = data.state_recorded[rows]
        result.reference_recorded[i, k] = data.reference_recorded[rows]
        for name in SIGNALS:
            result.signals[name][i, k] = data.signals[name][rows]
    if labels.size and not result.present[-1, -1]:
        result.incomplete = (int(labels[-1]), int(result.present[-1].sum()))
        result.drop_last()
    return result


def _gap_notes(iterations: _Iterations, lead_in: Mapping[str, np.ndarray],
               topics: Mapping[str, str], samples: int) -> list[str]:
    """List what the analysed samples lack.

    Unmatched stamps, missing samples, missing iterations.
    """
    notes = []
    if iterations.incomplete is not None:
        label, count = iterations.incomplete
        notes.append(f"iteration {label} is incomplete ({count} of {samples} samples in the "
                     "bag): left out; only complete iterations are analysed")
    for topic, recorded, lead_recorded in (
            (STATE_TOPIC, iterations.state_recorded, lead_in["state_recorded"]),
            (REFERENCE_TOPIC, iterations.reference_recorded, lead_in["reference_recorded"])):
        unmatched = int((iterations.present & ~recorded).sum() + (~lead_recorded).sum())
        if topic in topics and unmatched:
            notes.append(f"{unmatched} {CONTROLLER_STATE_TOPIC} samples have no {topic} sample "
                         "of the same stamp: derived from the errors there")
    labels = iterations.labels
    for i, label in enumerate(labels):
        gaps = samples - int(iterations.present[i].sum())
        if gaps:
            notes.append(f"iteration {label}: {gaps} of {samples} samples have no "
                         f"{CONTROLLER_STATE_TOPIC} (analysed without them)")
    if labels.size:
        skipped = np.setdiff1d(np.arange(labels[0], labels[-1] + 1), labels).tolist()
        if skipped:
            notes.append(f"iterations {skipped} have no {CONTROLLER_STATE_TOPIC} sample at all")
    return notes


def load_trial(bag: Path | str) -> RecordedTrial:
    """Read a pm-ilc trial bag into a :class:`RecordedTrial` (see the module docstring).

    Raises :class:`BagAnalysisError` for a path that is not a bag, a bag not
    written by ``pm_recorder`` (no ``pm_ilc.scenario`` record), one without
    ``controller_state`` or its essential labels, and one without a complete
    learning iteration.
    """
    bag = Path(bag)
    info = _open_bag(bag)
    topics = _resolve_topics(info)
    scenario, scenario_path, notes = _check_trial_bag(bag, info, topics)
    samples = _period_samples(bag, scenario)
    decoded = _decode(bag, topics)
    if decoded.conflicts or decoded.repeated_topic:
        found = [f"{count} {'iterations' if topic.endswith(SUMMARY_TOPIC) else 'stamps'} of "
                 f"{topic} came twice with different contents"
                 for topic, count in sorted(decoded.conflicts.items())]
        if decoded.repeated_topic:
            found.append(f"{decoded.repeated_states} stamps of {decoded.repeated_topic} came "
                         "twice with the same contents")
        raise BagAnalysisError(
            f"{bag}: holds a second trial's messages: {'; '.join(found)} (two publishers: "
            "another trial on the same domain and namespace?); nothing of it can be trusted")
    notes += decoded.problems
    law = _law_columns(decoded.law)
    lacking = [label for label in _ESSENTIAL_LABELS if label in law.missing_labels]
    if lacking:
        raise BagAnalysisError(f"{bag}: {CONTROLLER_STATE_TOPIC} lacks the labels {lacking} "
                               "(see pm_description.interface.CONTROLLER_STATE_FIELDS)")
    if "barrier_clamped" in law.missing_labels and "barrier_reached" not in law.missing_labels:
        # A bag from before the clamp flag: its barrier_samples count the samples at or past
        # the barrier, the controller's summary of then counted the same.
        law.missing_labels.remove("barrier_clamped")
        law.columns["barrier_clamped"] = law.columns["barrier_reached"].copy()
        notes.append(f"{CONTROLLER_STATE_TOPIC} has no barrier_clamped label (recorded before "
                     "it): barrier_samples counts the samples at or past the barrier")
    if law.missing_labels:
        notes.append(f"{CONTROLLER_STATE_TOPIC} lacks the labels {law.missing_labels}: NaN")
    if law.malformed:
        notes.append(f"{law.malformed} {CONTROLLER_STATE_TOPIC} messages with a different "
                     "number of names and values: ignored")
    # The recorder stores the plant in the trial's metadata (written first: a truncated bag
    # keeps it); a bag without it is judged by a pm_sim sim_status.
    plant = info["metadata"].get(TRIAL_METADATA, {}).get("plant", "")
    if plant in ("sim", "rig"):
        decoded.simulated = plant == "sim"
    true_errors, true_note = _true_errors(decoded, scenario, samples)
    notes += [true_note] if true_note else []
    data = _per_stamp(decoded, law)
    lead = data.signals["iteration"] == 0
    lead_in = {name: data.signals[name][lead] for name in SIGNALS}
    lead_in.update(sample=data.signals["sample"][lead].astype(int), stamp=data.stamps[lead],
                   state_recorded=data.state_recorded[lead],
                   reference_recorded=data.reference_recorded[lead])
    iterations = _learning_iterations(bag, data, samples)
    notes += _gap_notes(iterations, lead_in, topics, samples)
    if not iterations.labels.size:
        incomplete = iterations.incomplete
        raise BagAnalysisError(
            f"{bag}: no complete learning iteration in the bag ({int(lead.sum())} lead-in "
            "samples" + (f", iteration {incomplete[0]} with {incomplete[1]} of {samples} "
                         "samples" if incomplete else "") + ")"
            + ("; the bag is truncated" if not info["complete"] else ""))
    return RecordedTrial(
        bag=bag, label=bag_label(bag), scenario=scenario, limits=_scenario_limits(scenario),
        dt=1.0 / scenario.sample_rate, samples=samples, iterations=iterations.labels,
        signals=iterations.signals, present=iterations.present,
        state_recorded=iterations.state_recorded,
        reference_recorded=iterations.reference_recorded, lead_in=lead_in,
        trial_metadata=dict(info["metadata"].get(TRIAL_METADATA, {})),
        scenario_path=scenario_path,
        topic_counts={name: t["message_count"] for name, t in info["topics"].items()},
        truncated=not info["complete"], notes=notes,
        incomplete_iteration=iterations.incomplete, recorded_summary=decoded.summaries,
        true_errors=true_errors)


# --------------------------------------------------------------------------------------
# Re-run of the law on the recorded samples
# --------------------------------------------------------------------------------------

RERUN_OUTPUTS = ("u", "u_ilc", "u_r")


@dataclass(frozen=True)
class RerunReport:
    """Max |re-run - recorded| of u, u_ilc, u_r (kPa) per iteration (0 = the lead-in)."""

    rows: list[dict[str, Any]]

    @property
    def max_difference(self) -> float:
        return max((max(r[name] for name in RERUN_OUTPUTS) for r in self.rows), default=0.0)


def rerun(trial: RecordedTrial) -> RerunReport:
    """Run the law on the recorded states and reference, as the controller did, and compare.

    The law (the trial's ``controller.law``, built by ``baselines.make_law``)
    is built from the stored scenario's controller settings; the lead-in
    samples go through :meth:`BlfIlcLaw.alignment_step`, each learning iteration
    through ``start_iteration`` / ``step`` / ``finish_iteration``, and samples
    the controller never answered (no ``controller_state``) through
    :meth:`BlfIlcLaw.hold_until`, as ``controller_node`` does.  Raises
    :class:`BagAnalysisError` when the inputs the law needs are not all in the bag.
    """
    missing = []
    if not (trial.state_recorded[trial.present].all() and trial.lead_in["state_recorded"].all()):
        missing.append(STATE_TOPIC)
    if not (trial.reference_recorded[trial.present].all()
            and trial.lead_in["reference_recorded"].all()):
        missing.append(REFERENCE_TOPIC)
    if missing:
        raise BagAnalysisError(f"{trial.bag}: re-run needs {' and '.join(missing)} at every "
                               "sample the controller answered; the bag lacks some or all")
    first = int(trial.iterations[0])
    if first != 1 or (np.diff(trial.iterations) != 1).any():
        raise BagAnalysisError(
            f"{trial.bag}: re-run needs iterations 1, 2, ... in sequence (the learned input "
            f"carries over); the bag has {trial.iterations.tolist()}")
    # The law the trial ran (controller.law: the paper's or a baseline), as the node builds it.
    law = make_law(trial.scenario.controller(), trial.samples, sample_period=trial.dt)
    rows = []
    lead = trial.lead_in
    if lead["sample"].size:
        out = np.empty((lead["sample"].size, len(RERUN_OUTPUTS)))
        for j, (x1, x2, x1r, x2r, acc) in enumerate(zip(
                *(lead[name].tolist() for name in STATE_SIGNALS + REFERENCE_SIGNALS))):
            sample = law.alignment_step(x1, x2, x1r, x2r, acc)
            out[j] = [getattr(sample, name) for name in RERUN_OUTPUTS]
        rows.append(_difference_row(0, out, np.column_stack([lead[n] for n in RERUN_OUTPUTS]),
                                    0))
    s = trial.signals
    for i, label in enumerate(trial.iterations.tolist()):
        ks = np.flatnonzero(trial.present[i])
        out = np.empty((ks.size, len(RERUN_OUTPUTS)))
        held = 0
        law.start_iteration()
        inputs = zip(ks.tolist(), *(s[name][i, ks].tolist()
                                    for name in STATE_SIGNALS + REFERENCE_SIGNALS))
        for j, (k, x1, x2, x1r, x2r, acc) in enumerate(inputs):
            if k > law.visited:
                held += law.hold_until(k)
            sample = law.step(k, x1, x2, x1r, x2r, acc)
            out[j] = [getattr(sample, name) for name in RERUN_OUTPUTS]
        if law.visited < trial.samples:
            held += law.hold_until(trial.samples)
        law.finish_iteration()
        recorded = np.column_stack([s[name][i, ks] for name in RERUN_OUTPUTS])
        rows.append(_difference_row(label, out, recorded, held))
    return RerunReport(rows)


def _difference_row(iteration: int, rerun_values: np.ndarray, recorded: np.ndarray,
                    held: int) -> dict[str, Any]:
    diff = np.abs(rerun_values - recorded)
    row: dict[str, Any] = {"iteration": iteration, "samples": int(diff.shape[0]), "held": held}
    for j, name in enumerate(RERUN_OUTPUTS):
        row[name] = float(np.max(diff[:, j])) if diff.size else 0.0
    return row


def format_rerun(report: RerunReport, title: str = "") -> str:
    """Format the re-run report as a fixed-width table."""
    lines = [title] if title else []
    lines.append(f"{'iter':>5}  {'samples':>7}  {'held':>5}  "
                 + "  ".join(f"{'max|d' + name + '|':>12}" for name in RERUN_OUTPUTS))
    lines.append(f"{'':>5}  {'':>7}  {'':>5}  "
                 + "  ".join(f"{'[kPa]':>12}" for _ in RERUN_OUTPUTS))
    for row in report.rows:
        name = "lead" if row["iteration"] == 0 else str(row["iteration"])
        lines.append(f"{name:>5}  {row['samples']:>7}  {row['held']:>5}  "
                     + "  ".join(f"{row[n]:>12.3e}" for n in RERUN_OUTPUTS))
    return "\n".join(lines)


# --------------------------------------------------------------------------------------
# Tables and figures of several trials
# --------------------------------------------------------------------------------------

def combined_csv(tables: Mapping[str, Sequence[Mapping[str, Any]]], path: Path | None = None,
                 ) -> str:
    """Return the tables of several trials as one CSV with a leading ``trial`` column.

    Each trial's block is :func:`metrics.write_csv` with ``extra={"trial": ...}``;
    the header is written once.
    """
    blocks = [write_csv(rows, extra={"trial": label}) for label, rows in tables.items()]
    text = blocks[0] + "".join(block.split("\n", 1)[1] for block in blocks[1:]) if blocks else ""
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return text


def draw_convergence(tables: Mapping[str, Sequence[Mapping[str, Any]]], path: Path) -> Path:
    """RMS and max |e1| per iteration (log axis), every trial in one figure."""
    from . import figures  # matplotlib only when drawing

    series = {label: {name: [row[name] for row in rows]
                      for name in ("iteration", "rms_e1", "max_e1")}
              for label, rows in tables.items()}
    title = ("learning convergence -- " + ", ".join(tables)) if len(tables) <= 3 else \
        f"learning convergence -- {len(tables)} trials"
    return figures.convergence(series, path, title)


def draw_trial_figures(trial: RecordedTrial, out_dir: Path) -> list[Path]:
    """Fig. 3/4 (errors), Fig. 5/6 (control, first and last iteration), the states, E_i(T).

    The same figure functions as ``pm_ilc_offline``; ``u_d`` (the desired input
    of the scenario's plant model) is drawn when the model can be built.
    """
    from . import figures  # matplotlib only when drawing

    s = trial.signals
    t = trial.times
    first, last = 0, trial.iteration_count - 1
    kb = f"kb1 = {trial.limits.kb1:g} m, kb2 = {trial.limits.kb2:g} m/s"
    name = f"{trial.label} ({trial.scenario.name})"
    try:
        u_desired = desired_input_profile(trial.scenario.plant(), trial.scenario.reference())
    except (ScenarioError, TrajectoryError, OSError):
        u_desired = None
    return [
        figures.error_profiles(t, s["e1"], s["e2"], s["gamma2"], trial.limits.kb1,
                               trial.limits.kb2, out_dir / "fig_errors.png", f"{name}, {kb}"),
        figures.control_profile(t, s["u"][first], s["u_ilc"][first], s["u_r"][first],
                                int(trial.iterations[first]), out_dir / "fig_control_first.png",
                                name, u_desired),
        figures.control_profile(t, s["u"][last], s["u_ilc"][last], s["u_r"][last],
                                int(trial.iterations[last]), out_dir / "fig_control_last.png",
                                name, u_desired),
        figures.states_with_constraints(t, s["x1"], s["x2"], s["x1r"], s["x2r"],
                                        trial.limits.ks1, trial.limits.ks2,
                                        out_dir / "fig_states.png", name),
        figures.energy({trial.label: trial.energy()}, out_dir / "fig_energy.png",
                       f"composite energy (9) -- {name}"),
    ]
