"""The ``pm_bag`` command line: ``info <bag>`` and ``recover <bag>``.

Run as ``python -m pm_bag info bags/<trial>`` (or the ``pm_bag`` console
script): ``info`` prints :func:`pm_bag.reader.bag_info` as YAML (without the
QoS profiles, metadata records by name only); ``recover`` runs
:func:`pm_bag.recovery.recover` and says what it did.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from .reader import bag_info
from .recovery import recover
from .yaml_style import dump_yaml

__all__ = ["main"]

DESCRIPTION = "Inspect and recover rosbag2 bags with MCAP storage, without ROS."


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m pm_bag", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("info", help="summarise a bag from its MCAP").add_argument("bag", type=Path)
    rec = sub.add_parser("recover", help="make a bag whose recorder died readable")
    rec.add_argument("bag", type=Path)
    rec.add_argument("--no-damaged-copy", action="store_true",
                     help="delete the damaged original instead of keeping <file>.damaged")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``info <bag>`` (:func:`bag_info` as YAML) or ``recover <bag>``; return 0."""
    args = _parser().parse_args(argv)
    if args.command == "info":
        info = bag_info(args.bag)
        for topic in info["topics"].values():
            topic.pop("offered_qos_profiles")
        info["metadata"] = sorted(info["metadata"])
        print(dump_yaml(info), end="")
        return 0
    report = recover(args.bag, keep_damaged_copy=not args.no_damaged_copy)
    print(f"{report.mcap_path}: {report.message_count} messages "
          f"({'rewritten' if report.rewritten else 'complete, metadata.yaml rebuilt'})")
    if report.rewritten:
        print(f"ignored the last {report.unread_bytes} bytes "
              f"({report.error or 'a summary section without footer'})")
        if report.damaged_copy:
            print(f"original kept as {report.damaged_copy}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
