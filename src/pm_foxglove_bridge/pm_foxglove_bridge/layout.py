r"""The Foxglove layout of a trial's live view: ``docs/foxglove/pm_ilc.json``, made here.

Six plots, on the bridge's channels (:mod:`pm_foxglove_bridge.channels`):

* e1 against +-kb1 and gamma2 against +-kb2 (the barriers of the BLF, (4)-(6)):
  ``controller_state`` labels ``e1_m`` and ``gamma2_m_per_s``, ``/pm_ilc/limits``;
* u, u_ilc and u_r [kPa] (``u_kpa``, ``u_ilc_kpa``, ``u_r_kpa``, (4)-(5));
* x1 against +-ks1 and x2 against +-ks2 (``joint_states`` position[0], velocity[0]);
* RMS e1 per iteration (``/pm_ilc/rms_e1_history``, the latest message's arrays: x =
  iteration, y = log10 RMS e1 -- Foxglove's plot has no log axis, so the axis is
  log10 of the value; the whole history, also for a Foxglove opened mid-trial).

``controller_state`` is a labelled vector (name[i] labels position[i]); a message
path cannot select by name, so each series reads the index of its label in
:data:`pm_description.interface.CONTROLLER_STATE_FIELDS` and carries the label as
its ``id`` (tests/pure/test_foxglove_layout.py holds both against the interface).

Two files, one layout (docs/live_view.md says what was checked of each):

* ``pm_ilc.json``, what *Layouts -> Import from file* reads: the app's saved
  layout state (``configById`` of ``Plot!<name>`` panels, a binary split tree in
  ``layout``, ``globalVariables``, ``userNodes``, ``playbackConfig``), as Foxglove
  exports a layout;
* ``pm_ilc.sdk.json``, the same panels as ``foxglove.layouts.Layout`` of
  foxglove-sdk (``version``, ``content``: for the SDK's own layout APIs).

Every series is ``enabled`` and takes its time from ``receiveTime`` explicitly: the
app's plot leaves out a series whose ``enabled`` is not true.  Write them again
after a change::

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

from .channels import LIMITS_CHANNEL, RMS_HISTORY_CHANNEL, channel_name

__all__ = ["layout", "layout_json", "import_json", "import_state", "controller_state_path",
           "series_paths", "sdk_path", "main", "LAYOUT_FILE"]

#: the layout file in the repository (relative to its root)
LAYOUT_FILE = Path("docs") / "foxglove" / "pm_ilc.json"
_CONTROLLER = channel_name(api.CONTROLLER_STATE)
_STATE = channel_name(api.STATE)
_WINDOW_S = 10.0     # the sliding window of the time plots: ten periods of paper_case1
_TITLE_KEY = "foxglovePanelTitle"   # a panel's title in the saved state's config


def controller_state_path(label: str) -> str:
    """Return the message path of one ``controller_state`` label (its index in the vector)."""
    labels = [name for name, _unit, _meaning in api.CONTROLLER_STATE_FIELDS]
    if label not in labels:
        raise ValueError(f"{label!r} is not a controller_state label; labels: {labels}")
    return f"{_CONTROLLER}.position[{labels.index(label)}]"


def _series(value: str, key: str, text: str, color: str, **style: Any) -> fl.PlotSeries:
    return fl.PlotSeries(value=value, id=key, label=text, color=color, enabled=True,
                         timestamp_method="receiveTime", **style)


def _labelled(label: str, text: str, color: str) -> fl.PlotSeries:
    return _series(controller_state_path(label), label, text, color)


def _limit(key: str, text: str) -> list[fl.PlotSeries]:
    return [_series(f"{LIMITS_CHANNEL}.{sign}{key}", f"{sign}{key}",
                    f"{'-' if sign else '+'}{text}", "#d62728", line_style="dashed")
            for sign in ("", "minus_")]


def _time_plot(title: str, unit: str, series: list[fl.PlotSeries]) -> fl.PlotPanel:
    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=series, x_axis_val="timestamp", y_axis_label=unit, show_legend=True,
        legend_display="floating",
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
        _series(f"{_STATE}.position[0]", "x1", "x1", "#1f77b4"),
        *_limit("ks1", "ks1")])
    x2 = _time_plot("x2 against ±ks2", "m/s", [
        _series(f"{_STATE}.velocity[0]", "x2", "x2", "#1f77b4"),
        *_limit("ks2", "ks2")])
    rms = fl.PlotPanel(title="RMS e1 per iteration (log10)", config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=f"{RMS_HISTORY_CHANNEL}.log10_rms_e1[:]", id="log10_rms_e1",
                             label="log10 RMS e1 [log10 m]", color="#9467bd", enabled=True)],
        x_axis_val="currentCustom",
        x_axis_path=fl.PlotXAxisPath(value=f"{RMS_HISTORY_CHANNEL}.iteration[:]", enabled=True),
        x_axis_label="iteration", y_axis_label="log10 m", show_legend=True))

    def column(*panels: fl.PlotPanel) -> fl.SplitContainer:
        return fl.SplitContainer(direction="column",
                                 items=[fl.SplitItem(content=p) for p in panels])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(content=column(e1, gamma2, inputs)),
        fl.SplitItem(content=column(x1, x2, rms))]))


def _text(document: Any) -> str:
    return json.dumps(document, indent=2, ensure_ascii=False) + "\n"


def layout_json() -> str:
    """Return the SDK form's text (``pm_ilc.sdk.json``): indented JSON, a trailing newline."""
    return _text(json.loads(layout().to_json()))


