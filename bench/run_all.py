#!/usr/bin/env python3
r"""Every benchmark, one run, into ``docs/performance.md``.

    scripts/rosns .venv/bin/python bench/run_all.py --out docs/performance.md \
        [--before DIR]           # a tree of the code before the optimisation, side by side
        [--profile]              # add the profiles (cProfile offline; py-spy per node)
        [--quick]                # a smoke run: tiny configurations (tests use it)

``--before DIR`` is a checkout of an earlier commit (``git archive <commit> |
tar -x -C DIR``): the same bench scripts run against ``DIR/src`` in a child
process, so both columns of the before/after table come from this run, on
this machine, under the same load.  Run it on a quiet machine: the load
average is recorded with every table.  The page quotes the command portably
(:func:`portable_command`): paths relative to the checkout, ``DIR`` as
``<earlier checkout>``.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

import common
from common import ROOT, Section, load_average, machine_info, markdown_table

import lockstep
import offline
import pingpong
import realtime

#: How the page names the ``--before`` tree: a folder of one machine means nothing elsewhere.
EARLIER_CHECKOUT = "<earlier checkout>"

GOALS = {
    "lockstep": 3000.0,      # samples/s with recording
    "realtime_p99_us": 500.0,
    "offline_factor": 100.0,
    "sweep_s": 5.0,
}


def _sections_to_json(sections: list[Section]) -> list[dict]:
    return [{"title": s.title, "table": s.table, "notes": s.notes, "data": s.data}
            for s in sections]


def _sections_from_json(items: list[dict]) -> list[Section]:
    return [Section(i["title"], i["table"], i["notes"], i["data"]) for i in items]


def measure(parts: list[str], quick: bool, log=sys.stderr) -> dict[str, list[Section]]:
    """Run the named benchmarks with this process's packages."""
    out: dict[str, list[Section]] = {}
    for part in parts:
        started = time.monotonic()
        print(f"[run_all] {part} (load {load_average()})", file=log, flush=True)
        if part == "offline":
            out[part] = (offline.run(2, 5, 1) if quick else offline.run(20, 100, 5))
        elif part == "pingpong":
            out[part] = pingpong.run(300 if quick else 5000,
                                     ("events",) if quick else ("events", "single"))
        elif part == "lockstep":
            out[part] = lockstep.run(3 if quick else 10,
                                     ("events",) if quick else ("events", "single"))
        elif part == "lockstep_events":
            out[part] = lockstep.run(3 if quick else 10, ("events",))
        elif part == "realtime":
            out[part] = realtime.run(3 if quick else 60,
                                     ("events",) if quick else ("events", "single"),
                                     (True,) if quick else (True, False), priority=10)
        elif part == "realtime_normal":
            out[part] = realtime.run(3 if quick else 60, ("events",), (True,), priority=0)
        elif part == "realtime_spin":  # the loop as it was: normal scheduling, 200 us spin
            out[part] = realtime.run(3 if quick else 60, ("events",), (True,), priority=0,
                                     spin_us=200.0)
        elif part == "sweep":
            out[part] = sweep_section(quick)
        else:
            raise ValueError(f"unknown part {part!r}")
        print(f"[run_all] {part} done in {time.monotonic() - started:.0f} s", file=log,
              flush=True)
    return out


def sweep_section(quick: bool, folder: Path | None = None) -> list[Section]:
    """Run the user's sweep command on a small k1 x k2 grid (its table and plot)."""
    from pm_description.scenario import load_scenario, paper_scenario_path
    from pm_ilc_tools import sweep_cli
    axes = [sweep_cli.parse_axis("k2=30:70:3" if quick else "k2=30:70:5"),
            sweep_cli.parse_axis("k1=6:10:2" if quick else "k1=6:10:3")]
    iterations = 2 if quick else 20
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    rows, wall = sweep_cli.run_sweep(scenario, axes, iterations, log=None)
    notes = [f"`pm_ilc_sweep --case paper_case1 --iterations {iterations} --grid "
             f"{axes[0].name}={axes[0].values[0]:g}:{axes[0].values[-1]:g}:{len(axes[0].values)} "
             f"--grid {axes[1].name}={axes[1].values[0]:g}:{axes[1].values[-1]:g}:"
             f"{len(axes[1].values)} --out <folder>`: {len(rows)} sets in {wall:.2f} s."]
    if folder is not None:
        png = sweep_cli.plot_sweep(rows, axes, folder / "performance_sweep.png",
                                   title=f"paper_case1: {iterations} iterations")
        notes.append(f"![sweep]({png.name})")
    return [Section(f"Sweep command: {len(rows)} gain sets x {iterations} iterations",
                    sweep_cli.format_sweep(rows, axes), notes, {"wall_s": wall})]


