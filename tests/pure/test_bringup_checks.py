"""``pm_bringup``'s own checks and process hygiene, without ROS.

* its nodes die with it, SIGKILL included (:func:`~pm_bringup.bringup.die_with_parent`);
* it lists only the trial files that exist;
* what the user typed (``--param``, ``--trial``, ``--iterations``, a relative
  ``trajectory.file``) is checked before any node starts, with one clear error.
"""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from pm_bringup import bringup, checks
from pm_bringup.trial_lock import TrialLock
from pm_description.scenario import ScenarioError, load_scenario, paper_scenario_path


def _gone(pid: int) -> bool:
    """Return True once ``pid`` has exited (reaped, or a zombie nobody waits for)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return True
    return state == "Z"


_PARENT = """
import os, subprocess, sys, time
from pm_bringup.bringup import die_with_parent
child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"],
                         preexec_fn=die_with_parent(os.getpid()))
print(child.pid, flush=True)
time.sleep(120)
"""


def test_a_child_started_by_bringup_dies_when_bringup_is_killed_with_sigkill():
    parent = subprocess.Popen([sys.executable, "-c", _PARENT], stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        assert not _gone(child)
        parent.kill()          # SIGKILL: no handler of the parent runs
        parent.wait(10.0)
        deadline = time.monotonic() + 20.0
        while not _gone(child):
            assert time.monotonic() < deadline, f"child {child} outlived its killed parent"
            time.sleep(0.02)
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()


def test_a_child_whose_parent_died_before_the_prctl_gets_the_signal_at_once():
    arm = bringup.die_with_parent(parent_pid=1)   # not our parent: as if it had died
    child = subprocess.run([sys.executable, "-c", "import time; time.sleep(120)"],
                           preexec_fn=arm, timeout=20.0)
    assert child.returncode == -signal.SIGTERM


def test_only_the_trial_files_that_exist_are_listed(tmp_path: Path):
    folder = tmp_path / "t"
    (folder / "logs").mkdir(parents=True)
    assert bringup.trial_paths(folder, "t", record=True) == [f"  logs:      {folder / 'logs'}/"]
    (folder / "t_0.mcap").write_bytes(b"")
    lines = bringup.trial_paths(folder, "t", record=True)
    assert "incomplete: no metadata.yaml" in lines[0] and "recover" in lines[0]
    (folder / "metadata.yaml").write_text("")
    (folder / "summary.csv").write_text("")
    (folder / "buffers").mkdir()
    lines = bringup.trial_paths(folder, "t", record=True)
    assert [line.split()[0] for line in lines] == ["bag:", "summary:", "buffers:", "logs:"]
    assert not any("bag:" in line for line in bringup.trial_paths(folder, "t", record=False))


_STUBBORN = """
import signal, sys, time
# as a node's rclpy does, whatever it inherited (a background job of a non-interactive
# shell starts with SIGINT ignored)
signal.signal(signal.SIGINT, signal.default_int_handler)
for name in sys.argv[1:]:
    signal.signal(getattr(signal, name), signal.SIG_IGN)
