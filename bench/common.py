"""Shared pieces of the benchmarks: machine info, tables, and a ROS trial driver.

Every script under ``bench/`` prints its table(s) as Markdown and can also
return them to :mod:`run_all`, which writes ``docs/performance.md``.  The
packages are used from the source tree (``src/*``) unless ``PYTHONPATH``
already provides them; node processes inherit the same path.

ROS benchmarks start the node processes themselves (the bring-up's
:class:`~pm_bringup.bringup.NodeProcess` and
:func:`~pm_bringup.bringup.node_command`), so that each node's PID is
known and its CPU time can be read from ``/proc/<pid>/stat``.  Run them inside
``scripts/rosns`` on a shared machine (a loopback-only network namespace).
"""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Sequence

ROOT = Path(__file__).resolve().parents[1]


def _ensure_path() -> None:
    """Make the packages of src/ importable here and in child processes."""
    try:
        import pm_description  # noqa: F401 - only probes the import path
        import pm_ilc_controller  # noqa: F401 - only probes the import path
        return
    except ImportError:
        pass
    paths = [str(p.parent) for p in sorted((ROOT / "src").glob("*/package.xml"))]
    sys.path[:0] = paths
    os.environ["PYTHONPATH"] = os.pathsep.join(
        filter(None, paths + [os.environ.get("PYTHONPATH", "")]))


_ensure_path()
os.environ.setdefault("MPLBACKEND", "Agg")

CLK_TCK = os.sysconf("SC_CLK_TCK")


# --- machine ------------------------------------------------------------------------

def load_average() -> str:
    one, five, fifteen = os.getloadavg()
    return f"{one:.2f} / {five:.2f} / {fifteen:.2f}"


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def package_version(name: str) -> str:
    try:
        from importlib.metadata import version
        return version(name)
    except Exception:  # noqa: BLE001 - informational only
        return "unknown"


def machine_info() -> list[tuple[str, str]]:
    """(key, value) rows describing the machine and software a benchmark ran on."""
    import numpy as np
    rows = [
        ("date (UTC)", datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M:%S")),
        ("CPU", cpu_model()),
        ("cores (os.cpu_count)", str(os.cpu_count())),
        ("kernel", platform.release()),
        ("Python", platform.python_version()),
        ("numpy", np.__version__),
        ("rclpy", package_version("ros-jazzy-rclpy")),
        ("load average (1/5/15 min) at start", load_average()),
    ]
    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                                capture_output=True, text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--",
                                "src", "bench"], capture_output=True, text=True,
                               timeout=5).stdout.strip()
        rows.append(("git commit", commit + (" (+ uncommitted changes)" if dirty else "")))
    except (OSError, subprocess.SubprocessError):
        pass
    return rows


# --- tables ---------------------------------------------------------------------------

