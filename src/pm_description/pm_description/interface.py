"""The interface contract of the stack, as pure data: one source of truth.

Imported by every node, the hardware driver and every tool.  No rclpy
(:mod:`pm_ros_common` turns it into rclpy objects).

Who publishes what (topic names are relative to the namespace, so a namespace or
remap moves them all; services are private to their node, ``~/``)::

    plant (pm_sim, or a valve/sensor driver)
        pub  joint_states         sensor_msgs/JointState   1 kHz  x1 [m], x2 [m/s]
        pub  pressure             sensor_msgs/FluidPressure 1 kHz  measured P [Pa]
        pub  /clock               rosgraph_msgs/Clock      1 kHz  lockstep only
        pub  sim_status           diagnostic_msgs/DiagnosticArray 1 Hz
        pub  pm_sim/true_joint_states  sensor_msgs/JointState  1 kHz  pm_sim with
                                  sensor noise only: the plant's own x1, x2
        sub  pressure_command     sensor_msgs/FluidPressure        commanded P [Pa]
        sub  reference_trajectory (to learn when the trial ends)
    pm_reference
        pub  reference_trajectory trajectory_msgs/JointTrajectory  latched, once
        pub  reference            trajectory_msgs/JointTrajectory  one point per state
        sub  joint_states
    pm_ilc_controller
        pub  pressure_command, controller_state (1 kHz), iteration_summary (per iteration)
        pub  controller_status    diagnostic_msgs/DiagnosticArray  on change + 1 Hz
        srv  ~/reset_fault        std_srvs/Trigger   clears a latched fault (private:
                                  <ns>/pm_ilc_controller/reset_fault)
        sub  joint_states, reference_trajectory, sim_status (plant faults)

Faults: a plant (simulator or driver) reports a fault it cannot fix itself (a
board fault, a dead sensor link) as a ``sim_status`` status of level ERROR, at
once, not only at its 1 Hz beat; the controller latches it like its own faults
(commands the safe pressure, says why on ``controller_status``) until
``reset_fault``.  A plant that loses its sensor stops publishing
``joint_states``; the controller's watchdog then commands the safe pressure.

Units (REP 103): SI.  Positions are the normalized contraction
``x = x_s - x0`` (m, 0 at the equilibrium under P0), velocities m/s, pressures
**absolute, in Pa** on every topic.  Only the pure law speaks kPa
(``u = P - P0``); :func:`command_to_pressure` / :func:`pressure_to_command`
convert.

Timing: the plant stamps sample k with ``epoch + k dt`` exactly (integer
nanoseconds), in both clock modes; a command answers a state by carrying that
state's stamp.  ``reference_trajectory`` carries the lead-in (points with
negative ``time_from_start``) and one period (``0 <= time_from_start < T``);
its header stamp is ``t0``, the start of learning iteration 1, so sample
stamp ``t`` is learning sample ``n = (t - t0) / dt``: iteration ``n // N + 1``,
phase ``k = n % N``; ``n < 0`` is the alignment phase.
"""

from __future__ import annotations

from dataclasses import dataclass

from .rig import JOINT_NAME

__all__ = [
    "JOINT_NAME", "QosSpec", "TopicSpec", "STATE", "PRESSURE", "PRESSURE_COMMAND", "CLOCK",
    "SIM_STATUS", "TRUE_STATE", "true_state_spec", "REFERENCE_TRAJECTORY", "REFERENCE",
    "CONTROLLER_STATE",
    "ITERATION_SUMMARY", "CONTROLLER_STATUS", "ServiceSpec", "RESET_FAULT", "SERVICES",
    "CONTROLLER_MODES", "LEVEL_OK", "LEVEL_WARN", "LEVEL_ERROR", "PLANT_FAULT_LEVEL",
    "REFERENCE_LIVELINESS_LEASE", "TOPICS",
    "CONTROLLER_STATE_FIELDS", "NANOSECONDS_PER_SECOND",
    "PA_PER_KPA", "command_to_pressure", "pressure_to_command", "sample_period_ns",
    "PRESSURE_FRAME", "LOOP_TOPICS", "LOOP_HISTORY_DEPTH", "LOOP_CONSUMER_QOS", "markdown",
]

