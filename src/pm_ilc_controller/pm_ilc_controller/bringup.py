"""``pm_bringup``: run a recorded trial -- every node its own process (no launch).

Starts the recorder, the controller, the reference and the simulator (in that
order, so every subscriber is up before the first sample), shows progress per
iteration, stops every process cleanly after N learning iterations, and prints
where the bag and the summary are::

    pm_bringup --case paper_case1 --iterations 20 --clock-mode lockstep

Everything of a trial goes into ``bags/<trial>/``, which is the rosbag2 bag
(``metadata.yaml`` + ``<trial>_0.mcap``; ``ros2 bag info bags/<trial>`` reads
it) and also holds ``params.yaml`` (the full scenario as run),
``summary.csv`` (the per-iteration table), ``buffers/`` (the learning buffers
of every finished iteration) and ``logs/`` (each node's output).

The nodes run on the sample stamps, not on ROS time, so none of them needs
``use_sim_time``; in lockstep the simulator still publishes ``/clock`` for
tools that do.  Run it inside ``../shared/rosns`` on a shared machine so that
DDS stays on loopback.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Sequence


from pm_description.scenario import PAPER_CASES, Scenario, ScenarioError, load_scenario, \
    paper_scenario_path, parse_overrides
from pm_description.trajectory import TrajectoryError

from .law import check_preconditions
from .metrics import COLUMNS, Limits, format_table, write_csv

__all__ = ["main", "TrialProcesses", "NodeProcess", "node_command"]

NODE_MODULES = {
    "pm_recorder": "pm_ilc_controller.recorder_node",
    "pm_ilc_controller": "pm_ilc_controller.controller_node",
    "pm_reference": "pm_reference.reference_node",
    "pm_sim": "pm_sim_node.sim_node",
}


def node_command(node: str, params_file: Path, overrides: dict[str, Any]) -> list[str]:
    """The command line that starts ``node`` with the params file and ``-p`` overrides."""
    cmd = [sys.executable, "-m", NODE_MODULES[node], "--ros-args", "--params-file",
           str(params_file)]
    for name, value in overrides.items():
        if isinstance(value, bool):
            text = "true" if value else "false"
        else:
            text = str(value)
        cmd += ["-p", f"{name}:={text}"]
    return cmd


@dataclass
class NodeProcess:
    name: str
    command: list[str]
    log_path: Path
    process: subprocess.Popen[bytes] | None = None
    _log: Any = None

    def start(self, env: dict[str, str]) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = self.log_path.open("wb")
        self.process = subprocess.Popen(self.command, stdout=self._log, stderr=subprocess.STDOUT,
                                        stdin=subprocess.DEVNULL, env=env)

    def poll(self) -> int | None:
        return None if self.process is None else self.process.poll()

    def log_tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])

    def stop(self, timeout: float = 5.0) -> int | None:
        """SIGINT, then SIGTERM, then SIGKILL; returns the exit code."""
        proc = self.process
        if proc is None:
            return None
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 2.0), (signal.SIGKILL, 2.0)):
            if proc.poll() is not None:
                break
            proc.send_signal(sig)
            try:
                proc.wait(wait)
            except subprocess.TimeoutExpired:
                continue
        if self._log is not None:
            self._log.close()
        return proc.poll()


@dataclass
class TrialProcesses:
    """The node processes of one trial, stopped in reverse start order."""

    nodes: list[NodeProcess] = field(default_factory=list)

    def start(self, env: dict[str, str]) -> None:
        for node in self.nodes:
            node.start(env)

    def exited(self) -> NodeProcess | None:
        for node in self.nodes:
            if node.poll() is not None:
                return node
        return None

    def stop(self) -> dict[str, int | None]:
        codes = {}
        # The simulator first (no more samples), the recorder last (it sees everything).
        for node in sorted(self.nodes, key=lambda n: ["pm_sim", "pm_reference",
                                                       "pm_ilc_controller",
                                                       "pm_recorder"].index(n.name)):
            codes[node.name] = node.stop()
        return codes


class _SummaryListener:
    """A small rclpy node in the bring-up that follows ``iteration_summary``."""

    def __init__(self) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray

        from pm_description import interface as api
        from pm_description.ros_shell import qos_profile

        rclpy.init(args=["--ros-args", "--disable-rosout-logs"])
        self._rclpy = rclpy
        self.node = rclpy.create_node("pm_bringup")
        self.rows: dict[int, dict[str, Any]] = {}
        self.sim_status: dict[str, str] = {}
        self.node.create_subscription(DiagnosticArray, api.ITERATION_SUMMARY.name, self._on_summary,
                                      qos_profile(api.ITERATION_SUMMARY))
        self.node.create_subscription(DiagnosticArray, api.SIM_STATUS.name, self._on_sim_status,
                                      qos_profile(api.SIM_STATUS))

    def _on_summary(self, msg: Any) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if "iteration" not in values:
                continue
            row: dict[str, Any] = {"iteration": int(values["iteration"])}
            for name, *_ in COLUMNS[1:]:
                row[name] = float(values[name])
            row["barrier_samples"] = int(values.get("barrier_samples", "0"))
            self.rows[row["iteration"]] = row

    def _on_sim_status(self, msg: Any) -> None:
        for status in msg.status:
            self.sim_status = {kv.key: kv.value for kv in status.values}

    def spin_once(self, timeout: float) -> None:
        self._rclpy.spin_once(self.node, timeout_sec=timeout)

    def close(self) -> None:
        self.node.destroy_node()
        self._rclpy.try_shutdown()


def run_trial(scenario: Scenario, scenario_path: Path, iterations: int, clock_mode: str,
              bags: Path, trial: str, record: bool, timeout: float,
              log: Any = sys.stderr) -> tuple[Path, list[dict[str, Any]]]:
    """Run one trial; returns its folder and the per-iteration rows."""
    folder = bags / trial
    if folder.exists() and any(folder.iterdir()):
        raise ScenarioError(f"trial folder '{folder}' exists and is not empty; choose another "
                            "--trial name")
    folder.mkdir(parents=True, exist_ok=True)
    params = folder / "params.yaml"
    params.write_text(f"# pm_bringup: scenario '{scenario.name}' from {scenario_path}\n"
                      + scenario.to_yaml())
    buffers = folder / "buffers"
    subscribers = 2 + (1 if record else 0)  # controller, reference (+ recorder) on joint_states
    nodes: list[NodeProcess] = []
    if record:
        nodes.append(NodeProcess("pm_recorder", node_command("pm_recorder", params, {
            "bag.folder": str(folder), "bag.trial": trial, "scenario_file": str(params)}),
            folder / "logs" / "pm_recorder.log"))
    nodes.append(NodeProcess("pm_ilc_controller", node_command("pm_ilc_controller", params, {
        "trial.iterations": iterations, "buffers.directory": str(buffers),
        "start.min_command_subscribers": 1 + int(record),
        "start.min_state_subscribers": int(record)}),
        folder / "logs" / "pm_ilc_controller.log"))
    nodes.append(NodeProcess("pm_reference", node_command("pm_reference", params, {
        "start.min_reference_subscribers": int(record)}), folder / "logs" / "pm_reference.log"))
    nodes.append(NodeProcess("pm_sim", node_command("pm_sim", params, {
        "clock_mode": clock_mode, "start.min_subscribers": subscribers,
        "start.min_pressure_subscribers": int(record),
        "start.min_command_publishers": 1,
        "trial.iterations": iterations}), folder / "logs" / "pm_sim.log"))
    processes = TrialProcesses(nodes)
    listener = _SummaryListener()
    env = dict(os.environ)
    started = time.monotonic()
    interrupted = False
    failed: NodeProcess | None = None
    shown = 0
    finished_at: float | None = None
    arrivals: dict[int, float] = {}
    try:
        processes.start(env)
        print(f"[pm_bringup] trial '{trial}': {iterations} iterations of {scenario.name}, "
              f"{clock_mode} clock, {'recording' if record else 'not recording'}", file=log)
        while True:
            listener.spin_once(0.05)
            rows = listener.rows
            new = sorted(i for i in rows if i > shown)
            for i in new:
                r = rows[i]
                arrivals[i] = time.monotonic()
                print(f"[pm_bringup] iteration {i:3d}  rms e1 {r['rms_e1']:.3e} m  "
                      f"max|gamma2| {r['max_gamma2']:.3e} m/s  "
                      f"({time.monotonic() - started:.1f} s)", file=log, flush=True)
                shown = i
            if iterations in rows:
                # Wait for the plant's final status (its late/missing counts), briefly.
                if finished_at is None:
                    finished_at = time.monotonic()
                if (listener.sim_status.get("trial_complete") == "true"
                        or time.monotonic() - finished_at > 5.0):
                    break
            failed = processes.exited()
            if failed is not None:
                break
            if time.monotonic() - started > timeout:
                raise TimeoutError(f"trial did not finish {iterations} iterations in {timeout:g} s")
    except KeyboardInterrupt:
        interrupted = True
    finally:
        codes = processes.stop()
        listener.close()
    rows = [listener.rows[i] for i in sorted(listener.rows)]
    if rows:
        write_csv(rows, folder / "summary.csv")
    done = sorted(arrivals)
    if len(done) >= 2:
        # Between the first and the last iteration end: start-up excluded.
        span = arrivals[done[-1]] - arrivals[done[0]]
        samples = (len(done) - 1) * scenario.reference().samples
        print(f"[pm_bringup] loop throughput: {samples} samples in {span:.2f} s = "
              f"{samples / span:.0f} samples/s ({clock_mode}, "
              f"{'recording' if record else 'not recording'}, iterations "
              f"{done[1]}-{done[-1]})", file=log)
    status = listener.sim_status
    if status:
        print(f"[pm_bringup] plant: {status.get('samples_published', '?')} samples, late "
              f"commands {status.get('late_commands', '?')}, missing commands "
              f"{status.get('missing_commands', '?')} ({status.get('clock_mode', clock_mode)}); "
              f"{status.get('samples_before_first_command', '0')} samples held before the "
              f"first command, {status.get('tick_overruns', '0')} tick overruns", file=log)
    if failed is not None:
        raise RuntimeError(f"node {failed.name} exited with code {failed.poll()} during the "
                           f"trial; its log ({failed.log_path}) ends:\n{failed.log_tail()}")
    bad = {name: code for name, code in codes.items() if code not in (0, None, -2, 130)}
    if bad:
        print(f"[pm_bringup] warning: exit codes {bad}; see {folder / 'logs'}", file=log)
    if interrupted:
        print("[pm_bringup] interrupted: every node stopped", file=log)
    return folder, rows


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pm_bringup",
        description="Run a BLF-ILC trial through ROS 2: simulator, reference, controller and "
                    "recorder as separate processes; the trial is recorded to bags/<trial>/.")
    parser.add_argument("--scenario", type=Path, help="scenario YAML (a ROS 2 params file)")
    parser.add_argument("--case", choices=PAPER_CASES, default="paper_case1",
                        help="shipped scenario when no --scenario (paper_case1)")
    parser.add_argument("--iterations", type=int, default=20, help="learning iterations (20)")
    parser.add_argument("--clock-mode", choices=("lockstep", "realtime"), default="lockstep",
                        help="lockstep (default; deterministic) or realtime (1 kHz wall clock; "
                             "starts from rest with a lead-in unless --set initial_state.mode)")
    parser.add_argument("--bags", type=Path, default=Path("bags"), help="bag folder (bags)")
    parser.add_argument("--trial", help="trial name (default: <scenario>_<mode>_<time>)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override a scenario parameter; repeatable")
    parser.add_argument("--no-record", action="store_true", help="run without recording a bag")
    parser.add_argument("--timeout", type=float, default=None,
                        help="wall-clock limit in s (default: generous for the mode)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    try:
        if args.iterations < 1:
            raise ScenarioError(f"--iterations {args.iterations} must be >= 1")
        path = args.scenario if args.scenario is not None else paper_scenario_path(args.case)
        overrides = parse_overrides(args.set)
        if args.clock_mode == "realtime" and "initial_state__mode" not in overrides:
            # A realtime trial starts from rest, as a rig does, and runs the lead-in: the
            # paper's on-orbit start needs the plant moving at exactly t0, which only
            # lockstep can arrange (a realtime controller takes over ~0.1 s late).
            overrides["initial_state__mode"] = "rest"
        scenario = load_scenario(path).with_values(**overrides)
        reference = scenario.reference()
        plant = scenario.plant()
        lead = scenario.lead_in(reference)
        check_preconditions(scenario.controller(), reference, scenario.position_limit,
                            scenario.velocity_limit, plant,
                            None if lead is not None else scenario.initial_state(reference),
                            sample_period=reference.dt)
        trial = args.trial or (f"{scenario.name}_{args.clock_mode}_"
                               f"{datetime.now().strftime('%Y%m%d-%H%M%S')}")
        seconds = args.iterations * reference.period + (lead.period if lead else 0.0)
        timeout = args.timeout if args.timeout is not None else 60.0 + 10.0 * seconds
        folder, rows = run_trial(scenario, Path(path), args.iterations, args.clock_mode,
                                 args.bags, trial, not args.no_record, timeout)
    except (ScenarioError, TrajectoryError) as exc:
        print(f"pm_bringup: error: {exc}", file=sys.stderr)
        return 2
    except (RuntimeError, TimeoutError) as exc:
        print(f"pm_bringup: {exc}", file=sys.stderr)
        return 1
    settings = scenario.controller()
    limits = Limits(float(settings.kb1), float(settings.kb2), scenario.position_limit,
                    scenario.velocity_limit)
    if rows:
        print(format_table(rows, title=f"{trial}: {len(rows)} iterations "
                                       f"(kb1 = {limits.kb1:g} m, kb2 = {limits.kb2:g} m/s)"))
    print(f"\ntrial folder: {folder}/")
    if not args.no_record:
        print(f"  bag:       {folder}/  (rosbag2, MCAP storage: metadata.yaml + {trial}_0.mcap)")
    print(f"  summary:   {folder / 'summary.csv'}")
    print(f"  buffers:   {folder / 'buffers'}/")
    print(f"  logs:      {folder / 'logs'}/")
    return 0 if len(rows) >= args.iterations else 1


if __name__ == "__main__":
    sys.exit(main())
