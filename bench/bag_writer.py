#!/usr/bin/env python3
"""The bag writer alone: messages/s and CPU us per message, pm_bag's and rosbags' writers.

    .venv/bin/python bench/bag_writer.py [--samples 20000] [--repeat 3] [--quick]
    scripts/rosns .venv/bin/python bench/bag_writer.py --profile

No ROS graph: the messages are the trial's per-sample mix as the nodes publish
it -- ``joint_states`` and ``pressure`` (the plant), ``pressure_command`` and
``controller_state`` (the controller), ``reference`` (pm_reference) -- serialised
by rclpy from the contract's types in the layouts the nodes' CDR templates patch
(pm_sim_node.plant_side, pm_ilc_controller.controller_node, pm_reference), one
set per sample with that sample's stamp and values, all built before the clock
starts.  Each writer gets the contract's topics and QoS and writes the
messages in sample order, log_time = the sample time, as pm_recorder does:

* ``pm_bag.Rosbag2Writer.write_channel`` with the recorder's chunk size
  (``bag.chunk_size``, 256 KiB by default), no compression;
* ``rosbags.rosbag2.Writer`` (version 9, ``StoragePlugin.MCAP``: its chunk size
  is fixed at 1 MiB, no compression);
* the recorder's own per-message callback (:class:`pm_bag.recording.Recording`, as
  pm_recorder builds it: trial clock, stamp read, write) on pm_bag's writer, without
  rclpy's take -- what the node adds to the writer.

CPU is ``time.process_time`` over the writes (close, which writes the summary
and metadata.yaml, timed apart); the best of ``--repeat`` runs is shown.  Each
bag is checked against the bag contract (:func:`contract_gaps`).

``--profile`` adds a lockstep trial (every node its own process) and splits the
recorder's CPU by thread from ``/proc/<pid>/task``: Fast DDS's receive threads,
and the executor's thread, of which the callback and writer are the message rate
times their cost measured alone (the rest is rclpy's take and dispatch).
"""

from __future__ import annotations

import argparse
import array
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import common  # noqa: F401 - sets up the import path
from common import Section, load_average, markdown_table, print_sections

#: the per-sample topics, in the order a sample's messages reach the recorder
SAMPLE_TOPICS = ("joint_states", "pressure", "reference", "pressure_command",
                 "controller_state")


def sample_messages(samples: int, rate_hz: float = 1000.0) -> list[tuple[str, bytes, int]]:
    """Return (topic, CDR bytes, sample time ns) of ``samples`` samples of the trial's mix."""
    from builtin_interfaces.msg import Duration
    from rclpy.serialization import serialize_message
    from trajectory_msgs.msg import JointTrajectoryPoint

    from pm_description import interface as api
    from pm_ros_common.qos import msg_type

    dt_ns = int(round(1e9 / rate_hz))
    labels = [field[0] for field in api.CONTROLLER_STATE_FIELDS]
    out: list[tuple[str, bytes, int]] = []
    for k in range(samples):
        t_ns = k * dt_ns
        sec, nanosec = divmod(t_ns, 1_000_000_000)
        x1, x2, pa = 1e-3 * (k % 997), 1e-2 * (k % 113), 2.0e5 + k % 5003
        state = msg_type(api.STATE)(name=[api.JOINT_NAME], position=array.array("d", [x1]),
                                    velocity=array.array("d", [x2]))
        pressure = msg_type(api.PRESSURE)(fluid_pressure=pa, variance=0.0)
        pressure.header.frame_id = api.PRESSURE_FRAME
        reference = msg_type(api.REFERENCE)(joint_names=[api.JOINT_NAME], points=[
            JointTrajectoryPoint(positions=[x1], velocities=[x2], accelerations=[-x1],
                                 time_from_start=Duration(sec=sec, nanosec=nanosec))])
        command = msg_type(api.PRESSURE_COMMAND)(fluid_pressure=pa + 1.0)
        command.header.frame_id = api.PRESSURE_FRAME
        law = msg_type(api.CONTROLLER_STATE)(name=labels, position=array.array(
            "d", [x1 + i for i in range(len(labels))]))
        by_topic = {"joint_states": state, "pressure": pressure, "reference": reference,
                    "pressure_command": command, "controller_state": law}
        for topic in SAMPLE_TOPICS:
            msg = by_topic[topic]
            msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
            out.append((topic, bytes(serialize_message(msg)), t_ns))
    return out