def offline_profile(top: int = 14) -> Section:
    """Profile one offline run (20 iterations) with cProfile: where the time per sample goes."""
    from pm_description.scenario import load_scenario, paper_scenario_path
    from pm_ilc_controller.simulation import simulate
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    profiler = cProfile.Profile()
    profiler.enable()
    simulate(scenario, 20)
    profiler.disable()
    stats = pstats.Stats(profiler)
    rows = []
    total = sum(v[2] for v in stats.stats.values())
    for (path, line, name), (cc, nc, tt, ct, _callers) in sorted(
            stats.stats.items(), key=lambda kv: -kv[1][2])[:top]:
        where = f"{Path(path).name}:{line}({name})" if line else name
        rows.append([where, nc, f"{tt:.3f}", f"{100 * tt / total:.0f}", f"{ct:.3f}"])
    return Section("Profile: one offline run, 20 iterations (cProfile, sorted by own time)",
                   markdown_table(["function", "calls", "own s", "own %", "cumulative s"], rows),
                   [f"cProfile inflates per-call costs; total own time {total:.2f} s."])


def ros_profile(iterations: int = 6) -> Section | None:
    """py-spy of every node during a lockstep trial (own time per function, top 6)."""
    spy = shutil.which("py-spy", path=str(Path(sys.executable).parent)) or shutil.which("py-spy")
    if spy is None:
        return None
    folder = Path(os.environ.get("TMPDIR", "/tmp")) / f"pm_bench_profile_{os.getpid()}"
    folder.mkdir(parents=True, exist_ok=True)
    try:
        common.run_ros_trial(iterations, "lockstep", True, "events", wrap=[
            spy, "record", "--nonblocking", "--rate", "250", "--format", "raw",
            "--output", str(folder / "%NODE%.txt"), "--"])
    except (RuntimeError, TimeoutError) as exc:
        print(f"[run_all] profile trial: {exc}", file=sys.stderr)
    rows = []
    for path in sorted(folder.glob("*.txt")):
        own: dict[str, int] = {}
        total = 0
        for line in path.read_text().splitlines():
            stack, _, count = line.rpartition(" ")
            if not count.isdigit():
                continue
            frames = stack.split(";")
            n = int(count)
            total += n
            # Start-up (imports) is not the loop: count the samples under a callback only.
            own[frames[-1]] = own.get(frames[-1], 0) + n
        for frame, n in sorted(own.items(), key=lambda kv: -kv[1])[:6]:
            rows.append([path.stem, frame[:90], f"{100 * n / max(total, 1):.0f}"])
    shutil.rmtree(folder, ignore_errors=True)
    return Section(f"Profile: the nodes during a lockstep trial with recording ({iterations} "
                   "iterations, py-spy, own time of the Python frame on top)",
                   markdown_table(["node", "frame (Python)", "% of samples"], rows),
                   ["py-spy sees Python frames only: a C call (rclpy publish, the executor's "
                    "wait and dispatch, the RMW) is charged to the Python line that made it.  "
                    "Start-up is included (imports), which is why module frames appear."])


