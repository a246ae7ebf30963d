#!/usr/bin/env python3
r"""Every benchmark, one run, into ``docs/performance.md``.

    scripts/rosns .venv/bin/python bench/run_all.py --out docs/performance.md \
        [--before DIR]           # a tree of the code before the optimisation, side by side
        [--profile]              # add the profiles (cProfile offline; py-spy per node)
        [--quick]                # a smoke run: tiny configurations (tests use it)

The parts, in this order (:data:`PARTS`): offline (one 20-iteration run), the
Dask study (10,000 sets x 20 iterations, 2 workers), the sweep command, the
bag writer (pm_bag's against rosbags', and the recorder by thread), the bare
rclpy ping-pong, lockstep (both hosts, with and without recording), the
machine's floor (the bare 1 kHz loop, normal and SCHED_FIFO 10), realtime
(both hosts, 30 s, recording; SCHED_FIFO 10, normal, and the old 200 us spin),
the floor again, the table of realtime against the floor of this run, and the
robustness runs (the docs' realtime command beside a CPU hog, 5 runs per paper
case and host).  The headline table holds issue 14's targets (:data:`GOALS`):
target, measured, met.

``--before DIR`` is a checkout of an earlier commit (``git archive <commit> |
tar -x -C DIR``): the same bench scripts run against ``DIR/src`` in a child
process (:data:`BEFORE_PARTS`, separate host only), so both columns of the
headline come from this run, on this machine, under the same load.  Run it on a
quiet machine: the load average is recorded with every table.  The page quotes
the command portably (:func:`portable_command`): paths relative to the
checkout, ``DIR`` as ``<earlier checkout>``.  ``--quick`` sizes are for smoke
runs only: the headline then judges no target ("met" is n/a).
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
import traceback
from pathlib import Path
from typing import Any, Sequence

import common
from common import HOSTS, ROOT, Section, load_average, machine_info, markdown_table

import bag_writer
import floor
import lockstep
import offline
import pingpong
import realtime
import robustness
import study

#: How the page names the ``--before`` tree: a folder of one machine means nothing elsewhere.
EARLIER_CHECKOUT = "<earlier checkout>"

#: Issue 14's targets (this 2-core VM)
GOALS = {
    "realtime_late_over_floor": realtime.LATE_OVER_FLOOR_TARGET,   # x the floor's late ticks
    "realtime_p99_us": realtime.P99_TARGET_US,
    "robustness_runs": 5,                 # of 5, beside one CPU hog, both paper cases
    "lockstep_composed": 5000.0,          # samples/s with recording
    "lockstep_separate": 3000.0,
    "offline_factor": 100.0,              # x real time, one 20-iteration run
    "study_s": 60.0,                      # 10,000 sets x 20 iterations, 2 workers
}

#: every part, in the order of a run (the floor around the realtime trials)
PARTS = ("offline", "study", "sweep", "bag_writer", "pingpong", "lockstep", "floor_before",
         "realtime", "realtime_normal", "realtime_spin", "floor_after", "robustness")
ROS_PARTS = ("bag_writer_profile", "pingpong", "lockstep", "floor_before", "realtime",
             "realtime_normal", "realtime_spin", "floor_after", "robustness")
#: what the ``--before`` tree runs (separate processes: it may have no composed host)
BEFORE_PARTS = ("offline", "study", "lockstep", "floor_before", "realtime", "floor_after",
                "robustness")
#: the ROS scheduling of the trials the issue's realtime targets are about
TARGET_PRIORITY = 10


def _sections_to_json(sections: list[Section]) -> list[dict]:
    return [{"title": s.title, "table": s.table, "notes": s.notes, "data": s.data}
            for s in sections]


def _sections_from_json(items: list[dict]) -> list[Section]:
    return [Section(i["title"], i["table"], i["notes"], i["data"]) for i in items]


def _failed(part: str, exc: BaseException) -> list[Section]:
    """Return the section of a part that could not run (the other parts still run)."""
    text = "".join(traceback.format_exception_only(type(exc), exc)).strip()
    return [Section(f"{part}: not measured", markdown_table(["part", "error"],
                                                            [[part, text[:300]]]),
                    [f"Load average: {load_average()}."], {"error": text})]


def measure(parts: Sequence[str], quick: bool, hosts: tuple[str, ...] = HOSTS,
            log: Any = sys.stderr, folder: Path | None = None) -> dict[str, list[Section]]:
    """Run the named benchmarks with this process's packages (a failed part is reported)."""
    out: dict[str, list[Section]] = {}
    for part in parts:
        started = time.monotonic()
        print(f"[run_all] {part} (load {load_average()})", file=log, flush=True)
        try:
            out[part] = _measure_part(part, quick, hosts, folder)
        except Exception as exc:  # noqa: BLE001 - one broken part must not lose the run
            print(f"[run_all] {part} failed: {exc!r}", file=log, flush=True)
            out[part] = _failed(part, exc)
        print(f"[run_all] {part} done in {time.monotonic() - started:.0f} s", file=log,
              flush=True)
    if "realtime" in out and "floor_before" in out and "floor_after" in out:
        trials = [s for key in ("realtime", "realtime_normal") for s in out.get(key, [])
                  if "error" not in s.data]
        out["realtime_floor"] = [realtime.against_floor(trials, out["floor_before"],
                                                        out["floor_after"])]
    return out


