"""One self-contained HTML page of recorded trials: what to send a colleague.

:func:`render_report` writes, for one trial or several bags side by side:

* the convergence plot (RMS and max |e1| per iteration, every bag);
* per trial: a summary; the scenario (the settings that matter, and the full
  YAML stored in the bag); the per-iteration table (:data:`metrics.COLUMNS` and
  the counts such as ``barrier_samples``, a column no row knows left out and
  said; each cell carrying its full-precision value in ``data-value``); the
  composite energy E_i(T) of (9) (:mod:`pm_ilc_tools.energy`); the equivalents
  of the paper's Figs. 3-6 and the states against the constraints; faults and
  rejected samples (``controller_status``: every change of mode with its
  reason, the final counts by rule; ``sim_status``: the plant's last counts
  and every change of its level or message); what the analysis noted; and the bag's
  metadata (topics, types, counts, QoS, the recorder's records).

Self-contained: styles inline, figures as base64 PNG ``data:`` URIs, no
script, no link to anything outside the page, so it opens anywhere (mail,
an archive, a machine without network).  Nothing here imports rclpy: the
status topics are decoded with rosbags like the rest of the analysis.
"""

from __future__ import annotations

import base64
import html
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from pm_bag import bag_info, iter_decoded
from pm_description import interface as api
from pm_ilc_controller.metrics import COUNTS, table_columns

__all__ = ["StatusEvent", "TrialStatus", "TrialSection", "read_status", "render_report",
           "FIGURE_TITLES", "section_id", "iteration_table", "describe_log_start"]

#: figure file -> caption, in the order the page shows them.
FIGURE_TITLES = (
    ("fig_errors.png", "Fig. 3 / 4 equivalent: e1 (linear and log |e1|), gamma2 and e2 "
                       "against the barriers"),
    ("fig_control_first.png", "Fig. 5 equivalent: u, u_ilc, u_r in the first iteration"),
    ("fig_control_last.png", "Fig. 6 equivalent: u, u_ilc, u_r in the last iteration"),
    ("fig_states.png", "x1, x2 of the first and last iteration against the constraints"),
    ("fig_energy.png", "composite energy E_i(T) of (9) and Theorem 1's bound (26)"),
)

#: controller_status keys shown as the fault and rejection counts (as the supervisor names them).
COUNT_KEYS = ("faults_latched", "watchdog_trips", "rejected_total", "missing_samples_total",
              "learned_iterations")
#: sim_status keys shown as the plant's counts.
PLANT_KEYS = ("clock_mode", "samples_published", "commands_received", "late_commands",
              "missing_commands", "stale_commands", "malformed_commands", "tick_overruns",
              "latency_p99_us", "latency_max_us", "trial_complete")
_LEVELS = {api.LEVEL_OK: "OK", api.LEVEL_WARN: "WARN", api.LEVEL_ERROR: "ERROR", 3: "STALE"}


@dataclass(frozen=True)
class StatusEvent:
    """A status message that said something new (mode, level, reason or fault kind changed)."""

    log_time_ns: int
    topic: str
    level: int
    mode: str
    reason: str
    fault_kind: str = ""


@dataclass
class TrialStatus:
    """What the bag's status topics say about faults and rejected samples."""

    controller_events: list[StatusEvent] = field(default_factory=list)
    controller_last: dict[str, str] = field(default_factory=dict)
    plant_events: list[StatusEvent] = field(default_factory=list)
    plant_last: dict[str, str] = field(default_factory=dict)
    missing_topics: list[str] = field(default_factory=list)

    @property
    def rejected(self) -> dict[str, str]:
        """Rejected state samples by rule (``rejected_<rule>`` of the last status)."""
        return {key[len("rejected_"):]: value for key, value in self.controller_last.items()
                if key.startswith("rejected_") and key != "rejected_total"}


@dataclass
class TrialSection:
    """One trial of the page: the analysis' results and the PNG bytes of its figures."""

    trial: Any                          # pm_ilc_tools.analysis.RecordedTrial
    label: str
    rows: Sequence[Mapping[str, Any]]   # trial.table()
    energy: Any                         # pm_ilc_tools.energy.CompositeEnergy
    status: TrialStatus
    figures: Mapping[str, bytes]        # FIGURE_TITLES file -> PNG bytes
    info: Mapping[str, Any] | None = None   # pm_bag.bag_info (read here if None)