def _specs() -> dict[str, Any]:
    from pm_description import interface as api
    return {spec.name: spec for spec in api.TOPICS if spec.name in SAMPLE_TOPICS}


def _trial_records(writer: Any) -> None:
    """Write the MCAP metadata records pm_recorder writes (the analysis reads them)."""
    from pm_bag.recorder_node import SCENARIO_METADATA, TRIAL_METADATA
    from pm_description.scenario import paper_scenario_path

    path = paper_scenario_path("paper_case1")
    writer.add_metadata(SCENARIO_METADATA, {"path": str(path), "yaml": path.read_text()})
    writer.add_metadata(TRIAL_METADATA, {"trial": "bench", "plant": "sim",
                                         "started_unix_ns": "0", "use_sim_time": "false"})


def _timed(write_all: Callable[[], None], close: Callable[[], None]
           ) -> tuple[float, float, float]:
    """Return (wall s, CPU s) of write_all() and the wall s of close()."""
    wall, cpu = time.perf_counter(), time.process_time()
    write_all()
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    closing = time.perf_counter()
    close()
    return wall, cpu, time.perf_counter() - closing


def run_pm_bag(folder: Path, messages: list[tuple[str, bytes, int]],
               chunk_size: int, compression: str = "none") -> tuple[float, float, float]:
    """Write ``messages`` with pm_bag's writer, as pm_recorder calls it (write_channel)."""
    from pm_bag import Rosbag2Writer
    from pm_ros_common.qos import qos_profile

    writer = Rosbag2Writer(folder, chunk_size=chunk_size, compression=compression,
                           close_at_exit=False)
    _trial_records(writer)
    channels = {name: writer.add_topic(f"/{name}", spec.type_name, qos_profile(spec))
                for name, spec in _specs().items()}
    items = [(channels[topic], data, t_ns) for topic, data, t_ns in messages]
    write, now = writer.write_channel, time.time_ns

    def write_all() -> None:
        for channel, data, t_ns in items:
            write(channel, data, t_ns, now())
    return _timed(write_all, writer.close)


def run_recorder_callbacks(folder: Path, messages: list[tuple[str, bytes, int]],
                           chunk_size: int) -> tuple[float, float, float]:
    """Write ``messages`` through pm_recorder's own callbacks (pm_bag.recording; no rclpy take)."""
    from pm_bag import Rosbag2Writer
    from pm_bag.recording import Recording
    from pm_bag.trial_clock import TrialClock
    from pm_ros_common.qos import qos_profile

    writer = Rosbag2Writer(folder, chunk_size=chunk_size, close_at_exit=False)
    _trial_records(writer)
    recording = Recording(writer, TrialClock("lockstep"))
    callbacks = {name: recording.callback(writer.add_topic(f"/{name}", spec.type_name,
                                                           qos_profile(spec)),
                                          name == "joint_states")
                 for name, spec in _specs().items()}
    items = [(callbacks[topic], data) for topic, data, _ in messages]

    def write_all() -> None:
        for callback, data in items:
            callback(data)
    return _timed(write_all, writer.close)