def _measure_part(part: str, quick: bool, hosts: tuple[str, ...], folder: Path | None
                  ) -> list[Section]:
    seconds = 3 if quick else 30
    if part == "offline":
        return offline.run(2, 5, 1) if quick else offline.run(20, 100, 5)
    if part == "study":
        return ([study.study(2, 3, 2, 20, serial=False)] if quick
                else [study.study(20, 10, 2, 1000, serial=False)])
    if part == "sweep":
        return sweep_section(quick, folder)
    if part in ("bag_writer", "bag_writer_profile"):
        sections = bag_writer.run(2_000, 1) if quick else bag_writer.run(20_000, 3)
        if part == "bag_writer_profile":
            recorder_us = next(v["cpu_us_per_message"] for k, v in sections[0].data.items()
                               if k.startswith("pm_recorder callback"))
            sections.append(bag_writer.profile(recorder_us, 3 if quick else 20))
        return sections
    if part == "pingpong":
        return pingpong.run(300 if quick else 5000,
                            ("events",) if quick else ("events", "single"))
    if part == "lockstep":
        return lockstep.run(3 if quick else 20, ("events",), hosts,
                            (True,) if quick else (True, False))
    if part in ("floor_before", "floor_after"):
        return floor.run(2.0 if quick else 30.0, (0, TARGET_PRIORITY),
                         part.split("_")[1])
    if part == "realtime":
        return realtime.run(seconds, ("events",), (True,), priority=TARGET_PRIORITY,
                            hosts=hosts)
    if part == "realtime_normal":
        return realtime.run(seconds, ("events",), (True,), priority=0, hosts=hosts)
    if part == "realtime_spin":  # the loop as it was: normal scheduling, 200 us spin
        return realtime.run(seconds, ("events",), (True,), priority=0, spin_us=200.0,
                            hosts=("separate",))
    if part == "robustness":
        return (robustness.run(1, 2, robustness.CASES, hosts) if quick
                else robustness.run(5, 20, robustness.CASES, hosts))
    raise ValueError(f"unknown part {part!r}; the parts are {', '.join(PARTS)}")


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
             f"{len(axes[1].values)} --out <folder>`: {len(rows)} sets in {wall:.2f} s.  "
             f"Load average after: {load_average()}."]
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
                   ["`scripts/rosns .venv/bin/python bench/run_all.py --profile` (this part: "
                    "`cProfile` around `simulate(load_scenario(paper_scenario_path("
                    "'paper_case1')), 20)`).  cProfile inflates per-call costs; total own time "
                    f"{total:.2f} s.  Load average after: {load_average()}."])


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
                   ["`scripts/rosns .venv/bin/python bench/run_all.py --profile` (this part: "
                    "`py-spy record --format raw` around every node of a lockstep trial, "
                    f"separate processes).  Load average after: {load_average()}.  "
                    "py-spy sees Python frames only: a C call (rclpy publish, the executor's "
                    "wait and dispatch, the RMW) is charged to the Python line that made it.  "
                    "Start-up is included (imports), which is why module frames appear."])