def _find(topics: Sequence[str], name: str) -> str | None:
    wanted = "/" + name
    if wanted in topics:
        return wanted
    matches = [t for t in topics if t.endswith(wanted)]
    return matches[0] if len(matches) == 1 else None


def read_status(bag: Path, info: Mapping[str, Any] | None = None) -> TrialStatus:
    """Read ``controller_status`` and ``sim_status`` of a bag (see :class:`TrialStatus`)."""
    info = bag_info(bag) if info is None else info
    topics = list(info["topics"])
    out = TrialStatus()
    wanted = {}
    for spec in (api.CONTROLLER_STATUS, api.SIM_STATUS):
        topic = _find(topics, spec.name)
        if topic is None:
            out.missing_topics.append("/" + spec.name)
        else:
            wanted[topic] = spec
    if not wanted:
        return out
    seen: dict[str, tuple[Any, ...]] = {}
    for item in iter_decoded(bag, list(wanted), backend="rosbags"):
        controller = wanted[item.topic] is api.CONTROLLER_STATUS
        for status in item.message.status:
            values = {kv.key: kv.value for kv in status.values}
            level = int(status.level[0] if isinstance(status.level, bytes) else status.level)
            mode = values.get("mode", "") if controller else status.message
            event = StatusEvent(item.log_time_ns, item.topic, level, mode,
                                values.get("reason", "") if controller else "",
                                values.get("fault_kind", ""))
            key = (level, event.mode, event.reason, event.fault_kind)
            if seen.get(item.topic) != key:
                (out.controller_events if controller else out.plant_events).append(event)
            seen[item.topic] = key
            if controller:
                out.controller_last = values
            else:
                out.plant_last = values
    return out


# --------------------------------------------------------------------------------------
# HTML
# --------------------------------------------------------------------------------------

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 1.5em auto; max-width: 1150px;
       color: #222; line-height: 1.4; padding: 0 1em; }
