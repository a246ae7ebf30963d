"""Helpers for tests that start real node processes (imported by the ROS tests)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

from pm_description.interface import sample_period_ns
from pm_description.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
PARAMS = ROOT / "src" / "pm_description" / "config" / "paper_case1.yaml"
#: every package of this tree (a folder of src/ with a package.xml), first on a child's path
PYTHONPATH = os.pathsep.join(str(p.parent) for p in sorted((ROOT / "src").glob("*/package.xml")))
#: the sample period of PARAMS [ns]
DT_NS = sample_period_ns(load_scenario(PARAMS).sample_rate)


def child_env() -> dict[str, str]:
    """Return the environment of a node process: this tree's sources first, unbuffered output."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [PYTHONPATH, env.get("PYTHONPATH")]))
    env["PYTHONUNBUFFERED"] = "1"
    return env


class Process:
    """A node process (``python -m module args``) with its output in files.

    Stopped by PID (SIGINT, 5 s, then SIGKILL).  ``stdin=True``: lines can be sent to it
    (:meth:`send`).
    """

    def __init__(self, module: str, args: list[str], log_dir: Path, stdin: bool = False) -> None:
        name = module.rsplit(".", 1)[-1]
        self.out_path, self.err_path = log_dir / f"{name}.out", log_dir / f"{name}.err"
        self._out, self._err = self.out_path.open("w"), self.err_path.open("w")
        self.proc = subprocess.Popen([sys.executable, "-m", module, *args], env=child_env(),
                                     stdin=subprocess.PIPE if stdin else None, text=stdin,
                                     stdout=self._out, stderr=self._err)

    def output(self) -> str:
        self._out.flush()
        self._err.flush()
        return self.out_path.read_text() + self.err_path.read_text()

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None, "started without stdin=True"
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        if self.proc.stdin is not None:
            try:
                self.proc.stdin.close()
            except BrokenPipeError:
                pass
        self._out.close()
        self._err.close()


def own_context():
    """Yield a new rclpy Context, initialised, and shut it down afterwards (a fixture body)."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)
