r"""The Foxglove layout of a trial's live view: ``docs/foxglove/pm_ilc.json``, made here.

Six plots, on the bridge's channels (:mod:`pm_foxglove_bridge.channels`):

* e1 against +-kb1 and gamma2 against +-kb2 (the barriers of the BLF, (4)-(6)):
  ``controller_state`` labels ``e1_m`` and ``gamma2_m_per_s``, ``/pm_ilc/limits``;
* u, u_ilc and u_r [kPa] (``u_kpa``, ``u_ilc_kpa``, ``u_r_kpa``, (4)-(5));
* x1 against +-ks1 and x2 against +-ks2 (``joint_states`` position[0], velocity[0]);
* RMS e1 per iteration (``/pm_ilc/rms_e1``: x = iteration, y = log10 RMS e1 --
  Foxglove's plot has no log axis, so the axis is log10 of the value).

``controller_state`` is a labelled vector (name[i] labels position[i]); a message
path cannot select by name, so each series reads the index of its label in
:data:`pm_description.interface.CONTROLLER_STATE_FIELDS` and carries the label as
its ``id`` (tests/pure/test_foxglove_layout.py holds both against the interface).
Write it again after a change::

    pm_foxglove_layout docs/foxglove/pm_ilc.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Sequence

import foxglove.layouts as fl

from pm_description import interface as api

from .channels import LIMITS_CHANNEL, RMS_E1_CHANNEL, channel_name

__all__ = ["layout", "layout_json", "controller_state_path", "series_paths", "main", "LAYOUT_FILE"]

#: the layout file in the repository (relative to its root)
LAYOUT_FILE = Path("docs") / "foxglove" / "pm_ilc.json"
_CONTROLLER = channel_name(api.CONTROLLER_STATE)
_STATE = channel_name(api.STATE)
_WINDOW_S = 10.0     # the sliding window of the time plots: ten periods of paper_case1


def controller_state_path(label: str) -> str:
    """Return the message path of one ``controller_state`` label (its index in the vector)."""
    labels = [name for name, _unit, _meaning in api.CONTROLLER_STATE_FIELDS]
    if label not in labels:
        raise ValueError(f"{label!r} is not a controller_state label; labels: {labels}")
    return f"{_CONTROLLER}.position[{labels.index(label)}]"


def _labelled(label: str, text: str, color: str) -> fl.PlotSeries:
    return fl.PlotSeries(value=controller_state_path(label), id=label, label=text, color=color)


def _limit(key: str, text: str) -> list[fl.PlotSeries]:
    return [fl.PlotSeries(value=f"{LIMITS_CHANNEL}.{sign}{key}", id=f"{sign}{key}",
                          label=f"{'-' if sign else '+'}{text}", color="#d62728",
                          line_style="dashed") for sign in ("", "minus_")]


def _time_plot(title: str, unit: str, series: list[fl.PlotSeries]) -> fl.PlotPanel:
    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=series, y_axis_label=unit, show_legend=True, legend_display="floating",
        time_window_mode="sliding", following_view_width=_WINDOW_S, is_synced=True))


def layout() -> fl.Layout:
    """Return the live view: six plots (see the module docstring)."""
    e1 = _time_plot("e1 against ±kb1", "m",
                    [_labelled("e1_m", "e1", "#1f77b4"), *_limit("kb1", "kb1")])
    gamma2 = _time_plot("gamma2 against ±kb2", "m/s",
                        [_labelled("gamma2_m_per_s", "gamma2", "#1f77b4"), *_limit("kb2", "kb2")])
    inputs = _time_plot("u = u_ilc + u_r", "kPa", [
        _labelled("u_kpa", "u", "#1f77b4"), _labelled("u_ilc_kpa", "u_ilc", "#2ca02c"),
        _labelled("u_r_kpa", "u_r", "#ff7f0e")])
    x1 = _time_plot("x1 against ±ks1", "m", [
        fl.PlotSeries(value=f"{_STATE}.position[0]", id="x1", label="x1", color="#1f77b4"),
        *_limit("ks1", "ks1")])
    x2 = _time_plot("x2 against ±ks2", "m/s", [
        fl.PlotSeries(value=f"{_STATE}.velocity[0]", id="x2", label="x2", color="#1f77b4"),
        *_limit("ks2", "ks2")])
    rms = fl.PlotPanel(title="RMS e1 per iteration (log10)", config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=f"{RMS_E1_CHANNEL}.log10_rms_e1", id="log10_rms_e1",
                             label="log10 RMS e1 [log10 m]", color="#9467bd")],
        x_axis_val="custom", x_axis_path=fl.PlotXAxisPath(value=f"{RMS_E1_CHANNEL}.iteration"),
        time_range="all", x_axis_label="iteration", y_axis_label="log10 m", show_legend=True))

    def column(*panels: fl.PlotPanel) -> fl.SplitContainer:
        return fl.SplitContainer(direction="column",
                                 items=[fl.SplitItem(content=p) for p in panels])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(content=column(e1, gamma2, inputs)),
        fl.SplitItem(content=column(x1, x2, rms))]))


def layout_json() -> str:
    """Return the layout file's text: indented JSON, one trailing newline."""
    return json.dumps(json.loads(layout().to_json()), indent=2, ensure_ascii=False) + "\n"


def series_paths(document: Any) -> list[dict[str, Any]]:
    """Return every plot series (``value``, ``id``, ...) and x-axis path of a layout document."""
    found: list[dict[str, Any]] = []
    if isinstance(document, dict):
        config = document.get("config") if document.get("panelType") == "Plot" else None
        if isinstance(config, dict):
            found += list(config.get("paths", []))
            if config.get("xAxisPath"):
                found.append(config["xAxisPath"])
        for value in document.values():
            found += series_paths(value)
    elif isinstance(document, list):
        for value in document:
            found += series_paths(value)
    return found


def main(argv: Sequence[str] | None = None) -> int:
    """Write the layout file (``pm_foxglove_layout [PATH]``, default docs/foxglove/pm_ilc.json)."""
    parser = argparse.ArgumentParser(prog="pm_foxglove_layout", description=main.__doc__)
    parser.add_argument("path", nargs="?", type=Path, default=LAYOUT_FILE)
    args = parser.parse_args(argv)
    args.path.parent.mkdir(parents=True, exist_ok=True)
    args.path.write_text(layout_json())
    print(f"wrote {args.path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