NANOSECONDS_PER_SECOND = 1_000_000_000
PA_PER_KPA = 1000.0
PRESSURE_FRAME = "pm_muscle_link"


@dataclass(frozen=True)
class QosSpec:
    """A QoS profile as plain data (values are rclpy's policy names)."""

    reliability: str = "reliable"      # reliable | best_effort
    durability: str = "volatile"       # volatile | transient_local
    history: str = "keep_last"
    depth: int = 10
    #: automatic liveliness lease [s] the publisher offers (0 = infinite): a reader
    #: asking for a lease of at least this learns within it that the writer died.
    liveliness_lease: float = 0.0


@dataclass(frozen=True)
class ServiceSpec:
    name: str               # private to the server node: "~/reset_fault"
    type_name: str          # rosidl form, e.g. "std_srvs/srv/Trigger"
    server: str             # the server's node name (scenario.CONTROLLER_NODE)
    description: str

    def client_name(self, server_node: str | None = None) -> str:
        """Return the name a client in the server's namespace calls: ``<node>/<service>``.

        ``~/`` expands to the *caller's* node name, so a client cannot use
        :attr:`name` itself; ``server_node`` (default :attr:`server`) is the node
        serving it, as ``<node>/set_parameters`` is addressed.
        """
        return f"{server_node or self.server}/{self.name.removeprefix('~/')}"


@dataclass(frozen=True)
class TopicSpec:
    name: str
    type_name: str          # rosidl form, e.g. "sensor_msgs/msg/JointState"
    qos: QosSpec
    publisher: str
    rate: str
    units: str
    description: str


# Reliable with a 10 s history: a reliable KEEP_LAST writer overwrites samples a
# slow reader (the recorder, a loaded machine) has not acknowledged yet, so the
# depth is what a reader may lag before anything is lost.  1000 (1 s) lost 207
# samples of a 100-iteration lockstep soak once the loop ran faster than the
# recorder (the loop's nodes on CDR templates, the recorder not).
LOOP_HISTORY_DEPTH = 10000
_LOOP_QOS = QosSpec("reliable", "volatile", "keep_last", LOOP_HISTORY_DEPTH)
#: What the loop's own consumers subscribe with (the controller's joint_states, the
#: plant's pressure_command): only the newest sample, so a consumer that falls
#: behind answers the present instead of working through a queue of stale
#: samples.  In lockstep one sample is in flight, so nothing is dropped.
LOOP_CONSUMER_QOS = QosSpec("reliable", "volatile", "keep_last", 1)
_LATCHED_QOS = QosSpec("reliable", "transient_local", "keep_last", 1)
#: The liveliness lease pm_reference offers on reference_trajectory by default
#: (its ``liveliness.lease``): the controller, which asks for its
#: ``watchdog.timeout`` (so at least this), learns of the node's death within its
#: watchdog deadline.  DDS asserts it from its own thread; nothing per sample.
REFERENCE_LIVELINESS_LEASE = 0.1

STATE = TopicSpec(
    "joint_states", "sensor_msgs/msg/JointState", _LOOP_QOS, "plant (pm_sim or driver)",
    "sample rate (1 kHz)", "position m, velocity m/s",
    f"one joint '{JOINT_NAME}': position = x1 = x_s - x0, velocity = x2; header.stamp = "
    "epoch + k dt (the sample time)")
PRESSURE = TopicSpec(
    "pressure", "sensor_msgs/msg/FluidPressure", _LOOP_QOS, "plant (pm_sim or driver)",
    "sample rate", "Pa (absolute)",
    "measured (sim: held) muscle pressure at the sample time; same stamp as joint_states")
PRESSURE_COMMAND = TopicSpec(
    "pressure_command", "sensor_msgs/msg/FluidPressure", _LOOP_QOS, "pm_ilc_controller",
    "one per state sample", "Pa (absolute)",
    "commanded pressure P = P0 + u; header.stamp = the stamp of the state it answers")