print("ready", flush=True)
time.sleep(120)
"""


def test_a_node_that_ignores_the_stop_signals_is_escalated_and_named(tmp_path: Path):
    nodes = [bringup.NodeProcess(name, [sys.executable, "-c", _STUBBORN, *ignored],
                                 tmp_path / f"{name}.log")
             for name, ignored in (("polite", ()), ("deaf_to_sigint", ("SIGINT",)),
                                   ("deaf_to_both", ("SIGINT", "SIGTERM")))]
    # The polite one is given all the time a loaded machine needs to act on SIGINT (it
    # returns as soon as it has); the deaf ones never act on what they ignore, so a short
    # grace only shortens the test.
    polite = bringup.TrialProcesses(nodes[:1])
    deaf = bringup.TrialProcesses(nodes[1:])
    polite.start({"PATH": "/usr/bin:/bin"})
    deaf.start({"PATH": "/usr/bin:/bin"})
    try:
        deadline = time.monotonic() + 20.0
        while not all("ready" in (n.log_path.read_text() if n.log_path.exists() else "")
                      for n in nodes):
            assert time.monotonic() < deadline, "the stand-ins did not start"
            time.sleep(0.02)
        codes = {**polite.stop(plant_grace=0.0, timeout=60.0),
                 **deaf.stop(plant_grace=0.0, timeout=0.5)}
    finally:
        for node in nodes:
            if node.poll() is None and node.process is not None:
                node.process.kill()
    assert codes == {"polite": -signal.SIGINT, "deaf_to_sigint": -signal.SIGTERM,
                     "deaf_to_both": -signal.SIGKILL}
    assert polite.forced == {}
    assert deaf.forced == {"deaf_to_sigint": "SIGTERM", "deaf_to_both": "SIGKILL"}


# --- what the user typed -------------------------------------------------------------

def test_every_node_s_own_parameters_are_the_ones_its_source_declares():
    """NODE_OWN_PARAMETERS against the declare_extra calls (name and default's type)."""
    import ast

    src = Path(__file__).resolve().parents[2] / "src"
    plant_side = "pm_sim_node/pm_sim_node/plant_side.py"
    # (file, the function whose declares are the node's, or None: the whole file)
    sources = {"pm_recorder": [("pm_bag/pm_bag/recorder_node.py", None)],
               "pm_ilc_controller": [("pm_ilc_controller/pm_ilc_controller/controller_node.py",
                                      None)],
               "pm_reference": [("pm_reference/pm_reference/reference_node.py", None)],
               "pm_foxglove_bridge": [("pm_foxglove_bridge/pm_foxglove_bridge/bridge_node.py",
                                       None)],
               "pm_sim": [("pm_sim_node/pm_sim_node/sim_node.py", None),
                          (plant_side, "declare_sim_settings"),
                          (plant_side, "declare_plant_start")],
               "pm_rig_driver": [("pm_rig_driver/pm_rig_driver/driver_node.py", None),
                                 (plant_side, "declare_plant_start")]}
    for node, files in sources.items():
        declared: dict[str, type] = {}
        for file, function in files:
            tree = ast.parse((src / file).read_text())
            if function is not None:
                (tree,) = [f for f in tree.body
                           if isinstance(f, ast.FunctionDef) and f.name == function]
            for call in ast.walk(tree):
                if (isinstance(call, ast.Call) and getattr(call.func, "id", "") == "declare_extra"
                        and isinstance(call.args[1], ast.Constant)):
                    default = call.args[2]   # a literal's type; None: an expression
                    declared[call.args[1].value] = (type(default.value)
                                                    if isinstance(default, ast.Constant) else None)
        assert declared, f"no declare_extra found for {node}: {files}"
        own = {name: type(value) for name, value in checks.NODE_OWN_PARAMETERS[node].items()}
        for name, kind in declared.items():
            assert name in own, f"{node} declares {name!r}: add it to NODE_OWN_PARAMETERS"
            assert kind is None or own[name] is kind, (node, name, kind)
    controller = checks.NODE_OWN_PARAMETERS["pm_ilc_controller"]
    assert {"watchdog.timeout", "faults.barrier"} <= set(controller)


def test_a_typo_in_a_param_name_is_refused_with_the_closest_names():
    with pytest.raises(ScenarioError) as err:
        checks.check_node_params({"pm_ilc_controller": {"watchdog.timout": 0.2}})
    text = str(err.value)
    assert "pm_ilc_controller has no parameter 'watchdog.timout'" in text
    assert "did you mean watchdog.timeout" in text
    with pytest.raises(ScenarioError, match="own parameters: .*liveliness.lease"):
        checks.check_node_params({"pm_reference": {"zzz": 1}})


def test_a_scenario_parameter_in_param_is_sent_to_set():
    with pytest.raises(ScenarioError, match="scenario parameter: use --set gains.k1=5.0"):
        checks.check_node_params({"pm_ilc_controller": {"gains.k1": 5.0}})


def test_an_int_where_a_double_belongs_is_that_double_and_other_types_are_refused():
    out = checks.check_node_params({"pm_ilc_controller": {"watchdog.timeout": 1,
                                                          "faults.barrier": False}})
    value = out["pm_ilc_controller"]["watchdog.timeout"]
    assert value == 1.0 and isinstance(value, float)
    assert bringup.node_command("pm_ilc_controller", Path("p.yaml"), out["pm_ilc_controller"])[
        -3:] == ["watchdog.timeout:=1.0", "-p", "faults.barrier:=false"]
    with pytest.raises(ScenarioError, match="watchdog.timeout = 'soon' must be a double"):
        checks.check_node_params({"pm_ilc_controller": {"watchdog.timeout": "soon"}})
    with pytest.raises(ScenarioError, match="faults.barrier = 1 must be true or false"):
        checks.check_node_params({"pm_ilc_controller": {"faults.barrier": 1}})


def test_a_buffers_directory_that_does_not_exist_is_refused(tmp_path: Path):
    missing = tmp_path / "nowhere"
    with pytest.raises(ScenarioError, match="'.*nowhere' does not exist"):
        checks.check_node_params({"pm_ilc_controller": {"buffers.directory": str(missing)}})
    missing.mkdir()
    checks.check_node_params({"pm_ilc_controller": {"buffers.directory": str(missing)}})


@pytest.mark.parametrize("name", ["../../x", "a/b", "..", ".hidden", "", "x" * 101, "a b"])
def test_a_trial_name_that_is_not_one_folder_inside_bags_is_refused(name: str):
    with pytest.raises(ScenarioError, match="must be one folder name inside --bags"):
        checks.check_trial_name(name)


@pytest.mark.parametrize("trial,namespace", [
    ("paper_case1_lockstep_20261215-160000", "/paper_case1_lockstep_20261215_160000"),
    ("2024.run", "/t_2024_run"), ("a--b__c", "/a_b_c"), ("stop", "/stop")])
def test_each_trial_has_a_valid_ros_namespace(trial: str, namespace: str):
    assert checks.trial_namespace(trial) == namespace


def test_iterations_whose_stamps_overflow_a_ros_stamp_are_refused():
    checks.check_iterations(20, 20 * 10.0, 0.0)
    with pytest.raises(ScenarioError, match=r"--iterations 100000000000000000000: .*int32"):
        checks.check_iterations(10**20, 10**20 * 10.0, 0.0)
    with pytest.raises(ScenarioError, match="must be >= 1"):
        checks.check_iterations(0, 0.0, 0.0)
    with pytest.raises(ScenarioError, match="does not fit"):   # realtime: from the wall clock
        checks.check_iterations(10**7, 10**7 * 40.0, 1.8e9)


def test_a_relative_trajectory_file_is_resolved_against_the_scenario_folder(tmp_path: Path):
    folder = tmp_path / "scenarios"
    folder.mkdir()
    reference = load_scenario(paper_scenario_path("paper_case1")).reference()
    points = list(zip(reference.x1, reference.x2, reference.x2_dot)) + [reference.end_state]
    rows = ["t,x1r,x2r,x2r_dot"] + [",".join(repr(float(v)) for v in (k * reference.dt, *p))
                                    for k, p in enumerate(points)]
    (folder / "ref.csv").write_text("\n".join(rows) + "\n")
    text = paper_scenario_path("paper_case1").read_text()
    (folder / "s.yaml").write_text(text)
    scenario = load_scenario(folder / "s.yaml").with_values(
        trajectory__kind="file", trajectory__file="ref.csv")
    absolute = checks.with_absolute_files(scenario)
    assert absolute.get("trajectory.file") == str(folder / "ref.csv")
    # the copy in a trial folder elsewhere reads the same file
    copy = tmp_path / "bags" / "t" / "params.yaml"
    copy.parent.mkdir(parents=True)
    copy.write_text(absolute.to_yaml())
    assert load_scenario(copy).reference().samples == reference.samples
    assert checks.with_absolute_files(absolute) == absolute


@pytest.mark.parametrize("argv,words", [
    (["--param", "pm_ilc_controller:watchdog.timout=1"], "has no parameter 'watchdog.timout'"),
    (["--param", "pm_ilc_controller:faults.barrier=maybe"], "must be true or false"),
    (["--trial", "../../x"], "must be one folder name inside --bags"),
    (["--iterations", "100000000000000000000"], "does not fit in a ROS stamp"),
    (["--param", "pm_ilc_controller:buffers.directory=/no/such/folder"], "does not exist"),
])
def test_bad_arguments_get_one_clear_line_and_exit_2_before_any_node_starts(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
        argv: list[str], words: str):
    monkeypatch.setattr(bringup, "run_trial", lambda *a, **k: pytest.fail("a trial started"))
    code = bringup.main(["--bags", str(tmp_path), *argv])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("pm_bringup: error: ") and words in err, err


def test_a_read_only_bags_folder_gets_one_line_naming_the_folder(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch):
    import errno

    def read_only(self: Path, *args: object, **kwargs: object) -> None:
        raise OSError(errno.EROFS, "Read-only file system", str(self))

    monkeypatch.setattr(Path, "mkdir", read_only)
    code = bringup.main(["--bags", str(tmp_path / "ro"), "--trial", "t", "--iterations", "1"])
    err = capsys.readouterr().err
    assert code == 1
    assert err == f"pm_bringup: error: {tmp_path / 'ro' / 't'}: Read-only file system\n"


# --- a namespace per trial -----------------------------------------------------------

def test_every_node_runs_in_the_trial_namespace_and_reads_its_sections_there(tmp_path: Path):
    import yaml

    scenario = load_scenario(paper_scenario_path("paper_case1"))
    doc = yaml.safe_load(bringup.namespaced_params(scenario.to_yaml(), "/t1"))
    original = yaml.safe_load(scenario.to_yaml())
    assert set(doc) == {key if key == "/**" else f"/t1/{key}" for key in original}
    assert doc["/t1/pm_sim"] == original["pm_sim"] and doc["/**"] == original["/**"]
    cmd = bringup.node_command("pm_sim", Path("p.yaml"), {"clock_mode": "lockstep"}, "/t1")
    assert cmd[3:] == ["--ros-args", "-r", "__ns:=/t1", "--params-file", "p.yaml",
                       "-p", "clock_mode:=lockstep"]


def test_run_trial_gives_every_node_the_trial_namespace(monkeypatch: pytest.MonkeyPatch,
                                                        tmp_path: Path):
    started: list[list[str]] = []

    def start(self: bringup.TrialProcesses, env: dict[str, str], rt_priority: int = 0) -> None:
        started.extend(node.command for node in self.nodes)
        raise KeyboardInterrupt

    class Listener:
        rows: dict[int, Any] = {}
        sim_status: dict[str, str] = {}
        controller_events: list[tuple[str, str, str]] = []

        def __init__(self, namespace: str) -> None:
            assert namespace == "/two_2"

        def discovery_state(self) -> str:
            return ""

        def nodes_in_namespace(self, listen_s: float, until_found: bool = False) -> list[str]:
            return []

        def close(self) -> None:
            pass

    monkeypatch.setattr(bringup.TrialProcesses, "start", start)
    monkeypatch.setattr(bringup.TrialProcesses, "stop", lambda self, *a, **k: {})
    monkeypatch.setattr(bringup, "_SummaryListener", Listener)
    path = paper_scenario_path("paper_case1")
    bringup.run_trial(load_scenario(path), Path(path), 1, "lockstep", tmp_path, "two-2",
                      record=True, timeout=5.0, log=io.StringIO())
    assert len(started) == 4
    for command in started:
        at = command.index("-r")
        assert command[at + 1] == "__ns:=/two_2", command
        params = Path(command[command.index("--params-file") + 1])
        assert "/two_2/pm_" in params.read_text()
    assert (tmp_path / "two-2" / "params.yaml").read_text().count("/two_2") == 0


# --- what the trial lost -------------------------------------------------------------

def test_the_bag_s_counts_are_checked_against_the_plant_s_final_count():
    final = {"trial_complete": "true", "samples_published": "5000"}
    full = {"/t/joint_states": 5000, "/t/pressure": 5000, "/t/reference": 5000,
            "/t/reference_trajectory": 1}
    assert bringup.bag_losses(full, final, "/t") == []
    # the latched trajectory, sent once: a bag without it is a loss (the trial's t0)
    (line,) = bringup.bag_losses(dict(full, **{"/t/reference_trajectory": 0}), final, "/t")
    assert line.startswith("the bag lacks /t/reference_trajectory")
    short = dict(full, **{"/t/joint_states": 4751})
    (line,) = bringup.bag_losses(short, final, "/t")
    assert line == ("the bag lost 249 of the 5000 /t/joint_states messages the plant published "
                    "(it holds 4751)")
    (line,) = bringup.bag_losses(dict(full, **{"/t/pressure": 10000}), final, "/t")
    assert "5000 more than the 5000 the plant published: a second publisher?" in line
    assert len(bringup.bag_losses({}, final, "/t")) == 3
    # no final status (an interrupted trial): nothing to compare with
    assert bringup.bag_losses(short, {"samples_published": "5000"}, "/t") == []
    assert bringup.bag_losses(short, {"trial_complete": "true"}, "/t") == []


def _row(i: int) -> dict[str, Any]:
    from pm_ilc_controller.metrics import COLUMNS

    return {"iteration": i, **{name: 1e-4 for name, *_ in COLUMNS[1:]}, "barrier_samples": 0}


class _QuietListener:
    """A stand-in for bring-up's listener on a graph with nothing else in it."""

    def __init__(self, namespace: str) -> None:
        pass

    def nodes_in_namespace(self, listen_s: float, until_found: bool = False) -> list[str]:
        return []

    def spin_once(self, timeout: float) -> None:
        pass

    def summary_publisher_matched(self) -> bool:
        return True

    def other_publishers(self) -> str:
        return ""

    def discovery_state(self) -> str:
        return ""

    def close(self) -> None:
        pass


def test_a_controller_fault_is_printed_with_its_reason_and_a_failed_buffer_save_is_a_loss(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    class Listener(_QuietListener):
        rows = {1: _row(1)}
        sim_status = {"trial_complete": "true", "samples_published": "1000"}
        controller_events = [
            ("fault", "buffer_save", "saving the learning buffers of iteration 1 failed: "
                                     "buffers/latest.npz: No space left on device"),
            ("running", "", "reset")]

    monkeypatch.setattr(bringup.TrialProcesses, "start", lambda self, *a, **k: None)
    monkeypatch.setattr(bringup.TrialProcesses, "stop", lambda self, *a, **k: {})
    monkeypatch.setattr(bringup, "_SummaryListener", Listener)
    path = paper_scenario_path("paper_case1")
    log = io.StringIO()
    losses: list[str] = []
    bringup.run_trial(load_scenario(path), Path(path), 1, "lockstep", tmp_path, "f",
                      record=False, timeout=30.0, log=log, losses=losses)
    lines = log.getvalue().splitlines()
    assert ("[pm_bringup] controller: fault (buffer_save): saving the learning buffers of "
            "iteration 1 failed: buffers/latest.npz: No space left on device") in lines
    assert "[pm_bringup] controller: running: reset" in lines
    assert losses == ["the controller could not save its learning buffers: saving the learning "
                      "buffers of iteration 1 failed: buffers/latest.npz: No space left on "
                      "device"]


def test_a_summary_csv_that_cannot_be_written_is_a_loss_naming_it(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    import errno

    def full(rows: Any, path: Path) -> None:
        path.write_text("iter")            # a half-written file ...
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(bringup, "write_csv", full)
    folder = tmp_path / "f"

    class Listener(_QuietListener):
        rows = {1: _row(1)}
        sim_status = {"trial_complete": "true"}
        controller_events: list[tuple[str, str, str]] = []

    monkeypatch.setattr(bringup.TrialProcesses, "start", lambda self, *a, **k: None)
    monkeypatch.setattr(bringup.TrialProcesses, "stop", lambda self, *a, **k: {})
    monkeypatch.setattr(bringup, "_SummaryListener", Listener)
    path = paper_scenario_path("paper_case1")
    losses: list[str] = []
    bringup.run_trial(load_scenario(path), Path(path), 1, "lockstep", tmp_path, "f",
                      record=False, timeout=30.0, log=io.StringIO(), losses=losses)
    assert losses == [f"could not write {folder / 'summary.csv'}: No space left on device"]
    assert not (folder / "summary.csv").exists()          # ... is not left to look like one
    assert not any("summary:" in line for line in bringup.trial_paths(folder, "f", False))


# --- one trial per namespace and domain on this machine ---------------------------------

_HOLD_LOCK = """
import sys, time
from pm_bringup.trial_lock import TrialLock
lock = TrialLock(sys.argv[1], sys.argv[2])
print("held" if lock.acquire() is None else "refused", flush=True)
time.sleep(120)
"""


def test_a_trial_s_lock_names_the_process_holding_it_and_dies_with_it():
    namespace = f"/lock_test_{os.getpid()}"
    holder = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, "7", namespace],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        second = TrialLock("7", namespace)
        assert second.acquire() == holder.pid
        assert TrialLock("8", namespace).acquire() is None       # another domain: free
        holder.kill()                                            # SIGKILL: no clean-up
        holder.wait(60.0)
        assert second.acquire() is None                          # the kernel released it
        assert TrialLock("7", namespace).acquire() == os.getpid()
        second.release()
        assert TrialLock("7", namespace).acquire() is None
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait(60.0)