def run_before(before: Path, parts: list[str], quick: bool) -> dict[str, list[Section]]:
    """Run the same parts in a child process importing the packages of ``before/src``."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        str(p.parent) for p in sorted((before / "src").glob("*/package.xml")))
    out_json = before / "bench_before.json"
    cmd = [sys.executable, str(Path(__file__)), "--emit-json", str(out_json),
           "--parts", ",".join(parts)] + (["--quick"] if quick else [])
    subprocess.run(cmd, env=env, check=True, timeout=3600)
    data = json.loads(out_json.read_text())
    return {k: _sections_from_json(v) for k, v in data.items()}


def _get(sections: dict[str, list[Section]], part: str, index: int, key: str,
         sub: str | None = None) -> float:
    try:
        value = sections[part][index].data[key]
        if sub is not None:
            value = value[sub]
        return float(value)
    except (KeyError, IndexError, TypeError, ValueError):
        return float("nan")


def headline(after: dict[str, list[Section]], before: dict[str, list[Section]]) -> Section:
    def fmt(v: float, spec: str) -> str:
        return "n/a" if v != v else format(v, spec)

    def met(v: float, goal: float, larger: bool) -> str:
        if v != v:
            return "n/a"
        return "yes" if (v >= goal if larger else v < goal) else "no"

    rows = []
    for label, part, idx, key, sub, goal, larger, spec, unit in (
            ("offline 20-iteration run, real-time factor (median)", "offline", 0,
             "paper_case1", "realtime_factor", GOALS["offline_factor"], True, ".0f", "x"),
            ("sweep 100 gain sets x 20 iterations, wall", "offline", 1, "wall_s", None,
             GOALS["sweep_s"], False, ".2f", "s"),
            ("lockstep with recording (events executor)", "lockstep", 0, "events_rec", None,
             GOALS["lockstep"], True, ",.0f", "samples/s"),
            ("lockstep without recording (events executor)", "lockstep", 0, "events_norec",
             None, float("nan"), True, ",.0f", "samples/s")):
        b = _get(before, part, idx, key, sub) if part in before else float("nan")
        if part == "lockstep" and part not in before:
            b = _get(before, "lockstep_events", idx, key, sub)
        a = _get(after, part, idx, key, sub)
        goal_text = "-" if goal != goal else (f">= {goal:,.0f}" if larger else f"< {goal:g}")
        rows.append([label, goal_text + f" {unit}", fmt(b, spec), fmt(a, spec),
                     "-" if goal != goal else met(a, goal, larger)])

    def rt(sections: dict[str, list[Section]], part: str, key: str) -> float:
        try:
            return float(sections[part][0].data["events_rec"][key])
        except (KeyError, IndexError, TypeError, ValueError):
            return float("nan")
    for label, key, goal in (("realtime p99 state-to-command (events, recording)",
                              "latency_p99_us", GOALS["realtime_p99_us"]),
                             ("realtime late commands in 60 s (events, recording)",
                              "late_commands_in_window", 1.0)):
        b = rt(after, "realtime_spin", key)
        n = rt(after, "realtime_normal", key)
        a = rt(after, "realtime", key)
        unit = "us" if "p99" in key else ""
        rows.append([label, f"< {goal:g} {unit}".strip() if "p99" in key else "0",
                     f"{fmt(b, '.0f')} (200 us spin)",
                     f"{fmt(n, '.0f')} (sleep) / {fmt(a, '.0f')} (sleep + SCHED_FIFO)",
                     met(a, goal, False)])
    return Section("Headline: the goals, before and after",
                   markdown_table(["goal", "target", "before", "after", "met"], rows),
                   ["Offline and lockstep \"before\": the tree given to `--before` (its commit "
                    "is in the machine table), measured in this run by the same scripts.  "
                    "Realtime \"before\": this tree with the simulator's old tick wait "
                    "(`realtime.spin_window:=200` us, normal scheduling), since the old "
                    "simulator measured no latency; \"after\": sleeping to each tick, then "
                    "also the loop's nodes under SCHED_FIFO (`PM_ILC_RT_PRIORITY=10`)."])


def _portable_path(arg: str) -> str:
    """Return *arg* relative to the checkout if it is an absolute path inside it."""
    path = Path(arg)
    if not path.is_absolute():
        return arg
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return arg


def before_commit(before: Path) -> str:
    """Return the commit of the ``--before`` tree: its COMMIT file, its git HEAD, or "unknown"."""
    if (before / "COMMIT").is_file():
        return (before / "COMMIT").read_text().strip()
    head = subprocess.run(["git", "-C", str(before), "rev-parse", "--short", "HEAD"],
                          capture_output=True, text=True)
    return head.stdout.strip() if head.returncode == 0 else "unknown"


def portable_command(argv: Sequence[str]) -> str:
    """Return the command line that made the page, as it runs from any checkout's root.

    Absolute paths inside the checkout become relative ones, the ``--before`` tree
    becomes :data:`EARLIER_CHECKOUT`, and a ``--save-json`` file is left out.
    """
    words: list[str] = []
    args = iter(argv)
    for arg in args:
        if arg.startswith("--save-json") or arg.endswith(".json"):
            continue
        if arg == "--before":
            next(args, None)
            words += ["--before", EARLIER_CHECKOUT]
        elif arg.startswith("--before="):
            words += ["--before", EARLIER_CHECKOUT]
        else:
            words.append(_portable_path(arg))
    return "scripts/rosns .venv/bin/python bench/run_all.py " + " ".join(
        w if " " not in w or w == EARLIER_CHECKOUT else repr(w) for w in words)


def write_markdown(path: Path, info: list[tuple[str, str]], head: Section,
                   after: dict[str, list[Section]], before: dict[str, list[Section]],
                   profiles: list[Section], command: str, notes_text: str) -> None:
    parts = ["# Performance", "",
             "Generated by one command (do not edit by hand; the text around the tables is "
             "in `bench/performance_notes.md`):", "", f"    {command}", "",
             "## Machine", "", markdown_table(["", ""], info), "", head.markdown()]
    if notes_text:
        parts += [notes_text.rstrip(), ""]
    parts += ["## After (this tree)", ""]
    for key in ("offline", "sweep", "pingpong", "lockstep", "realtime", "realtime_normal",
                "realtime_spin"):
        for section in after.get(key, []):
            parts.append(section.markdown())
    if before:
        parts += ["## Before (the `--before` tree, same run)", ""]
        for sections in before.values():
            for section in sections:
                parts.append(section.markdown())
    if profiles:
        parts += ["## Profiles", ""]
        parts += [p.markdown() for p in profiles]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(parts))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "performance.md")
    parser.add_argument("--before", type=Path, default=None,
                        help="a tree of an earlier commit to measure side by side")
    parser.add_argument("--profile", action="store_true", help="add the profiles")
    parser.add_argument("--quick", action="store_true", help="tiny configurations (a smoke run)")
    parser.add_argument("--skip-ros", action="store_true", help="offline parts only")
    parser.add_argument("--save-json", type=Path, default=None,
                        help="also save every measured table to this JSON file")
    parser.add_argument("--render-json", type=Path, default=None,
                        help="write --out from a --save-json file (no measuring; for an "
                             "edited bench/performance_notes.md)")
    parser.add_argument("--parts", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--emit-json", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.emit_json is not None:  # the child of --before
        results = measure(args.parts.split(","), args.quick)
        args.emit_json.write_text(json.dumps({k: _sections_to_json(v)
                                              for k, v in results.items()}))
        return 0
    notes_file = Path(__file__).with_name("performance_notes.md")
    if args.render_json is not None:
        saved = json.loads(args.render_json.read_text())
        after = {k: _sections_from_json(v) for k, v in saved["after"].items()}
        before = {k: _sections_from_json(v) for k, v in saved["before"].items()}
        profiles = _sections_from_json(saved["profiles"])
        head = headline(after, before)
        write_markdown(args.out, [tuple(r) for r in saved["info"]], head, after, before,
                       profiles, saved["command"],
                       notes_file.read_text() if notes_file.is_file() else "")
        print(head.markdown())
        return 0
    command = portable_command(argv if argv is not None else sys.argv[1:])
    info = machine_info()
    started = time.monotonic()
    steal_start = common.cpu_times()
    ros = [] if args.skip_ros else ["pingpong", "lockstep", "realtime", "realtime_normal",
                                    "realtime_spin"]
    after = measure(["offline"] + ros, args.quick)
    after["sweep"] = sweep_section(args.quick, args.out.parent)
    before: dict[str, list[Section]] = {}
    if args.before is not None:
        commit = before_commit(args.before)
        info.append(("before tree", f"{EARLIER_CHECKOUT} (commit {commit})"))
        before_parts = ["offline"] + ([] if args.skip_ros else ["lockstep_events"])
        before = run_before(args.before, before_parts, args.quick)
    profiles: list[Section] = []
    if args.profile:
        profiles.append(offline_profile())
        if not args.skip_ros:
            section = ros_profile(3 if args.quick else 6)
            if section is not None:
                profiles.append(section)
    info.append(("load average (1/5/15 min) at end", load_average()))
    steal_end = common.cpu_times()
    if steal_end[1] > steal_start[1]:
        steal = 100 * (steal_end[0] - steal_start[0]) / (steal_end[1] - steal_start[1])
        info.append(("CPU steal over the run (hypervisor's share, /proc/stat)", f"{steal:.1f} %"))
    info.append(("bench wall time", f"{time.monotonic() - started:.0f} s"))
    notes_text = notes_file.read_text() if notes_file.is_file() else ""
    head = headline(after, before)
    if args.save_json is not None:
        args.save_json.write_text(json.dumps({
            "after": {k: _sections_to_json(v) for k, v in after.items()},
            "before": {k: _sections_to_json(v) for k, v in before.items()},
            "profiles": _sections_to_json(profiles), "info": info, "command": command}))
    write_markdown(args.out, info, head, after, before, profiles, command, notes_text)
    print(head.markdown())
    print(f"[run_all] wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