def run_before(before: Path, parts: Sequence[str], quick: bool) -> dict[str, list[Section]]:
    """Run the same parts in a child process importing the packages of ``before/src``."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        str(p.parent) for p in sorted((before / "src").glob("*/package.xml")))
    out_json = before / "bench_before.json"
    cmd = [sys.executable, str(Path(__file__)), "--emit-json", str(out_json),
           "--parts", ",".join(parts), "--hosts", "separate"] + (["--quick"] if quick else [])
    subprocess.run(cmd, env=env, check=True, timeout=7200)
    data = json.loads(out_json.read_text())
    return {k: _sections_from_json(v) for k, v in data.items()}


def _data(sections: dict[str, list[Section]], part: str, index: int = 0) -> dict[str, Any]:
    try:
        return sections[part][index].data
    except (KeyError, IndexError):
        return {}


def _number(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("nan")


def _fmt(value: float, spec: str, unit: str = "") -> str:
    return "n/a" if value != value else format(value, spec) + unit


#: (measured text, measured value, '>=' or '<=': how it compares with its goal)
Measured = tuple[str, float, str]


def target_rows(sections: dict[str, list[Section]]) -> dict[str, Measured]:
    """Return headline label -> what one run measured for that target."""
    nan = float("nan")
    rows: dict[str, Measured] = {}
    floor_data = _data(sections, "realtime_floor")
    label = floor.scheduling_label(TARGET_PRIORITY)
    for host in HOSTS:
        late_label = f"realtime late / floor ({host}, {label}, recording)"
        p99_label = f"realtime p99 state-to-command ({host}, {label})"
        r = floor_data.get(f"{host}_events_rec_{label.replace(' ', '')}")
        if r is None:
            rows[late_label] = rows[p99_label] = ("n/a", nan, "<=")
            continue
        mean = (r["floor_before"] + r["floor_after"]) / 2.0
        rows[late_label] = (f"{_fmt(r['late'], '.0f')} late / {_fmt(mean, '.0f')} floor = "
                            f"{_fmt(r['ratio'], '.2f')} x", r["ratio"], "<=")
        rows[p99_label] = (_fmt(r["p99_us"], ".0f", " us"), r["p99_us"], "<=")
    robust = _data(sections, "robustness")
    for case in robustness.CASES:
        for host in HOSTS:
            r = robust.get(f"{case}_{host}")
            robust_label = f"robustness: {case} beside a CPU hog ({host})"
            if r is None:
                rows[robust_label] = ("n/a", nan, ">=")
            else:
                # Fewer runs than the target's cannot meet it: no value to judge.
                value = (float(r["completed"]) if r["runs"] >= GOALS["robustness_runs"]
                         else nan)
                rows[robust_label] = (f"{r['completed']} of {r['runs']} runs", value, ">=")
    lock = _data(sections, "lockstep")
    for host in HOSTS:
        v = _number(lock.get(f"{host}_events_rec"))
        rows[f"lockstep with recording ({host})"] = (_fmt(v, ",.0f", " samples/s"), v, ">=")
    v = _number(_data(sections, "offline").get("paper_case1", {}).get("realtime_factor"))
    rows["offline: one run of paper_case1, real-time factor (median)"] = (
        _fmt(v, ".0f", " x"), v, ">=")
    st = _data(sections, "study")
    v = _number(st.get("local", {}).get("wall_s"))
    if _number(st.get("sets")) < 10_000 or _number(st.get("iterations")) < 20:
        v_judged = float("nan")    # a smaller study cannot meet the target's size
    else:
        v_judged = v
    rows["study: parameter sets x iterations on 2 workers, wall"] = (
        _fmt(v, ".1f", f" s ({st.get('sets', '?')} sets x {st.get('iterations', '?')} "
                       "iterations)"), v_judged, "<=")
    return rows


def _goal(label: str) -> tuple[float, str]:
    """Return the goal of a headline row and its text."""
    if label.startswith("realtime late"):
        g = GOALS["realtime_late_over_floor"]
        return g, f"<= {g:g} x the floor's late ticks (same run, same scheduling)"
    if label.startswith("realtime p99"):
        return GOALS["realtime_p99_us"], f"<= {GOALS['realtime_p99_us']:g} us"
    if label.startswith("robustness"):
        g = GOALS["robustness_runs"]
        return g, f"{g:g} of {g:g} runs of 20 iterations without a fault"
    if label.startswith("lockstep"):
        g = GOALS["lockstep_composed" if "composed" in label else "lockstep_separate"]
        return g, f">= {g:,.0f} samples/s"
    if label.startswith("offline"):
        return GOALS["offline_factor"], f">= {GOALS['offline_factor']:g} x (20 iterations)"
    return GOALS["study_s"], f"<= {GOALS['study_s']:g} s (10,000 sets x 20 iterations)"


def headline(after: dict[str, list[Section]], before: dict[str, list[Section]],
             quick: bool = False) -> Section:
    """Return issue 14's targets: goal, measured (and before), met."""
    now = target_rows(after)
    then = target_rows(before) if before else {}
    rows = []
    for label, (text, value, how) in now.items():
        goal, goal_text = _goal(label)
        if quick or value != value:
            met = "n/a"
        else:
            met = "yes" if (value >= goal if how == ">=" else value <= goal) else "no"
        row = [label, goal_text]
        if before:
            row.append(then.get(label, ("n/a",))[0])
        rows.append(row + [text, met])
    headers = ["target", "goal"] + (["before"] if before else []) + ["measured", "met"]
    notes = ["Issue 14's targets on this 2-core VM, every figure from this run (the tables "
             "below).  Realtime: the 30 s trials with recording (faults off so that each runs "
             "its whole window) against the bare 1 kHz loop measured before and after them at "
             "the same scheduling (\"Realtime against the floor\"); robustness: the docs' "
             "realtime command with every default, beside one CPU hog (\"Robustness\")."]
    if before:
        notes.append("\"before\": the tree given to `--before` (its commit is in the machine "
                     "table), measured in this run by the same scripts, separate processes "
                     "only (an earlier tree may have no composed host).")
    if quick:
        notes.append("`--quick`: tiny sizes (3 s realtime trials, 1 robustness run of 2 "
                     "iterations, an 81-set study): no target is judged (\"met\" is n/a).")
    return Section("Headline: issue 14's targets", markdown_table(headers, rows), notes)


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