CLOCK = TopicSpec(
    "/clock", "rosgraph_msgs/msg/Clock", QosSpec("reliable", "volatile", "keep_last", 1),
    "pm_sim (lockstep only)", "sample rate", "s",
    "simulated time, for tools that run on sim time; the stack's own nodes run on the "
    "sample stamps and need no use_sim_time")
#: The simulated plant's true state, where ``joint_states`` is not it: pm_sim publishes it
#: only while its sensor noise (``plant.noise.*``) is on.  A name under the node's
#: (``~/true_joint_states`` of ``pm_sim``): no other plant has it, and a recorder or tool in
#: the trial's namespace finds it without knowing the simulator's node handle.
TRUE_STATE = TopicSpec(
    "pm_sim/true_joint_states", "sensor_msgs/msg/JointState", _LOOP_QOS,
    "pm_sim (sensor noise on only)", "sample rate, while plant.noise is on",
    "position m, velocity m/s",
    f"the simulated plant's true x1, x2 at the sample time (joint_states is them plus the "
    f"sensor noise): one joint '{JOINT_NAME}', as joint_states, with the stamp of the "
    "joint_states sample it belongs to; not published without noise (joint_states is then the "
    "true state) nor by a rig driver (no true state is known)")
SIM_STATUS = TopicSpec(
    "sim_status", "diagnostic_msgs/msg/DiagnosticArray", QosSpec(depth=10),
    "plant (pm_sim or driver)",
    "1 Hz", "counts",
    "clock mode, samples published, late and missing commands (realtime), etc.")
REFERENCE_TRAJECTORY = TopicSpec(
    "reference_trajectory", "trajectory_msgs/msg/JointTrajectory",
    QosSpec("reliable", "transient_local", "keep_last", 1,
            liveliness_lease=REFERENCE_LIVELINESS_LEASE),
    "pm_reference", "once (latched)", "m, m/s, m/s^2, s",
    "lead-in (time_from_start < 0) and one period (0 <= time_from_start < T) of "
    "(x1r, x2r, x2r_dot) as positions/velocities/accelerations; header.stamp = t0, the "
    "start of learning iteration 1")
REFERENCE = TopicSpec(
    "reference", "trajectory_msgs/msg/JointTrajectory", _LOOP_QOS, "pm_reference",
    "one per state sample", "m, m/s, m/s^2, s",
    "the reference sample for each state sample (one point, same stamp); time_from_start "
    "= time since t0 (negative during the lead-in): iteration = floor(tfs / T) + 1")
CONTROLLER_STATE = TopicSpec(
    "controller_state", "sensor_msgs/msg/JointState", _LOOP_QOS, "pm_ilc_controller",
    "one per state sample", "see CONTROLLER_STATE_FIELDS",
    "labelled law internals: name[i] labels position[i] (a stamped, labelled vector)")
ITERATION_SUMMARY = TopicSpec(
    "iteration_summary", "diagnostic_msgs/msg/DiagnosticArray",
    QosSpec("reliable", "transient_local", "keep_last", 10), "pm_ilc_controller",
    "per iteration", "SI (see metrics.COLUMNS)",
    "RMS and max errors, barrier and constraint margins of each finished iteration, and "
    "barrier_samples: its samples at the barrier's clamp (metrics.COUNTS)")

CONTROLLER_STATUS = TopicSpec(
    "controller_status", "diagnostic_msgs/msg/DiagnosticArray",
    QosSpec("reliable", "transient_local", "keep_last", 10), "pm_ilc_controller",
    "on every mode change, and 1 Hz", "counts",
    "mode (see CONTROLLER_MODES) and why; level OK running, WARN safe (watchdog, or "
    "waiting), ERROR latched fault; rejected-sample counts by rule")