def markdown_table(headers: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """Return a GitHub Markdown table (right-aligned numbers)."""
    rows = [[_cell(v) for v in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h)
              for i, h in enumerate(headers)]
    out = ["| " + " | ".join(h.ljust(w) for h, w in zip(headers, widths)) + " |",
           "|" + "|".join("-" * (w + 1) + ":" for w in widths) + "|"]
    for r in rows:
        out.append("| " + " | ".join(c.rjust(w) for c, w in zip(r, widths)) + " |")
    return "\n".join(out)


def _cell(v: Any) -> str:
    if isinstance(v, float):
        if v != v:
            return "n/a"
        if abs(v) >= 100:
            return f"{v:,.0f}"
        if abs(v) >= 10:
            return f"{v:.1f}"
        return f"{v:.3g}"
    return str(v)


@dataclass
class Section:
    """One benchmark's output: a title, a Markdown table and notes under it."""

    title: str
    table: str
    notes: list[str] = field(default_factory=list)
    data: dict[str, Any] = field(default_factory=dict)

    def markdown(self) -> str:
        parts = [f"### {self.title}", "", self.table]
        for note in self.notes:   # each note its own paragraph
            parts += ["", note]
        return "\n".join(parts) + "\n"


def print_sections(sections: Sequence[Section]) -> None:
    for s in sections:
        print(s.markdown())


# --- process CPU ----------------------------------------------------------------------

def cpu_times() -> tuple[int, int]:
    """(steal, total) jiffies of all CPUs (``/proc/stat``): the hypervisor's share."""
    fields = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    return (fields[7] if len(fields) > 7 else 0), sum(fields[:8])


def cpu_seconds(pid: int) -> float | None:
    """Return utime + stime of a process, in seconds (``/proc/<pid>/stat``), None if gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


# --- a ROS trial ----------------------------------------------------------------------

#: ``pm_bringup --host``: every node its own process, or pm_sim, pm_reference and
#: pm_ilc_controller in one
HOSTS = ("separate", "composed")
#: the composed host's process name (pm_bringup.bringup.LOOP_HOST)
LOOP_HOST = "pm_loop_host"


def hosts_argument(value: str) -> tuple[str, ...]:
    """Return the hosts a ``--host separate|composed|both`` option names."""
    if value == "both":
        return HOSTS
    if value not in HOSTS:
        raise ValueError(f"--host {value!r} must be separate, composed or both")
    return (value,)


#: Controller parameters of every benchmark trial (see :func:`run_ros_trial`).
BENCH_CONTROLLER_PARAMS = {"watchdog.timeout": 1.0}


@dataclass
class TrialResult:
    iterations_seen: int = 0
    span_s: float = float("nan")          # wall time from the first to the last iteration end
    samples_in_span: int = 0
    cpu_percent: dict[str, float] = field(default_factory=dict)   # over the span
    sim_status: dict[str, str] = field(default_factory=dict)
    rows: list[dict[str, Any]] = field(default_factory=list)
    load_after: str = ""
    fault: str = ""                        # the controller's latched fault, if any
    steal_percent: float = float("nan")    # CPU time the hypervisor took, over the span

    @property
    def samples_per_second(self) -> float:
        """Return the plant's own figure when it gives one, else one from arrivals here.

        The plant gives one when it is a lockstep pm_sim: its send times from iteration 2
        on.  Otherwise the figure comes from the arrival times of the iteration summaries
        here -- which bunch up when this process is slow to discover a fast trial (a
        10-iteration run read 3956 samples/s that way; the plant and the recorder's
        receive times both said ~2000).
        """
        plant = self.status_float("loop_samples_per_s")
        if plant == plant:
            return plant
        if not self.span_s == self.span_s or self.span_s <= 0:
            return float("nan")
        return self.samples_in_span / self.span_s

    def status_float(self, key: str) -> float:
        try:
            return float(self.sim_status[key])
        except (KeyError, ValueError):
            return float("nan")


def run_ros_trial(iterations: int, clock_mode: str = "lockstep", record: bool = True,
                  executor: str = "events", case: str = "paper_case1",
                  overrides: dict[str, Any] | None = None, timeout: float | None = None,
                  workdir: Path | None = None, wrap: Sequence[str] | None = None,
                  prefix: dict[str, list[str]] | None = None,
                  controller_params: dict[str, Any] | None = None,
                  sim_params: dict[str, Any] | None = None,
                  log: Any = sys.stderr, host: str = "separate",
                  foxglove: dict[str, Any] | None = None,
                  after_start: Any = None) -> TrialResult:
    """One trial with every node its own process, like ``pm_bringup``.

    ``host`` as ``pm_bringup --host``: 'separate' (every node its own process) or
    'composed' (pm_sim and pm_ilc_controller as two nodes of one process,
    :func:`pm_bringup.bringup.composed_host`, named ``pm_loop_host`` in ``prefix``
    and ``cpu_percent``).

    The controller runs with ``watchdog.timeout:=1.0`` (default 0.1 s), which is
    also the liveliness lease it asks of pm_reference: on this loaded 2-core
    machine the default 0.1 s lease was seen to lapse while pm_reference was
    alive and busy, latching a spurious ``reference_lost`` fault that ends the
    trial (``BENCH_CONTROLLER_PARAMS``).  Timing is what is measured here.

    The throughput and CPU shares are taken between the end of the first
    learning iteration and the end of the last (start-up, the lead-in and
    iteration 1 excluded, as ``pm_bringup``'s "loop throughput").  ``wrap`` is
    a command prefix for every node (e.g. a profiler).  ``foxglove``: also run
    pm_foxglove_bridge with these parameters (normal scheduling, counted in the
    start gates as bring-up does); ``after_start(nodes, folder)`` is called once
    every node was started.
    """
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from pm_description import interface as api
    from pm_ros_common.qos import qos_profile
    from pm_description.scenario import load_scenario, paper_scenario_path, parse_overrides
    from pm_bringup.bringup import NodeProcess, node_command

    if host not in HOSTS:
        raise ValueError(f"host {host!r} must be one of {', '.join(HOSTS)}")
    overrides = dict(overrides or {})
    if clock_mode == "realtime":
        overrides.setdefault("initial_state.mode", "rest")
    scenario = load_scenario(paper_scenario_path(case)).with_values(
        **parse_overrides([f"{k}={v}" for k, v in overrides.items()]))
    period = scenario.reference().period
    n = scenario.reference().samples
    if timeout is None:
        timeout = 60.0 + (3.0 if clock_mode == "realtime" else 10.0) * iterations * period
    # A scratch folder, removed after a successful trial (kept, with the logs, on failure).
    tmp = tempfile.mkdtemp(prefix="pm_bench_") if workdir is None else None
    folder = Path(tmp) if tmp is not None else Path(workdir)
    folder.mkdir(parents=True, exist_ok=True)
    params = folder / "params.yaml"
    params.write_text(scenario.to_yaml())
    trial = f"bench_{clock_mode}_{'rec' if record else 'norec'}_{executor}_{host}"
    nodes: list[NodeProcess] = []
    if record:
        nodes.append(NodeProcess("pm_recorder", node_command("pm_recorder", params, {
            "bag.folder": str(folder / "bag"), "bag.trial": trial,
            "scenario_file": str(params)}), folder / "logs" / "pm_recorder.log"))
    if foxglove is not None:
        nodes.append(NodeProcess("pm_foxglove_bridge", node_command("pm_foxglove_bridge", params, {
            "scenario_file": str(params), **foxglove}),
            folder / "logs" / "pm_foxglove_bridge.log"))
    watchers = int(record) + int(foxglove is not None)
    controller = {
        "trial.iterations": iterations, "start.min_command_subscribers": 1 + watchers,
        "start.min_state_subscribers": watchers, **BENCH_CONTROLLER_PARAMS,
        **(controller_params or {})}
    # composed: the controller and the reference take the states in-process (not on DDS)
    plant = {
        "clock_mode": clock_mode,
        "start.min_subscribers": (2 if host == "separate" else 0) + watchers,
        "start.min_pressure_subscribers": watchers, "start.min_command_publishers": 1,
        "trial.iterations": iterations, **(sim_params or {})}
    reference = {"start.min_reference_subscribers": watchers}
    if host == "separate":
        nodes.append(NodeProcess("pm_ilc_controller", node_command(
            "pm_ilc_controller", params, controller), folder / "logs" / "pm_ilc_controller.log"))
        nodes.append(NodeProcess("pm_reference", node_command("pm_reference", params, reference),
                                 folder / "logs" / "pm_reference.log"))
        nodes.append(NodeProcess("pm_sim", node_command("pm_sim", params, plant),
                                 folder / "logs" / "pm_sim.log"))
    else:
        try:
            from pm_bringup.bringup import composed_host
        except ImportError:  # a --before tree from before the composed host
            raise RuntimeError("this tree has no composed loop host "
                               "(pm_bringup.bringup.composed_host)") from None
        nodes.append(composed_host("sim", {"pm_ilc_controller": controller,
                                           "pm_reference": reference, "pm_sim": plant},
                                   [], folder, params, "/"))
    for node in nodes:
        if prefix and prefix.get(node.name):
            node.command = list(prefix[node.name]) + node.command
    if wrap:
        for node in nodes:
            node.command = [a.replace("%NODE%", node.name) for a in wrap] + node.command
    env = dict(os.environ)
    env["PM_ILC_EXECUTOR"] = executor
    env["PYTHONUNBUFFERED"] = "1"

    context = rclpy.Context()
    rclpy.init(args=["--ros-args", "--disable-rosout-logs"], context=context)
    node = rclpy.create_node("pm_bench", context=context)
    result = TrialResult()
    arrivals: dict[int, float] = {}
    cpu_marks: dict[int, dict[str, float | None]] = {}
    steal_marks: dict[int, tuple[int, int]] = {}

    def on_summary(msg: Any) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if "iteration" in values:
                i = int(values["iteration"])
                if i not in arrivals:
                    arrivals[i] = time.monotonic()
                    cpu_marks[i] = {nd.name: (cpu_seconds(nd.process.pid)
                                              if nd.process else None) for nd in nodes}
                    steal_marks[i] = cpu_times()
                    result.rows.append(values)

    def on_status(msg: Any) -> None:
        for status in msg.status:
            result.sim_status = {kv.key: kv.value for kv in status.values}

    def on_controller_status(msg: Any) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if values.get("mode") == "fault" and not result.fault:
                result.fault = f"{values.get('fault_kind', '?')}: {values.get('reason', '')}"

    node.create_subscription(DiagnosticArray, api.ITERATION_SUMMARY.name, on_summary,
                             qos_profile(api.ITERATION_SUMMARY))
    node.create_subscription(DiagnosticArray, api.SIM_STATUS.name, on_status,
                             qos_profile(api.SIM_STATUS))
    controller_status = getattr(api, "CONTROLLER_STATUS", None)  # absent in older trees
    if controller_status is not None:
        node.create_subscription(DiagnosticArray, controller_status.name, on_controller_status,
                                 qos_profile(controller_status))
    from rclpy.executors import SingleThreadedExecutor
    spinner = SingleThreadedExecutor(context=context)
    spinner.add_node(node)
    started = time.monotonic()
    failed = None
    finished_at = None
    try:
        for nd in nodes:
            nd.start(env)
        if after_start is not None:
            after_start(nodes, folder)
        while True:
            spinner.spin_once(timeout_sec=0.05)
            # The end: the last iteration's summary, or the plant's "trial complete" (a
            # controller that missed samples may merge iterations and never send the last).
            # The plant's final status can come before the last summary (seen with the
            # composed host): give the summaries still missing 2 s, as pm_bringup does.
            complete = result.sim_status.get("trial_complete") == "true"
            if iterations in arrivals or complete:
                finished_at = finished_at or time.monotonic()
                if ((complete and iterations in arrivals)
                        or time.monotonic() - finished_at > (2.0 if complete else 5.0)):
                    break
            failed = next((nd for nd in nodes if nd.poll() is not None), None)
            if failed is not None or result.fault:
                break
            if time.monotonic() - started > timeout:
                # Reported in the table (fault column), not raised: the other
                # configurations of a benchmark still run.
                result.fault = result.fault or (f"timeout: {len(arrivals)} of {iterations} "
                                                f"iterations in {timeout:g} s")
                print(f"[bench] {trial}: {result.fault}; logs in {folder / 'logs'}",
                      file=log, flush=True)
                tmp = None  # keep the logs
                break
        # The final status (published once more on close) carries the closing numbers.
        for nd in sorted(nodes, key=lambda nd: nd.name != "pm_sim"):
            nd.stop()
            if nd.name == "pm_sim":
                end = time.monotonic() + 1.0
                while time.monotonic() < end:
                    spinner.spin_once(timeout_sec=0.05)
    finally:
        for nd in nodes:
            nd.stop()
        spinner.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        result.load_after = load_average()
    if failed is not None:
        raise RuntimeError(f"{failed.name} exited with {failed.poll()}:\n{failed.log_tail()}")
    done = sorted(arrivals)
    result.iterations_seen = len(done)
    if len(done) >= 2:
        first, last = done[0], done[-1]
        result.span_s = arrivals[last] - arrivals[first]
        result.samples_in_span = (last - first) * n
        (s0, t0), (s1, t1) = steal_marks[first], steal_marks[last]
        if t1 > t0:
            result.steal_percent = 100.0 * (s1 - s0) / (t1 - t0)
        for nd in nodes:
            a, b = cpu_marks[first].get(nd.name), cpu_marks[last].get(nd.name)
            if a is not None and b is not None:
                result.cpu_percent[nd.name] = 100.0 * (b - a) / result.span_s
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)
    return result


def header(title: str) -> str:
    return f"{title}  (load average {load_average()})"


def quiet_wait(max_load: float = 0.0, timeout: float = 0.0) -> None:
    """Wait (at most ``timeout`` s) until the 1-minute load average is below ``max_load``."""
    end = time.monotonic() + timeout
    while max_load > 0 and os.getloadavg()[0] > max_load and time.monotonic() < end:
        time.sleep(5.0)
