#!/usr/bin/env python3
r"""Realtime trials beside a CPU hog: how many runs complete without a fault.

    scripts/rosns .venv/bin/python bench/robustness.py [--runs 5] [--iterations 20]
        [--case both] [--host both] [--priority 10] [--no-hog] [--quick]

Each run is the command the docs tell a rig user to run (docs/rig.md, "The
trial" and "Scheduling"; docs/running.md, "On a rig"), with the simulator in
the board's place::

    PM_ILC_RT_PRIORITY=10 .venv/bin/pm_bringup --case paper_case1 --iterations 20 \
        --clock-mode realtime [--host separate]

every setting the default (the controller's faults on), while one CPU hog
(``python3 -c 'while 1: pass'``, normal scheduling) runs beside it: started by
this script before each run, killed by its PID after it.  A run counts as
completed when ``pm_bringup`` exits 0 (every iteration summarised, nothing
lost) and the controller latched no fault.  The table gives, per case and host,
the runs completed out of the runs made, the faults seen, the late commands
(``pm_bringup``'s "plant:" line) and the load average.  Issue 14's target: 5 of
5 for both paper cases, 20 iterations each.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import common  # noqa: F401 - sets up the import path
from common import HOSTS, Section, hosts_argument, load_average, markdown_table, print_sections

CASES = ("paper_case1", "paper_case2")
HOG = "while 1: pass"
_FAULT = re.compile(r"\[pm_bringup\] controller: fault(?: \((?P<kind>[^)]*)\))?")
_LATE = re.compile(r"\[pm_bringup\] plant: (?P<samples>\d+) samples, late commands "
                   r"(?P<late>\d+)")


def _host_option(host: str) -> list[str]:
    """Return ``--host`` as the docs' command needs it: only where it is not the default.

    Realtime defaults to the composed host (``pm_bringup.bringup.default_host``); a
    tree from before that (and before the option) runs separate processes by default.
    """
    try:
        from pm_bringup.bringup import default_host
    except ImportError:
        default = "separate"
    else:
        default = default_host("realtime")
    return [] if host == default else ["--host", host]


def bringup_command(case: str, iterations: int, host: str, bags: Path, trial: str) -> list[str]:
    """Return the docs' rig command for the simulator (``--host`` only if not the default)."""
    program = Path(sys.executable).with_name("pm_bringup")
    cmd = [str(program)] if program.exists() else [sys.executable, "-m", "pm_bringup.bringup"]
    cmd += ["--case", case, "--iterations", str(iterations), "--clock-mode", "realtime",
            "--bags", str(bags), "--trial", trial]
    return cmd + _host_option(host)


def quoted_command(case: str, iterations: int, host: str, priority: int) -> str:
    """Return the command of one run as the page quotes it."""
    env = f"PM_ILC_RT_PRIORITY={priority} " if priority else ""
    return (f"{env}scripts/rosns .venv/bin/pm_bringup --case {case} --iterations {iterations} "
            "--clock-mode realtime" + "".join(f" {a}" for a in _host_option(host)))


def one_run(case: str, iterations: int, host: str, priority: int, hog: bool, folder: Path,
            index: int) -> dict:
    """Run one trial (with the hog beside it if ``hog``); return what it ended with."""
    env = dict(os.environ)
    if priority:
        env["PM_ILC_RT_PRIORITY"] = str(priority)
    else:
        env.pop("PM_ILC_RT_PRIORITY", None)
    trial = f"robust_{case}_{host}_{index}"
    cmd = bringup_command(case, iterations, host, folder, trial)
    hog_process = None
    if hog:
        hog_env = {k: v for k, v in os.environ.items() if k != "PM_ILC_RT_PRIORITY"}
        hog_process = subprocess.Popen([sys.executable, "-c", HOG], env=hog_env,
                                       stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                       stderr=subprocess.DEVNULL)
    load = load_average()
    started = time.monotonic()
    try:
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True,
                              timeout=120 + 10 * iterations)
        code, text = proc.returncode, proc.stdout + proc.stderr
    except subprocess.TimeoutExpired as exc:
        code = None
        text = ((exc.stdout or b"").decode(errors="replace")
                + (exc.stderr or b"").decode(errors="replace"))
    finally:
        if hog_process is not None:
            hog_process.kill()       # by its PID (Popen.kill signals that process only)
            hog_process.wait()
            print(f"[bench/robustness]   CPU hog pid {hog_process.pid} killed", file=sys.stderr,
                  flush=True)
    wall = time.monotonic() - started
    faults = [m.group("kind") or "fault" for m in _FAULT.finditer(text)]
    late = _LATE.search(text)
    reason = ""
    if code != 0:
        lines = [line for line in text.splitlines() if line.startswith("pm_bringup:")]
        reason = (lines[-1] if lines else f"exit {code}")[:120]
    shutil.rmtree(folder / trial, ignore_errors=True)
    return {"case": case, "host": host, "code": code, "faults": faults, "reason": reason,
            "completed": code == 0 and not faults, "wall_s": wall, "load_before": load,
            "hog_pid": hog_process.pid if hog_process is not None else None,
            "load_after": load_average(),
            "late": int(late.group("late")) if late else None,
            "samples": int(late.group("samples")) if late else None}