#: ``controller_status`` modes (the KeyValue ``mode``): what the controller commands.
CONTROLLER_MODES: tuple[tuple[str, str], ...] = (
    ("waiting", "no command yet: reference or subscribers missing (start gate)"),
    ("running", "the law's command P0 + u"),
    ("watchdog", "no valid state within watchdog.timeout: the safe pressure, until "
                 "valid samples return"),
    ("fault", "a latched fault: the hold (a ramped PD regulator to rest, docs/faults.md; "
              "hold.mode = safe_pressure: the safe pressure) until reset_fault is called"),
    ("resuming", "reset accepted: the hold until the next iteration boundary, then "
                 "a lead-in from the measured state and learning from the last finished "
                 "iteration's buffers"),
    ("done", "trial.iterations finished: P0"),
)

#: diagnostic_msgs/DiagnosticStatus levels, as the status topics carry them.
LEVEL_OK, LEVEL_WARN, LEVEL_ERROR = 0, 1, 2

#: The ``sim_status`` level at which a plant's status is a fault the controller latches.
PLANT_FAULT_LEVEL = LEVEL_ERROR

RESET_FAULT = ServiceSpec(
    "~/reset_fault", "std_srvs/srv/Trigger", "pm_ilc_controller",
    "clear a latched fault; refused (success = false, with the reason) while its cause "
    "persists; then mode resuming")

TOPICS: tuple[TopicSpec, ...] = (STATE, PRESSURE, PRESSURE_COMMAND, CLOCK, SIM_STATUS,
                                 TRUE_STATE, REFERENCE_TRAJECTORY, REFERENCE, CONTROLLER_STATE,
                                 ITERATION_SUMMARY, CONTROLLER_STATUS)
SERVICES: tuple[ServiceSpec, ...] = (RESET_FAULT,)
#: The per-sample topics of the loop (one message per state sample each).
LOOP_TOPICS: tuple[TopicSpec, ...] = (STATE, PRESSURE, PRESSURE_COMMAND, REFERENCE,
                                      CONTROLLER_STATE)

#: ``controller_state`` labels, in order: (label, unit, meaning).
CONTROLLER_STATE_FIELDS: tuple[tuple[str, str, str], ...] = (
    ("iteration", "", "learning iteration (0 = alignment lead-in)"),
    ("sample", "", "phase index k within the period (lead-in: index into the lead-in)"),
    ("u_kpa", "kPa", "u = u_ilc + u_r = P - P0, (4)"),
    ("u_ilc_kpa", "kPa", "learning part u_ilc, (5) (P-type ILC: its learned input; PD: 0)"),
    ("u_r_kpa", "kPa", "robust part u_r, (4) (PD: its feedback; P-type ILC: 0)"),
    ("e1_m", "m", "e1 = x1 - x1r"),
    ("e2_m_per_s", "m/s", "e2 = x2 - x2r"),
    ("gamma2_m_per_s", "m/s", "gamma2 = x2 - sigma"),
    ("sigma_m_per_s", "m/s", "stabilizing function sigma"),
    ("theta_hat_1_per_s2", "1/s^2", "theta_hat_1, estimate of -K, (6)"),
    ("theta_hat_2_per_s", "1/s", "theta_hat_2, estimate of -B, (6)"),
    ("margin_e1", "", "1 - |e1|/kb1 (> 0 inside the barrier)"),
    ("margin_gamma2", "", "1 - |gamma2|/kb2 (> 0 inside the barrier)"),
    ("barrier_reached", "", "1 if this sample is at or past a barrier (the barrier fault)"),
    ("barrier_clamped", "", "1 if |e1|/kb1 or |gamma2|/kb2 reached barrier.clamp_ratio "
     "(counted in barrier_samples)"),
)


def true_state_spec(simulated: bool, noise_enabled: bool) -> TopicSpec | None:
    """Return the topic that carries a trial's true plant state, or None where none is known.

    A simulated plant's (pm_sim): :data:`TRUE_STATE` while its sensor noise is on,
    else :data:`STATE` (its samples are then the plant's state exactly).  A rig
    (driver, emulated board or not): None.
    """
    if not simulated:
        return None
    return TRUE_STATE if noise_enabled else STATE