def _panel_name(panel: dict[str, Any]) -> str:
    """Return a panel's id in ``configById``: ``Plot!`` and its first series' id."""
    return f"{panel['panelType']}!{panel['config']['paths'][0]['id']}"


def _mosaic(content: dict[str, Any], config_by_id: dict[str, Any]) -> Any:
    """Return the split tree of the app's saved state for one SDK layout node."""
    if content["type"] == "panel":
        name = _panel_name(content)
        if name in config_by_id:
            raise ValueError(f"two panels would be named {name!r}")
        config_by_id[name] = {**content["config"], _TITLE_KEY: content["title"]}
        return name
    if content["type"] != "split":
        raise ValueError(f"no saved-state form for a {content['type']!r} container")
    items = content["items"]
    first, rest = items[0], items[1:]
    if not rest:
        return _mosaic(first["content"], config_by_id)
    weight = sum(float(i.get("proportion", 1)) for i in items)
    head = _mosaic(first["content"], config_by_id)   # first: configById in reading order
    tail = (_mosaic(rest[0]["content"], config_by_id) if len(rest) == 1 else
            _mosaic({**content, "items": rest}, config_by_id))
    return {"direction": content["direction"], "first": head, "second": tail,
            "splitPercentage": round(100.0 * float(first.get("proportion", 1)) / weight, 3)}


def import_state() -> dict[str, Any]:
    """Return the layout as the app saves and imports it (``pm_ilc.json``)."""
    config_by_id: dict[str, Any] = {}
    tree = _mosaic(json.loads(layout().to_json())["content"], config_by_id)
    return {"configById": config_by_id, "globalVariables": {}, "userNodes": {},
            "playbackConfig": {"speed": 1.0}, "layout": tree}


def import_json() -> str:
    """Return the import file's text (``pm_ilc.json``): indented JSON, a trailing newline."""
    return _text(import_state())


def sdk_path(path: Path) -> Path:
    """Return where the SDK form goes beside the import file (``pm_ilc.sdk.json``)."""
    return path.with_suffix(".sdk.json")


def _plot_series(config: Any) -> list[dict[str, Any]]:
    if not isinstance(config, dict):
        return []
    return list(config.get("paths", [])) + ([config["xAxisPath"]] if config.get("xAxisPath")
                                            else [])


def series_paths(document: Any) -> list[dict[str, Any]]:
    """Return every plot series (``value``, ``id``, ...) and x-axis path of a layout document.

    Either form: the SDK's (panels with ``panelType``) or the import file's
    (``configById`` keyed ``Plot!<name>``).
    """
    found: list[dict[str, Any]] = []
    if isinstance(document, dict):
        if document.get("panelType") == "Plot":
            found += _plot_series(document.get("config"))
        if isinstance(document.get("configById"), dict):
            for name, config in document["configById"].items():
                if name.split("!")[0] == "Plot":
                    found += _plot_series(config)
            return found
        for value in document.values():
            found += series_paths(value)
    elif isinstance(document, list):
        for value in document:
            found += series_paths(value)
    return found


def main(argv: Sequence[str] | None = None) -> int:
    """Write the layout files (``pm_foxglove_layout [PATH]``, default docs/foxglove/pm_ilc.json).

    PATH gets the import file; the SDK form goes beside it (``<name>.sdk.json``).
    """
    parser = argparse.ArgumentParser(prog="pm_foxglove_layout", description=main.__doc__)
    parser.add_argument("path", nargs="?", type=Path, default=LAYOUT_FILE)
    args = parser.parse_args(argv)
    args.path.parent.mkdir(parents=True, exist_ok=True)
    args.path.write_text(import_json())
    sdk_path(args.path).write_text(layout_json())
    print(f"wrote {args.path} and {sdk_path(args.path)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