def run_rosbags(folder: Path, messages: list[tuple[str, bytes, int]]
                ) -> tuple[float, float, float]:
    """Write ``messages`` with rosbags' rosbag2 Writer (version 9, MCAP storage)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness
    from rosbags.interfaces import QosReliability, QosTime
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from pm_bag import QosProfile
    from pm_ros_common.qos import qos_profile

    store = get_typestore(Stores.ROS2_JAZZY)

    def rosbags_qos(spec: Any) -> Qos:
        d = QosProfile.from_any(qos_profile(spec)).to_rosbag2_dict()

        def t(key: str) -> QosTime:
            return QosTime(d[key]["sec"], d[key]["nsec"])
        return Qos(QosHistory[d["history"].upper()], d["depth"],
                   QosReliability[d["reliability"].upper()],
                   QosDurability[d["durability"].upper()], t("deadline"), t("lifespan"),
                   QosLiveliness[d["liveliness"].upper()], t("liveliness_lease_duration"),
                   d["avoid_ros_namespace_conventions"])

    writer = Writer(folder, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    connections = {name: writer.add_connection(f"/{name}", spec.type_name, typestore=store,
                                               offered_qos_profiles=[rosbags_qos(spec)])
                   for name, spec in _specs().items()}
    items = [(connections[topic], data, t_ns) for topic, data, t_ns in messages]
    write = writer.write

    def write_all() -> None:
        for connection, data, t_ns in items:
            write(connection, t_ns, data)
    return _timed(write_all, writer.close)


def contract_gaps(folder: Path) -> list[str]:
    """Return what a bag folder lacks of the contract pm_recorder's bags meet ([] = none).

    The same checks for every writer, on what it wrote: the Jazzy layout
    (``<folder>_0.mcap``, ``ros_distro: jazzy``), each channel's
    ``offered_qos_profiles`` as the contract's and ``topic_type_hash``, the
    ``rosbag2`` metadata record written at open (so a file cut before its summary
    still names its bag), chunks no larger than the recorder's ``bag.chunk_size``
    (what SIGKILL can lose) with CRCs, the trial's MCAP metadata records (the
    analysis reads the scenario from them: a writer without them cannot be asked
    to), and recover of the file cut at 60 % read back by pm_bag's and rosbags' readers.
    """
    import shutil

    import yaml
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader

    from pm_bag import read_bag, recover
    from pm_bag.metadata import read_metadata_yaml
    from pm_bag.qos import QosProfile
    from pm_bag.writer import DEFAULT_CHUNK_SIZE
    from pm_ros_common.qos import qos_profile

    gaps = []
    expected_file = f"{folder.name}_0.mcap"
    meta = read_metadata_yaml(folder)
    if meta.get("relative_file_paths") != [expected_file]:
        gaps.append(f"file {(meta.get('relative_file_paths') or ['?'])[0]}")
    if meta.get("ros_distro") != "jazzy":
        gaps.append(f"ros_distro {meta.get('ros_distro')}")
    mcap_path = folder / str((meta.get("relative_file_paths") or [expected_file])[0])
    specs = {f"/{name}": spec for name, spec in _specs().items()}
    with open(mcap_path, "rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        records = [m.name for m in reader.iter_metadata()]
    channels = list(summary.channels.values())
    if any(yaml.safe_load(c.metadata.get("offered_qos_profiles", "") or "[]")
           != [QosProfile.from_any(qos_profile(specs[c.topic])).to_rosbag2_dict()]
           for c in channels):
        gaps.append("offered QoS differs")
    if not all(c.metadata.get("topic_type_hash", "").startswith("RIHS01_") for c in channels):
        gaps.append("no topic_type_hash")
    if records.count("rosbag2") < 2:
        gaps.append("no rosbag2 record at open")
    sizes = [c.uncompressed_size for c in summary.chunk_indexes]
    if max(sizes, default=0) > DEFAULT_CHUNK_SIZE + 4096:
        gaps.append(f"{max(sizes) // 1024} KiB chunks")
    with open(mcap_path, "rb") as handle:
        from mcap.records import Chunk
        from mcap.data_stream import ReadDataStream
        first = min(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        handle.seek(first.chunk_start_offset + 1 + 8)
        if Chunk.read(ReadDataStream(handle)).uncompressed_crc == 0:
            gaps.append("no chunk CRC")
    if "pm_ilc.scenario" not in records:
        gaps.append("no pm_ilc records")
    cut = folder.parent / (folder.name + "_cut")
    shutil.copytree(folder, cut)
    cut_file = cut / mcap_path.name
    (cut / "metadata.yaml").unlink()
    with open(cut_file, "r+b") as handle:
        handle.truncate(int(cut_file.stat().st_size * 0.6))
    try:
        report = recover(cut)
        ours = sum(1 for _ in read_bag(cut))
        with Reader(cut) as theirs:
            if not 0 < ours == report.message_count == theirs.message_count:
                gaps.append("recover: counts differ")
    except Exception as exc:  # noqa: BLE001 - any failure is a gap
        gaps.append(f"recover: {type(exc).__name__}")
    return gaps


def run(samples: int = 20_000, repeat: int = 3) -> list[Section]:
    from pm_bag.writer import DEFAULT_CHUNK_SIZE

    messages = sample_messages(samples)
    n = len(messages)
    kib = DEFAULT_CHUNK_SIZE // 1024
    cases: list[tuple[str, str, Callable[[Path], tuple[float, float, float]]]] = [
        ("pm_bag Rosbag2Writer", f"{kib} KiB, none",
         lambda f: run_pm_bag(f, messages, DEFAULT_CHUNK_SIZE)),
        ("rosbags rosbag2.Writer (v9, MCAP)", "1 MiB (fixed), none",
         lambda f: run_rosbags(f, messages)),
        ("pm_recorder callback on pm_bag", f"{kib} KiB, none",
         lambda f: run_recorder_callbacks(f, messages, DEFAULT_CHUNK_SIZE)),
        ("pm_bag Rosbag2Writer", "64 KiB, none", lambda f: run_pm_bag(f, messages, 64 * 1024)),
        ("pm_bag Rosbag2Writer", "1 MiB, none", lambda f: run_pm_bag(f, messages, 1024 * 1024)),
        ("pm_bag Rosbag2Writer", f"{kib} KiB, lz4",
         lambda f: run_pm_bag(f, messages, DEFAULT_CHUNK_SIZE, "lz4")),
        ("pm_bag Rosbag2Writer", f"{kib} KiB, zstd",
         lambda f: run_pm_bag(f, messages, DEFAULT_CHUNK_SIZE, "zstd")),
    ]
    rows = []
    data = {}
    for name, chunking, case in cases:
        best: tuple[float, float, float] | None = None
        size = 0
        gaps: list[str] = []
        for i in range(repeat):
            with tempfile.TemporaryDirectory() as tmp:
                folder = Path(tmp) / f"bag{i}"
                result = case(folder)
                size = sum(p.stat().st_size for p in folder.glob("*.mcap"))
                if i == 0:
                    gaps = contract_gaps(folder)
            if best is None or result[1] < best[1]:
                best = result
        assert best is not None
        wall, cpu, close = best
        rows.append([name, chunking, f"{n / wall:,.0f}", f"{1e6 * cpu / n:.2f}",
                     f"{n / cpu / len(SAMPLE_TOPICS):,.0f}", f"{1e3 * close:.1f}",
                     f"{size / n:.0f}", "yes" if not gaps else "no: " + "; ".join(gaps),
                     load_average()])
        data[f"{name}, {chunking}"] = {"messages_per_s": n / wall,
                                       "cpu_us_per_message": 1e6 * cpu / n, "gaps": gaps}
    return [Section(
        f"Bag writer alone: {samples:,} samples of the trial's mix "
        f"({len(SAMPLE_TOPICS)} messages a sample, {n:,} messages), best of {repeat}",
        markdown_table(["writer", "chunks, compression", "messages/s", "CPU us/message",
                        "samples/s of CPU", "close ms", "bytes/message", "meets the bag contract",
                        "load after"], rows),
        [f"`.venv/bin/python bench/bag_writer.py --samples {samples} --repeat {repeat}`.  "
         "samples/s of CPU: the samples a second that one core spent on this path alone "
         "could record.  The contract column is contract_gaps(), the same checks on every "
         "writer's bag: file <folder>_0.mcap and ros_distro jazzy in metadata.yaml; each "
         "channel's offered QoS (the contract's) and topic_type_hash; a rosbag2 record at "
         "open; chunks within bag.chunk_size (what SIGKILL can lose), with CRCs; the trial's "
         "pm_ilc.scenario/pm_ilc.trial records (the analysis reads them; rosbags' writer has "
         "no call for MCAP metadata records); recover of a copy cut at 60 % read back by "
         "pm_bag's and rosbags' readers."], data)]


def _recorder_threads(stop: Any, snaps: list[tuple[float, dict[str, float]]]) -> None:
    """Poll the recorder's threads' CPU seconds (by thread name) every 0.25 s until ``stop``."""
    from common import CLK_TCK

    proc = None
    while not stop.is_set():
        if proc is None:
            proc = next((p for p in Path("/proc").iterdir() if p.name.isdigit()
                         and _cmdline_has(p, b"pm_bag.recorder_node")), None)
        if proc is not None:
            snap: dict[str, float] = {}
            try:
                for task in (proc / "task").iterdir():
                    stat = (task / "stat").read_text()
                    name = stat[stat.index("(") + 1:stat.rindex(")")]
                    fields = stat[stat.rindex(")") + 2:].split()
                    key = "dds.*" if name.startswith("dds.") else name
                    snap[key] = snap.get(key, 0.0) + (int(fields[11]) + int(fields[12])) / CLK_TCK
                snaps.append((time.monotonic(), snap))
            except OSError:
                pass
        stop.wait(0.25)


def _cmdline_has(proc: Path, text: bytes) -> bool:
    """Whether ``proc`` runs ``text`` itself (not a profiler wrapped around it)."""
    try:
        argv = (proc / "cmdline").read_bytes().split(b"\0")
    except OSError:
        return False
    return text in argv and not argv[0].endswith(b"py-spy")


def profile(writer_us: float, iterations: int = 20) -> Section:
    """Where the recorder's CPU goes in a lockstep trial, by thread; ``writer_us``: its share.

    ``writer_us`` is the CPU us a message of the recorder's callback on pm_bag's
    writer measured alone (:func:`run`); times the trial's message rate it is
    what the callback and the writer take of the executor thread.
    """
    import threading

    from common import run_ros_trial

    stop = threading.Event()
    snaps: list[tuple[float, dict[str, float]]] = []
    poller = threading.Thread(target=_recorder_threads, args=(stop, snaps), daemon=True)
    poller.start()
    try:
        result = run_ros_trial(iterations, "lockstep", True, "events")
    finally:
        stop.set()
        poller.join()
    # Steady state: from 40 % into the recorder's life to just before its stop.
    (t0, first), (t1, last) = snaps[len(snaps) * 2 // 5], snaps[max(len(snaps) - 3, 0)]
    span = max(t1 - t0, 1e-9)
    shares = {name: 100.0 * (last[name] - first.get(name, 0.0)) / span for name in last}
    ranked = sorted(shares.items(), key=lambda kv: -kv[1])
    rows = [[name, f"{share:.0f}"] for name, share in ranked]
    rows.append(["all threads", f"{sum(shares.values()):.0f}"])
    rate = result.samples_per_second * len(SAMPLE_TOPICS)
    writer_share = 100.0 * rate * writer_us * 1e-6
    return Section(
        "pm_recorder in a lockstep trial: CPU % of a core by thread",
        markdown_table(["thread", "CPU % (steady state)"], rows),
        [f"`scripts/rosns .venv/bin/python bench/bag_writer.py --profile` (a lockstep trial "
         f"of {iterations} iterations, separate processes).  "
         f"{result.samples_per_second:,.0f} samples/s ({iterations} iterations, events "
         f"executor), so ~{rate:,.0f} messages/s; load after {result.load_after}.  'python' "
         "is the executor's thread: rclpy's take and dispatch (C++), the callback and the "
         f"writer -- of which the callback and writer, at the {writer_us:.2f} us a message "
         f"measured alone above, are ~{writer_share:.0f} % of a core; the rest of it is "
         "rclpy.  dds.* are Fast DDS's receive threads."])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=20_000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="2,000 samples, one run")
    parser.add_argument("--profile", action="store_true",
                        help="also a lockstep trial: the recorder's CPU by thread (run in rosns)")
    args = parser.parse_args(argv)
    if args.quick:
        args.samples, args.repeat = 2_000, 1
    sections = run(args.samples, args.repeat)
    if args.profile:
        recorder_us = next(v["cpu_us_per_message"] for k, v in sections[0].data.items()
                           if k.startswith("pm_recorder callback"))
        sections.append(profile(recorder_us))
    print_sections(sections)
    return 0


if __name__ == "__main__":
    sys.exit(main())