h1 { font-size: 1.6em; } h2 { border-bottom: 2px solid #ccc; margin-top: 2em; }
h3 { margin-top: 1.5em; }
table { border-collapse: collapse; font-size: 0.85em; margin: 0.5em 0; }
th, td { border: 1px solid #ccc; padding: 2px 6px; text-align: right; }
th { background: #f0f0f0; } td.text, th.text { text-align: left; }
tr.bad td { background: #fde2e2; }
dl.summary { display: grid; grid-template-columns: max-content auto; gap: 2px 1em; }
dl.summary dt { font-weight: 600; } dl.summary dd { margin: 0; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.9em; color: #555; }
pre { background: #f7f7f7; padding: 0.5em; overflow-x: auto; font-size: 0.8em; }
.ok { color: #176117; font-weight: 600; } .warn { color: #a15c00; font-weight: 600; }
.error { color: #b00020; font-weight: 600; }
nav ul { columns: 2; }
"""


def section_id(label: str, part: str) -> str:
    """Return the HTML id of a trial's section (``trial-<label>-<part>``)."""
    safe = "".join(c if c.isalnum() or c in "-_" else "-" for c in label)
    return f"trial-{safe}-{part}"


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _number(value: Any) -> str:
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return str(value)
    v = float(value)
    return "nan" if math.isnan(v) else "inf" if math.isinf(v) else f"{v:.3e}"


def _cell(value: Any) -> str:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        raw = repr(int(value)) if isinstance(value, int) else repr(float(value))
        return f'<td data-value="{_e(raw)}">{_e(_number(value))}</td>'
    text = str(value)
    if len(text) > 160 or "\n" in text:  # a YAML document: folded, kept as written
        return (f'<td class="text"><details><summary>{len(text)} characters</summary>'
                f"<pre>{_e(text)}</pre></details></td>")
    return f'<td class="text">{_e(text)}</td>'


def _img(png: bytes, alt: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{data}">'


def _figure(png: bytes | None, caption: str) -> str:
    if png is None:
        return f"<p><em>{_e(caption)}: not drawn</em></p>"
    return f"<figure>{_img(png, caption)}<figcaption>{_e(caption)}</figcaption></figure>"


def _table(headers: Sequence[str], rows: Sequence[Sequence[Any]], table_id: str = "",
           bad: Sequence[bool] | None = None) -> str:
    numeric = [all(isinstance(r[k], (int, float)) and not isinstance(r[k], bool) for r in rows)
               if rows else True for k in range(len(headers))]
    head = "".join(f"<th>{_e(h)}</th>" if numeric[k] else f'<th class="text">{_e(h)}</th>'
                   for k, h in enumerate(headers))
    body = []
    for j, row in enumerate(rows):
        css = ' class="bad"' if bad is not None and bad[j] else ""
        body.append(f"<tr{css}>" + "".join(_cell(v) for v in row) + "</tr>")
    ident = f' id="{_e(table_id)}"' if table_id else ""
    return (f"<table{ident}><thead><tr>{head}</tr></thead><tbody>" + "".join(body)
            + "</tbody></table>")


def iteration_table(label: str, rows: Sequence[Mapping[str, Any]]) -> str:
    """Return the HTML per-iteration table of trial ``label``, each cell to the last bit.

    The columns are the analysis' own (:func:`metrics.table_columns`, counts included).

    A column no row knows (``rms_e1_true`` of a rig's bag: the plant's true state is
    unknown) is left out and said, rather than shown as a column of ``nan``.
    """
    columns = [c for c in table_columns(rows)
               if not (rows and all(isinstance(r[c[0]], float) and math.isnan(r[c[0]])
                                    for r in rows))]
    unknown = [c for c in table_columns(rows) if c not in columns]
    headers = [f"{short} [{unit}]" if unit else short for _name, short, unit, _ in columns]
    integers = {"iteration"} | {name for name, *_ in COUNTS}
    cells = [[int(r[n]) if n in integers else float(r[n]) for n, *_ in columns]
             for r in rows]
    margins = ("margin_kb1", "margin_kb2", "margin_ks1", "margin_ks2")
    bad = [any(float(r[m]) <= 0.0 for m in margins if m in r) for r in rows]
    note = ("<p>Not known from this bag, so not shown: "
            + ", ".join(f"{_e(short)} ({_e(meaning)})" for _n, short, _u, meaning in unknown)
            + ".</p>") if unknown else ""
    return note + _table(headers, cells, section_id(label, "iterations"), bad)


def _summary(section: TrialSection) -> str:
    trial, rows = section.trial, section.rows
    crossed = sum(1 for r in rows if r["margin_kb1"] <= 0.0 or r["margin_kb2"] <= 0.0)
    violated = sum(1 for r in rows if r["margin_ks1"] <= 0.0 or r["margin_ks2"] <= 0.0)
    faults = section.status.controller_last.get(
        "faults_latched", "unknown: no controller_status in the bag")
    verdict = ("ok", "constraints held and barriers kept in every iteration") \
        if not crossed and not violated else \
        ("error", f"{violated} iterations violated a constraint, {crossed} crossed a barrier")
    items = [
        ("bag", str(trial.bag)),
        ("trial", trial.trial_metadata.get("trial", "?")),
        ("scenario", f"{trial.scenario.name} (law {trial.scenario.controller().law})"),
        ("iterations", f"{trial.iteration_count} complete ({int(trial.iterations[0])}.."
                       f"{int(trial.iterations[-1])}) of {trial.samples} samples; lead-in "
                       f"{trial.lead_in_samples} samples"),
        ("RMS e1", f"{rows[0]['rms_e1']:.3e} m in iteration {int(rows[0]['iteration'])} -> "
                   f"{rows[-1]['rms_e1']:.3e} m in iteration {int(rows[-1]['iteration'])}"),
        ("largest |gamma2|/kb2", f"{max(r['max_gamma2'] for r in rows) / trial.limits.kb2:.3f}"),
        ("verdict", f'<span class="{verdict[0]}">{_e(verdict[1])}</span>'),
        ("faults latched", str(faults)),
        ("bag complete", "no: truncated, read up to its last complete chunk"
         if trial.truncated else "yes"),
    ]
    return ('<dl class="summary">' + "".join(
        f"<dt>{_e(k)}</dt><dd>{v if k == 'verdict' else _e(v)}</dd>" for k, v in items)
        + "</dl>")


def _scenario(section: TrialSection) -> str:
    trial = section.trial
    s = trial.scenario.controller()
    limits = trial.limits
    rows = [("law", s.law, ""), ("kb1", limits.kb1, "m"), ("kb2", limits.kb2, "m/s"),
            ("ks1", limits.ks1, "m"), ("ks2", limits.ks2, "m/s"), ("p", s.p, ""),
            ("q", s.q, ""), ("k1", s.k1, "1/s"), ("k2", s.k2, ""),
            ("sample rate", trial.scenario.sample_rate, "Hz"),
            ("period", trial.samples * trial.dt, "s")]
    return (_table(["setting", "value", "unit"], rows)
            + f"<p>stored path: <code>{_e(trial.scenario_path or '(none)')}</code></p>"
            + "<details><summary>the full scenario stored in the bag</summary><pre>"
            + _e(trial.scenario.to_yaml()) + "</pre></details>")


def _energy(section: TrialSection) -> str:
    rows = [[r["iteration"], r["v1_e1"], r["v1_gamma2"], r["v2"], r["v3"], r["energy"],
             r["dissipation"]] for r in section.energy.rows()]
    return (_table(["iteration", "V1_1 (BLF e1)", "V1_2 (BLF gamma2)", "V2 (u_ilc)",
                    "V3 (theta_hat)", "E_i(T)", "int k1 e1^2 + k2 gamma2^2"], rows,
                   section_id(section.label, "energy-table"))
            + _figure(section.figures.get("fig_energy.png"), dict(FIGURE_TITLES)
                      ["fig_energy.png"]))


def _level(level: int) -> str:
    name = _LEVELS.get(level, str(level))
    css = {"OK": "ok", "WARN": "warn"}.get(name, "error")
    return f'<span class="{css}">{_e(name)}</span>'


def _events_table(events: Sequence[StatusEvent], t0: int, controller: bool) -> str:
    if not events:
        return "<p>none</p>"
    head = ["t [s]", "level", "mode" if controller else "message"] + \
        (["reason", "fault kind"] if controller else [])
    body = []
    for ev in events:
        cells = [f"{(ev.log_time_ns - t0) * 1e-9:.3f}", _level(ev.level), _e(ev.mode)]
        if controller:
            cells += [_e(ev.reason), _e(ev.fault_kind or "-")]
        body.append("<tr>" + "".join(
            f'<td class="text">{c}</td>' for c in cells) + "</tr>")
    return ("<table><thead><tr>" + "".join(f"<th>{_e(h)}</th>" for h in head)
            + "</tr></thead><tbody>" + "".join(body) + "</tbody></table>")


def _faults(section: TrialSection, t0: int) -> str:
    status = section.status
    parts = []
    if status.missing_topics:
        parts.append(f"<p class=\"warn\">not in the bag: {_e(', '.join(status.missing_topics))}"
                     " (nothing can be said of what they would have reported)</p>")
    last = status.controller_last
    if last:
        counts = [(key, last.get(key, "-")) for key in COUNT_KEYS]
        parts.append("<h4>controller: final counts</h4>"
                     + _table(["count", "value"], counts, section_id(section.label, "counts")))
        parts.append("<h4>controller: rejected state samples by rule</h4>"
                     + _table(["rule", "rejected"], sorted(status.rejected.items()),
                              section_id(section.label, "rejected")))
    parts.append("<h4>controller: changes of mode</h4>"
                 + _events_table(status.controller_events, t0, True))
    if status.plant_last:
        parts.append("<h4>plant (sim_status): last counts</h4>"
                     + _table(["count", "value"], [(k, status.plant_last[k]) for k in PLANT_KEYS
                                                   if k in status.plant_last]))
    parts.append("<h4>plant: changes of status</h4>"
                 + _events_table(status.plant_events, t0, False))
    notes = section.trial.notes
    parts.append("<h4>what the analysis noted</h4>" + (
        "<ul>" + "".join(f"<li>{_e(n)}</li>" for n in notes) + "</ul>" if notes else
        "<p>nothing</p>"))
    return "".join(parts)


def _qos(profiles: Any) -> str:
    out = []
    for p in profiles or []:
        if isinstance(p, Mapping):
            out.append(", ".join(f"{k} {p[k]}" for k in ("reliability", "durability",
                                                         "history", "depth", "liveliness")
                                 if k in p))
    return "; ".join(out)


def _date(ns: Any) -> str:
    if ns is None:
        return "unknown"
    import datetime

    when = datetime.datetime.fromtimestamp(int(ns) * 1e-9, datetime.timezone.utc)
    return f"{int(ns)} ns ({when.isoformat(timespec='milliseconds')})"


#: log times before this are no date: a lockstep plant stamping from 0 (sample time)
_SAMPLE_TIME_BEFORE_NS = 365 * 86_400 * 10**9


def describe_log_start(ns: Any) -> str:
    """Return the bag's first log time as the page shows it: a date, or a lockstep sample time.

    A lockstep trial's recorder logs on the trial's own clock (pm_bag.trial_clock):
    since pm_sim's lockstep epoch is the wall clock's, that is the date it ran; a bag
    of a plant stamping from 0 (or from before that) starts "at 1970", which is said
    as what it is.
    """
    if ns is not None and 0 <= int(ns) < _SAMPLE_TIME_BEFORE_NS:
        return f"{int(ns)} ns (sample time: a lockstep trial's clock starts at 0)"
    return _date(ns)


def _bag(section: TrialSection, info: Mapping[str, Any]) -> str:
    started = info.get("metadata", {}).get("pm_ilc.trial", {}).get("started_unix_ns")
    try:
        started_text = _date(int(started))
    except (TypeError, ValueError):   # absent (not a pm_recorder bag), or not a number
        started_text = "not recorded" if started is None else f"{started!r} (not a time)"
    items = [("file", info.get("path")), ("complete", info.get("complete")),
             ("profile", info.get("profile")), ("library", info.get("library")),
             ("messages", info.get("message_count")),
             ("trial started (wall clock)", started_text),
             ("start (log time)", describe_log_start(info.get("start_time_ns"))),
             ("duration", f"{(info.get('duration_ns') or 0) * 1e-9:.3f} s")]
    topics = [(name, t["type"], t["message_count"], _qos(t.get("offered_qos_profiles")))
              for name, t in info["topics"].items()]
    records = []
    for name, record in info.get("metadata", {}).items():
        for key, value in record.items():
            if name == "pm_ilc.scenario" and key == "yaml":
                value = f"({len(value)} characters: the scenario above)"
            records.append((name, key, value))
    return ('<dl class="summary">' + "".join(f"<dt>{_e(k)}</dt><dd>{_e(v)}</dd>"
                                             for k, v in items) + "</dl>"
            + "<h4>topics</h4>" + _table(["topic", "type", "messages", "offered QoS"], topics,
                                         section_id(section.label, "topics"))
            + "<h4>metadata records</h4>" + _table(["record", "key", "value"], records))


def _trial_html(section: TrialSection) -> str:
    info = section.info if section.info is not None else bag_info(section.trial.bag)
    t0 = int(info.get("start_time_ns") or 0)
    label = section.label
    figures = "".join(_figure(section.figures.get(name), title)
                      for name, title in FIGURE_TITLES if name != "fig_energy.png")
    parts = [
        ("summary", "summary", _summary(section)),
        ("scenario", "scenario", _scenario(section)),
        ("iterations", "per-iteration table", "<p>Rows in red: an iteration that crossed a "
         "barrier or violated a constraint.</p>" + iteration_table(label, section.rows)),
        ("energy", "composite energy E_i(T) of (9)", _energy(section)),
        ("figures", "the paper's Figs. 3-6 and the states", figures),
        ("faults", "faults and rejected samples", _faults(section, t0)),
        ("bag", "the bag", _bag(section, info)),
    ]
    body = "".join(f'<section id="{section_id(label, part)}"><h3>{_e(title)}</h3>{content}'
                   "</section>" for part, title, content in parts)
    return f'<section id="{section_id(label, "trial")}"><h2>trial {_e(label)}</h2>{body}</section>'


def render_report(sections: Sequence[TrialSection], convergence_png: bytes | None,
                  title: str | None = None, path: Path | None = None) -> str:
    """Return the HTML page of ``sections`` (and write it to ``path`` if given)."""
    if not sections:
        raise ValueError("a report needs at least one trial")
    title = title or ("pm-ilc trial report: " + ", ".join(s.label for s in sections))
    nav = "".join(f'<li><a href="#{section_id(s.label, "trial")}">{_e(s.label)}</a> '
                  f'({_e(s.trial.scenario.name)}, {s.trial.iteration_count} iterations)</li>'
                  for s in sections)
    page = (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{_e(title)}</title>"
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        '<link rel="icon" href="data:,">'
        f"<style>{_STYLE}</style></head><body>"
        f"<h1>{_e(title)}</h1>"
        "<p>Written by <code>pm_ilc_analyze</code> from the bags alone (no simulation): "
        "the table is <code>metrics.iteration_metrics</code> over the recorded samples, as "
        "in the offline run.</p>"
        f'<nav><ul>{nav}</ul></nav>'
        '<section id="convergence"><h2>convergence</h2>'
        + _figure(convergence_png, "RMS and max |e1| per iteration, every bag")
        + "</section>"
        + "".join(_trial_html(s) for s in sections)
        + "</body></html>\n")
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(page, encoding="utf-8")
    return page
