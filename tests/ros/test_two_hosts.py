"""Two hosts: the plant in one network namespace, the rest of the trial in another.

The other namespace runs controller + reference + recorder; the two are joined by a
veth pair, with discovery limited to that link.

The namespaces are children of the test's own (CI runs the suite inside
``unshare -n``; ``scripts/rosns`` too): each "host" is a holder process made
by ``unshare -n``, the veth pair is created here and one end moved into each,
and the nodes are started in them with ``nsenter --net``.  When the holders
exit the namespaces and the veth pair vanish (torn down by PID in a finally).

Discovery (what docs/rig.md prescribes for two machines):
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (automatic discovery among the nodes
of one host only) and ``ROS_STATIC_PEERS`` = the other host's link address, so
the only discovery between the hosts is unicast over the link (``OFF`` would
switch the static peers off too: measured).  ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``
keeps the data off shared memory, which both namespaces could reach through
the same ``/dev/shm`` (Fast DDS did not use it across them with its default
transports either: 2.2 MB crossed the link both ways; the setting keeps the
test from depending on that).  The veth byte counters prove the trial crossed
the link.

The trial is lockstep (2 iterations from the paper's initial condition), so
it is checked against the offline run sample for sample, as tests/test_trial.py
does on one host.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pm_description.scenario import load_scenario, paper_scenario_path
from pm_ilc_controller.simulation import simulate

from support.node_processes import DT_NS, PARAMS, PYTHONPATH

pytestmark = pytest.mark.ros

ITERATIONS = 2
NET = "10.231.77"
ADDR_PLANT, ADDR_CONTROL = f"{NET}.1", f"{NET}.2"


def _run(*cmd: str) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=20)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {proc.stderr.strip()}")


class Host:
    """A network namespace held by ``unshare -n sleep``; commands run in it via nsenter."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.holder = subprocess.Popen(["unshare", "-n", "--", "sleep", "600"])
        deadline = time.monotonic() + 5.0
        own = os.readlink("/proc/self/ns/net")
        while os.readlink(f"/proc/{self.holder.pid}/ns/net") == own:
            if self.holder.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"unshare -n did not make a namespace for {name}")
            time.sleep(0.01)
        self.procs: list[tuple[str, subprocess.Popen, Path]] = []

    def prefix(self) -> list[str]:
        return ["nsenter", f"--net=/proc/{self.holder.pid}/ns/net", "--"]

    def run(self, *cmd: str) -> None:
        _run(*self.prefix(), *cmd)

    def start(self, module: str, args: list[str], log_dir: Path, env: dict[str, str]) -> Path:
        log = log_dir / f"{self.name}_{module.rsplit('.', 1)[-1]}.log"
        with log.open("w") as out:
            proc = subprocess.Popen([*self.prefix(), sys.executable, "-m", module, *args],
                                    stdout=out, stderr=subprocess.STDOUT, env=env)
        self.procs.append((module, proc, log))
        return log

    def stop(self) -> None:
        for _module, proc, _log in reversed(self.procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for _module, proc, _log in reversed(self.procs):
            try:
                proc.wait(8.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)
        self.holder.kill()
        self.holder.wait(5.0)


def _link_bytes(host: Host, dev: str) -> int:
    """Return the bytes received on ``dev`` in the host.

    /proc/net/dev is per network namespace; /sys/class/net is not, without remounting
    sysfs.
    """
    out = subprocess.run([*host.prefix(), "cat", "/proc/net/dev"], capture_output=True,
                         text=True, timeout=10).stdout
    for line in out.splitlines():
        name, sep, counters = line.partition(":")
        if sep and name.strip() == dev:
            return int(counters.split()[0])
    raise AssertionError(f"no {dev} in {host.name}'s /proc/net/dev:\n{out}")


@pytest.fixture
def two_hosts():
    for tool in ("unshare", "nsenter", "ip"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} not installed")
    if os.geteuid() != 0:
        pytest.skip("needs root (network namespaces and a veth pair)")
    hosts: list[Host] = []
    try:
        plant, control = Host("plant"), Host("control")
        hosts += [plant, control]
        # The pair is made in the test's namespace and each end moved into a host (a pair
        # left behind by a killed run is removed first).
        subprocess.run(["ip", "link", "del", "pm2h_a"], capture_output=True, timeout=10)
        _run("ip", "link", "add", "pm2h_a", "type", "veth", "peer", "name", "pm2h_b")
        _run("ip", "link", "set", "pm2h_a", "netns", str(plant.holder.pid))
        _run("ip", "link", "set", "pm2h_b", "netns", str(control.holder.pid))
        for host, dev, addr in ((plant, "pm2h_a", ADDR_PLANT), (control, "pm2h_b", ADDR_CONTROL)):
            host.run("ip", "link", "set", "lo", "up")
            host.run("ip", "addr", "add", f"{addr}/30", "dev", dev)
            host.run("ip", "link", "set", dev, "up")
        yield plant, control
    finally:
        for host in hosts:
            host.stop()
        # The pair went with the namespaces; if the move failed it is still here.
        subprocess.run(["ip", "link", "del", "pm2h_a"], capture_output=True, timeout=10)


def wait_for_text(path: Path, text: str, timeout: float, hosts) -> None:
    deadline = time.monotonic() + timeout
    while text not in path.read_text():
        for host in hosts:
            for module, proc, log in host.procs:
                if proc.poll() is not None:
                    pytest.fail(f"{module} in {host.name} exited with {proc.returncode}:\n"
                                f"{log.read_text()[-3000:]}")
        if time.monotonic() > deadline:
            logs = "\n".join(f"--- {h.name} {m}\n{lg.read_text()[-2000:]}"
                             for h in hosts for m, _p, lg in h.procs)
            pytest.fail(f"timed out after {timeout} s waiting for {text!r} in {path.name}\n{logs}")
        time.sleep(0.1)


def test_a_lockstep_trial_across_two_hosts_reproduces_the_offline_run(two_hosts, tmp_path):
    from pm_bringup.bringup import LOCKSTEP_SAFETY
    from support.trials import check_against_offline, decode

    def safety(node: str) -> list[str]:
        """Return pm_bringup's lockstep safety settings for ``node`` as ``-p`` arguments.

        A 1 s watchdog and liveliness lease: the simulated plant waits, and a short lease
        lapses on a loaded machine.
        """
        return [a for name, value in LOCKSTEP_SAFETY.get(node, {}).items()
                for a in ("-p", f"{name}:={value}")]

    plant, control = two_hosts
    env = dict(os.environ, PYTHONUNBUFFERED="1", ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               FASTDDS_BUILTIN_TRANSPORTS="UDPv4")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [PYTHONPATH, env.get("PYTHONPATH")]))
    plant_env = dict(env, ROS_STATIC_PEERS=ADDR_CONTROL)
    env["ROS_STATIC_PEERS"] = ADDR_PLANT
    bag = tmp_path / "bag"
    params = ["--ros-args", "--params-file", str(PARAMS)]
    before = _link_bytes(control, "pm2h_b")
    control.start("pm_bag.recorder_node", params + [
        "-p", f"bag.folder:={bag}", "-p", "bag.trial:=two_hosts",
        "-p", f"scenario_file:={PARAMS}"], tmp_path, env)
    control.start("pm_ilc_controller.controller_node", params + [
        "-p", f"trial.iterations:={ITERATIONS}", "-p", f"buffers.directory:={tmp_path / 'buf'}",
        "-p", "start.min_command_subscribers:=2", "-p", "start.min_state_subscribers:=1",
        *safety("pm_ilc_controller")], tmp_path, env)
    control.start("pm_reference.reference_node", params + [
        "-p", "start.min_reference_subscribers:=1", *safety("pm_reference")], tmp_path, env)
    sim_log = plant.start("pm_sim_node.sim_node", params + [
        "-p", "clock_mode:=lockstep", "-p", "start.min_subscribers:=3",
        "-p", "start.min_pressure_subscribers:=1", "-p", "start.min_command_publishers:=1",
        "-p", f"trial.iterations:={ITERATIONS}"], tmp_path, plant_env)
    wait_for_text(sim_log, "trial complete after", 60.0, (plant, control))
    crossed = _link_bytes(control, "pm2h_b") - before
    plant.stop()
    control.stop()     # SIGINT: the recorder closes the bag
    assert (bag / "metadata.yaml").is_file(), "the recorder did not close its bag"
    # 2 x 1000 states of ~100 bytes at least came over the link into the control host
    assert crossed > 2 * 1000 * 100, f"only {crossed} bytes crossed the veth link"
    print(f"\n{crossed} bytes crossed the veth link into the control host")
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    offline = simulate(scenario, ITERATIONS)
    check_against_offline(decode(bag), offline, DT_NS, scenario.nominal_pressure / 1000.0, 0,
                          iterations=ITERATIONS)
