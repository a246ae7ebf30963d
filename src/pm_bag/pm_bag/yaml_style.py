"""YAML as yaml-cpp (and so rosbag2) writes it: block style, sequences indented."""

from __future__ import annotations

from typing import Any

import yaml

__all__ = ["dump_yaml"]


class _IndentedSequenceDumper(yaml.SafeDumper):
    """Indents sequences inside mappings, as yaml-cpp (and so rosbag2) does."""

    def increase_indent(self, flow: bool = False, indentless: bool = False) -> None:
        super().increase_indent(flow, False)


def dump_yaml(data: Any) -> str:
    """Return ``data`` as block-style YAML, keys in their order, sequences indented."""
    return yaml.dump(data, Dumper=_IndentedSequenceDumper, sort_keys=False,
                     default_flow_style=False, allow_unicode=True, width=1_000_000)