def sample_period_ns(sample_rate: float) -> int:
    """Return dt in integer nanoseconds, refusing a rate that does not divide a second evenly."""
    dt_ns = NANOSECONDS_PER_SECOND / sample_rate
    if abs(dt_ns - round(dt_ns)) > 1e-6:
        raise ValueError(f"sample_rate = {sample_rate} Hz gives dt = {dt_ns} ns; stamps need "
                         "a whole number of nanoseconds per sample")
    return int(round(dt_ns))


def command_to_pressure(u_kpa: float, nominal_pressure_kpa: float) -> float:
    """Return the absolute pressure in Pa for the law's u = P - P0 in kPa."""
    return (nominal_pressure_kpa + u_kpa) * PA_PER_KPA


def pressure_to_command(pressure_pa: float, nominal_pressure_kpa: float) -> float:
    """Return u = P - P0 in kPa for an absolute pressure in Pa."""
    return pressure_pa / PA_PER_KPA - nominal_pressure_kpa


def _qos_text(q: QosSpec) -> str:
    lease = f", liveliness lease {q.liveliness_lease:g} s" if q.liveliness_lease else ""
    return f"{q.reliability}, {q.durability}, {q.history} {q.depth}{lease}"


def _driver_section() -> list[str]:
    state, pressure, command = STATE.name, PRESSURE.name, PRESSURE_COMMAND.name
    trajectory = REFERENCE_TRAJECTORY.name
    return [
        "## Writing a plant: the rules in full",
        "",
        "What `pm_sim` and `pm_rig_driver` do (`pm_sim_node/plant_loop.py`, `plant_side.py`, "
        "`sim_node.py`); `tests/ros/test_minimal_plant.py` is a plant written from this "
        "section alone, and its lockstep trial equals the offline run.",
        "",
        f"**Start gates (`start.*`).** Publish sample 0 only once matched: "
        f"`start.min_subscribers` readers on `{state}` (bring-up: controller, reference, "
        f"recorder), `start.min_pressure_subscribers` on `{pressure}` (and on "
        f"`{TRUE_STATE.name}`; the recorder) and `start.min_command_publishers` writers on "
        f"`{command}` (the controller). A volatile sample published before its reader is "
        "matched reaches no one: without the command condition the first answer can be lost "
        "(a lockstep plant then waits for ever); without the pressure condition the recorder "
        "can miss the first samples, and a driver written without it saw the controller take "
        "over 1,370 and 2,628 samples late. The controller opens its own gate "
        "(`start.min_command_subscribers`, "
        f"`start.min_state_subscribers`) once `{trajectory}` is known and answers the newest "
        "state it holds; pm_reference waits for `start.min_reference_subscribers` on "
        f"`reference` and `start.min_trajectory_subscribers` on `{trajectory}` (sent once: "
        "each reader matched before it, or a short trial can end before a late one has it).",
        "",
        "**Stamps.** Sample k is stamped epoch + k dt (integer ns); pm_sim's epoch, in both "
        "modes, is the ROS clock at sample 0 rounded up to the dt grid, at least one dt ahead "
        "(wall time), so a trial's stamps and its bag carry the time it ran. Realtime, the "
        "stamps then follow the wall clock; lockstep, they are the trial's own time from "
        "there, advancing one dt per answered sample (`/clock` carries them). Nothing "
        "downstream needs a particular epoch on the grid (the reference and the controller "
        "count from t0; the plant's B(t), K(t) from sample 0). Every loop topic's header "
        "stamp is a sample stamp.",
        "",
        f"**Lockstep protocol.** Publish `{pressure}` (the held pressure) and then `{state}` of "
        f"sample k, and wait. The answer is the `{command}` whose stamp equals the awaited "
        "stamp epoch + k dt exactly: apply it, step the plant one dt, publish sample k+1. "
        "Every other stamp is stale (counted, ignored): an older one, a stamp from the "
        "future, and the replacement command the controller sends for the sample it answered "
        "last (its watchdog and faults re-command the safe pressure so), which arrives after "
        "the plant stepped on the first. Resend the awaited sample (the same bytes) when it "
        "is unanswered for `lockstep.stall_warning` (5 s) past sample 0, or when a new "
        f"`{command}` publisher appears during a stall of at least 1 s (a restarted "
        "controller); the controller answers a repeated stamp again.",
        "",
        "**Realtime.** A clock ticks the samples; hold the newest answer (zero-order hold). "
        "An answer to sample j is taken when j is on the grid, not after the last published "
        "sample (a stamp from the future is stale) and not older than the newest answer; a "
        "second command for the newest answered sample replaces its value. Until the first "
        "answer the plant waits at rest. With no new answer for `realtime.command_timeout` "
        "(the board's 50 ms) hold the safe pressure.",
        "",
        f"**The command subscriber's depth.** Lockstep: subscribe `{command}` with the "
        f"contract's depth ({LOOP_HISTORY_DEPTH}), not 1: at depth 1 the stale replacement "
        "command for sample k can overwrite the answer to sample k+1 in the queue before it "
        "is taken, and the plant stalls until its resend. Realtime: depth 1 (the newest "
        "only) is right, a replacement replaces.",
        "",
        f"**Trial end.** t0 is the `header.stamp` of `{trajectory}` and N its points with "
        "`time_from_start` >= 0: the trial ends at t_end = t0 + `trial.iterations` N dt, and "
        "no sample stamped at or after t_end is published; then a `sim_status` with "
        "`trial_complete` true. Without the reference the plant cannot know the end.",
        "",
        f"**`{SIM_STATUS.name}`.** One `DiagnosticStatus` named after the node, 1 Hz and at "
        "once on a fault and at the end. The controller reads only its level and message: "
        f"level ERROR ({PLANT_FAULT_LEVEL}) latches a plant fault (with the message as the "
        "reason), and `reset_fault` is refused until a status below ERROR. WARN: late, "
        "missing or non-finite commands. Keys: `clock_mode`, `samples_published`, "
        "`commands_received`, `stale_commands`, `malformed_commands`, `foreign_commands` "
        "(refused while two commanders were matched), `non_finite_commands`, "
        "`references_refused`, `late_commands` (realtime: a sample not answered when the "
        "next was due), `missing_commands` (realtime: published samples never answered by "
        "the time a newer one was, or the end), `sim_time`, `trial_complete`, "
        "`samples_before_first_command`; pm_sim adds `tick_overruns` and loop statistics. "
        "Bring-up compares `samples_published` of the final status with the bag's count.",
        "",
        f"**Frames and names.** `{state}`: `name` = [`{JOINT_NAME}`], `frame_id` empty; "
        f"`{pressure}`: `frame_id` `{PRESSURE_FRAME}`.",
        "",
        "**Initial state.** x(0) by `initial_state.mode`: `on_orbit` (the paper's, the "
        "default) the reference's first point x_r(0), x2_r(0); `rest` (0, 0); otherwise "
        "`initial_state.position`, `initial_state.velocity`. The valve starts at P0 (u = 0), "
        "published as the pressure until the first command.",
        "",
        "**The simulated plant** (`plant.model: benchmark`, the paper's (2)): "
        "x1' = x2, x2' = -K(t) x1 - B(t) x2 + (a x2 + b x1 + c) u with the scenario's "
        "`plant.benchmark.*` coefficients; u [kPa] = clip(P, `valve.min_pressure`, "
        "`valve.max_pressure`) / 1000 - P0 / 1000 (P0 = `nominal_pressure`, Pa). "
        "B(t) = mean + amplitude sin(2 pi f t) on the inflation branch when u_k > u_(k-1), "
        "deflation when u_k < u_(k-1), unchanged when equal (start: inflation, u_(-1) = 0); "
        "K(t) likewise on the high-pressure branch when P0/1000 + u > "
        "`stiffness_switch_pressure_kpa`, else the low-pressure one. **Time base of B(t) and "
        "K(t):** t = k dt in seconds from sample 0 (the plant's own sample count, exact, not "
        "accumulated), in both modes; not the stamp (a realtime stamp carries the wall "
        "epoch). Integration over [k dt, (k+1) dt) with u_k held and the branches fixed: "
        "classical RK4, `plant.substeps` steps of h = dt / substeps, with the stages "
        "a1 = f(t, x1, x2), y2 = x2 + h/2 a1, a2 = f(t + h/2, x1 + h/2 x2, y2), "
        "z2 = x2 + h/2 a2, a3 = f(t + h/2, x1 + h/2 y2, z2), w2 = x2 + h a3, "
        "a4 = f(t + h, x1 + h z2, w2); x1 += h/6 (x2 + 2 y2 + 2 z2 + w2), "
        "x2 += h/6 (a1 + 2 a2 + 2 a3 + a4), t += h. This is the offline run's plant "
        "(`pm_description.plant.PlantSimulator`).",
        "",
    ]