#: the page's groups of parts, in order (a part's sections keep their own order)
GROUPS = (("Offline: the law, the study, the sweep", ("offline", "study", "sweep")),
          ("The bag writer", ("bag_writer", "bag_writer_profile")),
          ("Through ROS: the bare round trip and lockstep", ("pingpong", "lockstep")),
          ("Realtime at 1 kHz and the machine's floor",
           ("floor_before", "realtime", "realtime_normal", "realtime_spin", "floor_after",
            "realtime_floor")),
          ("Robustness: beside a CPU hog", ("robustness",)))


def write_markdown(path: Path, info: list[tuple[str, str]], head: Section,
                   after: dict[str, list[Section]], before: dict[str, list[Section]],
                   profiles: list[Section], command: str, notes_text: str) -> None:
    """Write the page: machine, headline, notes, then every part's tables by group."""
    parts = ["# Performance", "",
             "Generated by one command (do not edit by hand; the text around the tables is "
             "in `bench/performance_notes.md`):", "", f"    {command}", "",
             "## Machine", "", markdown_table(["", ""], info), "", head.markdown()]
    if notes_text:
        parts += [notes_text.rstrip(), ""]
    for title, keys in GROUPS:
        sections = [section for key in keys for section in after.get(key, [])]
        if sections:
            parts += [f"## {title}", ""] + [section.markdown() for section in sections]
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


def run_parts(skip_ros: bool) -> list[str]:
    """Return the parts of a run, in order (:data:`PARTS`; without ROS: the offline ones)."""
    parts = []
    for part in PARTS:
        if part == "bag_writer" and not skip_ros:
            part = "bag_writer_profile"   # the writer alone, then the recorder in a trial
        if skip_ros and part in ROS_PARTS:
            continue
        parts.append(part)
    return parts


def main(argv: list[str] | None = None) -> int:
    """Run every part (or render a saved run) and write the page."""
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
    parser.add_argument("--hosts", default="both", help=argparse.SUPPRESS)
    parser.add_argument("--emit-json", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    hosts = common.hosts_argument(args.hosts)
    if args.emit_json is not None:  # the child of --before
        results = measure(args.parts.split(","), args.quick, hosts)
        args.emit_json.write_text(json.dumps({k: _sections_to_json(v)
                                              for k, v in results.items()}))
        return 0
    notes_file = Path(__file__).with_name("performance_notes.md")
    if args.render_json is not None:
        saved = json.loads(args.render_json.read_text())
        after = {k: _sections_from_json(v) for k, v in saved["after"].items()}
        before = {k: _sections_from_json(v) for k, v in saved["before"].items()}
        profiles = _sections_from_json(saved["profiles"])
        head = headline(after, before, saved.get("quick", False))
        write_markdown(args.out, [tuple(r) for r in saved["info"]], head, after, before,
                       profiles, saved["command"],
                       notes_file.read_text() if notes_file.is_file() else "")
        print(head.markdown())
        return 0
    command = portable_command(argv if argv is not None else sys.argv[1:])
    info = machine_info()
    started = time.monotonic()
    steal_start = common.cpu_times()
    after = measure(run_parts(args.skip_ros), args.quick, hosts, folder=args.out.parent)
    before: dict[str, list[Section]] = {}
    if args.before is not None:
        commit = before_commit(args.before)
        info.append(("before tree", f"{EARLIER_CHECKOUT} (commit {commit})"))
        before_parts = [p for p in BEFORE_PARTS if not (args.skip_ros and p in ROS_PARTS)]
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
    head = headline(after, before, args.quick)
    if args.save_json is not None:
        args.save_json.write_text(json.dumps({
            "after": {k: _sections_to_json(v) for k, v in after.items()},
            "before": {k: _sections_to_json(v) for k, v in before.items()},
            "profiles": _sections_to_json(profiles), "info": info, "command": command,
            "quick": args.quick}))
    write_markdown(args.out, info, head, after, before, profiles, command, notes_text)
    print(head.markdown())
    print(f"[run_all] wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