def run(runs: int = 5, iterations: int = 20, cases: tuple[str, ...] = CASES,
        hosts: tuple[str, ...] = HOSTS, priority: int = 10, hog: bool = True,
        log=sys.stderr) -> list[Section]:
    rows = []
    data: dict[str, dict] = {}
    folder = Path(tempfile.mkdtemp(prefix="pm_bench_robust_"))
    try:
        for case in cases:
            for host in hosts:
                results = []
                for index in range(runs):
                    print(f"[bench/robustness] {case}, {host} host, run {index + 1} of {runs}, "
                          f"{iterations} iterations{', CPU hog beside it' if hog else ''} "
                          f"(load {load_average()})", file=log, flush=True)
                    r = one_run(case, iterations, host, priority, hog, folder, index)
                    print(f"[bench/robustness]   {'' if r['completed'] else 'NOT '}"
                          f"completed (exit {r['code']}, faults {r['faults'] or 'none'}, "
                          f"late {r['late']}) {r['reason']}", file=log, flush=True)
                    results.append(r)
                done = sum(r["completed"] for r in results)
                faults: dict[str, int] = {}
                for r in results:
                    for kind in r["faults"] or ([] if r["completed"] or not r["reason"]
                                                else [r["reason"]]):
                        faults[kind] = faults.get(kind, 0) + 1
                lates = [r["late"] for r in results if r["late"] is not None]
                rows.append([case, host, f"{done} / {runs}",
                             "; ".join(f"{k} x{n}" for k, n in faults.items()) or "none",
                             ("n/a" if not lates else str(lates[0]) if len(lates) == 1
                              else f"{min(lates)}-{max(lates)}"),
                             f"{max(r['wall_s'] for r in results):.0f}",
                             results[0]["load_before"], results[-1]["load_after"],
                             f"`{quoted_command(case, iterations, host, priority)}`"])
                data[f"{case}_{host}"] = {"completed": done, "runs": runs, "results": results}
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    beside = "one CPU hog (`python3 -c 'while 1: pass'`) beside each run" if hog else "no hog"
    return [Section(
        f"Robustness: {iterations} realtime iterations, {beside}, {runs} runs per case and host",
        markdown_table(["case", "host", "completed without a fault", "faults / failures",
                        "late commands (range)", "longest run s", "load before first",
                        "load after last", "command"], rows),
        [f"`scripts/rosns .venv/bin/python bench/robustness.py --runs {runs} --iterations "
         f"{iterations} --priority {priority}{'' if hog else ' --no-hog'}`.  Each run: the "
         "command in the last column (docs/rig.md's, the simulator for the board), every "
         "setting the default; the hog is started before the run and killed by its PID "
         "after it.  Completed: exit 0 and no fault latched by the controller.  Late "
         "commands: the plant's count over the whole trial (lead-in included)."], data)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="runs per case and host (5)")
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--case", choices=(*CASES, "both"), default="both")
    parser.add_argument("--host", choices=(*HOSTS, "both"), default="both")
    parser.add_argument("--priority", type=int, default=10,
                        help="PM_ILC_RT_PRIORITY of the runs (10, as the docs say; 0 = unset)")
    parser.add_argument("--no-hog", action="store_true", help="without the CPU hog")
    parser.add_argument("--quick", action="store_true", help="1 run of 2 iterations each")
    args = parser.parse_args(argv)
    if args.runs < 1 or args.iterations < 1:
        parser.error(f"--runs {args.runs} and --iterations {args.iterations} must be >= 1")
    if not 0 <= args.priority <= 99:
        parser.error(f"--priority {args.priority} must be in 0..99 (0 = normal scheduling)")
    if args.quick:
        args.runs, args.iterations = 1, 2
    cases = CASES if args.case == "both" else (args.case,)
    print_sections(run(args.runs, args.iterations, cases, hosts_argument(args.host),
                       args.priority, not args.no_hog))
    return 0


if __name__ == "__main__":
    sys.exit(main())