def _names_section() -> list[str]:
    shared = (STATE, PRESSURE, PRESSURE_COMMAND, SIM_STATUS, REFERENCE_TRAJECTORY, REFERENCE)
    contract = ", ".join(f"`{t.name}`" for t in shared)
    own = ", ".join(f"`{t.name}`" for t in (CONTROLLER_STATE, CONTROLLER_STATUS,
                                            ITERATION_SUMMARY))
    return [
        "## Names: shared in the namespace, or private to a node",
        "",
        "Every name is relative (`/clock` excepted): a node started in a namespace (bring-up "
        "runs each trial in `/<trial>`) has all its topics and services there, so two "
        "controllers in two namespaces never share a name.",
        "",
        f"* The contract topics {contract} stay relative to the namespace, with no node in "
        "them: they join the plant and the controller whichever node is the plant (`pm_sim`, "
        "`pm_rig_driver`, your driver), so a driver replaces the simulator without a remap. "
        f"`{SIM_STATUS.name}` is one of them: the controller reads it from whichever plant "
        "runs.",
        f"* The controller's own topics {own} stay relative to the namespace too. One "
        "namespace holds one loop: the plant refuses every command while two commanders are "
        f"matched on `{PRESSURE_COMMAND.name}` (rule 6 of the plant, above) and bring-up "
        "refuses a trial whose namespace is in use, so each of these topics has one "
        "publisher in its namespace and its name says whose it is. A private name "
        f"(`{RESET_FAULT.server}/{CONTROLLER_STATUS.name}`) would make no second controller "
        "in one namespace work, and would tie every reader (bring-up, `pm_ilc_ctl`, the "
        "recorder, the analysis of the bags already recorded) to the controller's node name.",
        f"* `{TRUE_STATE.name}` is private to the simulator (`~/true_joint_states` of "
        "`pm_sim`): no other plant has it.",
        f"* Services are private to their node: `{RESET_FAULT.name}` is "
        f"`/<namespace>/{RESET_FAULT.client_name()}`, beside the node's parameter services "
        f"(`/<namespace>/{RESET_FAULT.server}/set_parameters`). A service is a request to one "
        "node; two servers of one name would answer in no defined order. A client in the "
        f"namespace calls `{RESET_FAULT.client_name()}` (`pm_ilc_ctl --trial T reset`; "
        "`--node` for a controller of another name).",
        "",
    ]


def markdown() -> str:
    """Return the contract as a Markdown page (``docs/interface.md`` is this output)."""
    lines = [
        "# Interface contract",
        "",
        "Generated from `pm_description/interface.py` by "
        "`.venv/bin/python -m pm_description.interface > docs/interface.md`; "
        "a test keeps the two equal.",
        "",
        "This is the page for whoever replaces the simulator by a valve/sensor driver on a "
        "real rig: the driver must publish and subscribe exactly what `pm_sim` does (the "
        "*plant* rows below), in these units and at this rate, and nothing else in the stack "
        "changes.",
        "",
        "| topic | type | publisher | rate | units | QoS (publisher) | meaning |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for t in TOPICS:
        lines.append(f"| `{t.name}` | `{t.type_name}` | {t.publisher} | {t.rate} | {t.units} | "
                     f"{_qos_text(t.qos)} | {t.description} |")
    lines += [
        "",
        f"The loop's consumers (the controller on `{STATE.name}`, a realtime plant on "
        f"`{PRESSURE_COMMAND.name}`) subscribe with {_qos_text(LOOP_CONSUMER_QOS)}: only the "
        "newest sample. Recorders and tools subscribe with the publisher's QoS.",
        "",
        f"`{TRUE_STATE.name}` is the simulator's alone (a driver has no true state): "
        "published only while `plant.noise` is on, so that the tables can report the true "
        "error `rms_e1_true` besides the error of the state the law used; without noise "
        f"`{STATE.name}` is the true state.",
        "",
        "## What a plant (simulator or driver) must do",
        "",
        f"1. Publish `{STATE.name}` at the sample rate (1 kHz): one joint `{JOINT_NAME}`, "
        "`position` = x1 = x_s - x0 in m (0 at the equilibrium under P0), `velocity` = x2 in "
        "m/s, `header.stamp` = epoch + k dt exactly (integer nanoseconds, on the sample grid, "
        "even when the sample is taken a little late).",
        f"2. Publish `{PRESSURE.name}` with the same stamp: the measured absolute muscle "
        "pressure in Pa (`frame_id` " + f"`{PRESSURE_FRAME}`).",
        f"3. Subscribe `{PRESSURE_COMMAND.name}` and hold the newest command (zero-order hold) "
        "until the next one; a command answers the state whose stamp it carries. A second "
        "command for the sample answered last replaces the first (the controller's watchdog "
        "and faults re-command the safe pressure so); older stamps are stale.",
        f"4. Publish `{SIM_STATUS.name}` about once a second: late/missing command counts and "
        "faults, as `diagnostic_msgs/KeyValue` pairs. A fault the plant cannot fix itself "
        "(a board fault, a dead sensor link) is a status of level ERROR "
        f"({PLANT_FAULT_LEVEL}), published at once: the controller latches it.",
        "5. Start with the valve at P0 (u = 0) before the first command.",
        "6. Obey one commander: while more than one publisher is matched on "
        "`pressure_command`, refuse every command (hold the safe pressure; a lockstep "
        "simulator waits) and report ERROR naming the publishers; refuse a non-finite "
        "command. With no new command for the board's command timeout (50 ms), go to the "
        "safe pressure.",
        "7. Judge `reference_trajectory` before reading t0 and N from it: the sample period, "
        "every point inside the constraints and finite, its start not ahead of the plant's "
        "clock; the first valid one is the trial's.",
        "",
    ] + _driver_section() + [
        "## Services",
        "",
        "| service | type | server | meaning |",
        "| --- | --- | --- | --- |",
    ]
    for v in SERVICES:
        lines.append(f"| `{v.name}` | `{v.type_name}` | {v.server} | {v.description} |")
    lines += [""] + _names_section() + [
        f"## Controller modes (`{CONTROLLER_STATUS.name}`)",
        "",
        "| mode | what the controller commands |",
        "| --- | --- |",
    ]
    for mode, meaning in CONTROLLER_MODES:
        lines.append(f"| `{mode}` | {meaning} |")
    lines += [
        "",
        "## The controller's view",
        "",
        f"`{REFERENCE_TRAJECTORY.name}` (latched) carries the lead-in (points with negative "
        "`time_from_start`) and one period; its `header.stamp` is t0, the start of learning "
        "iteration 1. A state stamped t is learning sample n = (t - t0) / dt: iteration "
        "n // N + 1, phase k = n % N; n < 0 is the alignment lead-in (iteration 0).",
        "",
        f"`{CONTROLLER_STATE.name}` labels every value it carries "
        "(`name[i]` labels `position[i]`):",
        "",
        "| label | unit | meaning |",
        "| --- | --- | --- |",
    ]
    for label, unit, meaning in CONTROLLER_STATE_FIELDS:
        lines.append(f"| `{label}` | {unit} | {meaning} |")
    lines += [
        "",
        "Units follow REP 103 (SI); every pressure on a topic is absolute, in Pa. Only the "
        "law inside the controller works in kPa (u = P - P0), as the paper does.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(markdown(), end="")
