"""pm_ilc_study: a study's rows do not depend on its chunks or its scheduler; bad input refused."""

from __future__ import annotations

import csv
import math
import socket
from pathlib import Path

import numpy as np
import pytest

from pm_description.plant import SensorNoise
from pm_description.scenario import load_scenario, paper_scenario_path
from pm_ilc_controller.simulation import simulate
from pm_ilc_tools import figures, study, study_cli
from pm_ilc_tools.study import (STUDY_COLUMNS, SetMetrics, StudyError, StudyPlan, parse_scale,
                                parse_scheduler, parse_seeds, run_chunk, run_study)
from pm_ilc_tools.sweep_cli import parse_axis

CONFIG = paper_scenario_path("paper_case1").parent


def _noisy_plan(iterations: int = 2) -> StudyPlan:
    """8 sets: 2 k2 x 2 scalings of c x 2 noise seeds (the length-sensor scenario: noisy)."""
    scenario = load_scenario(CONFIG / "paper_case1_length_sensor.yaml")
    assert scenario.noise().enabled
    return StudyPlan(scenario, (parse_axis("k2=40,60"),), (parse_scale("c=0.8,1.2", "benchmark"),),
                     parse_seeds("3:5"), iterations)


def _same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert a.keys() == b.keys()
    for name in a:
        assert a[name].dtype == b[name].dtype, name
        assert np.array_equal(a[name], b[name], equal_nan=True), (name, a[name], b[name])


@pytest.fixture(scope="module")
def serial_rows():
    return run_study(_noisy_plan(), chunk=8, scheduler="serial", log=None)


# --- results equal a serial run's ---------------------------------------------------------

def test_the_chunking_changes_no_bit_of_any_set(serial_rows):
    for chunk in (1, 3):
        other = run_study(_noisy_plan(), chunk=chunk, scheduler="serial", log=None)
        assert other.chunks == math.ceil(8 / chunk)
        _same(serial_rows.columns, other.columns)


def test_every_axis_reaches_the_sets(serial_rows):
    """Seeds, scalings and gains each change a set's result (so the equalities can fail)."""
    rms = serial_rows.columns["final_rms_e1_true"].reshape(2, 2, 2)  # k2, scale c, seed
    assert np.all(np.isfinite(rms))
    assert np.all(rms[:, :, 0] != rms[:, :, 1])
    assert np.all(rms[:, 0, :] != rms[:, 1, :])
    assert np.all(rms[0] != rms[1])
    np.testing.assert_array_equal(serial_rows.columns["seed"], [3, 4] * 4)
    np.testing.assert_array_equal(serial_rows.columns["scale.c"], [0.8, 0.8, 1.2, 1.2] * 2)


def test_a_local_cluster_gives_the_serial_rows(serial_rows, monkeypatch):
    """Also when the chunks come back last first (each goes to its own place)."""
    import distributed

    def last_first(futures):
        futures = list(futures)
        distributed.wait(futures)
        return reversed(futures)

    monkeypatch.setattr(distributed, "as_completed", last_first)
    chunks = []
    on_dask = run_study(_noisy_plan(), chunk=3, scheduler="local", workers=2, log=None,
                        on_chunk=lambda done, total, sets: chunks.append((done, total, sets)))
    assert "LocalCluster" in on_dask.where
    assert [c[:2] for c in chunks] == [(1, 3), (2, 3), (3, 3)] and chunks[-1][2] == 8
    _same(serial_rows.columns, on_dask.columns)


def test_each_set_equals_its_run_alone_through_the_float_law():
    """Noise-free: a study's set is bit for bit the scalar run of that set's scenario."""
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    plan = StudyPlan(scenario, (parse_axis("k2=35,65"),),
                     (parse_scale("c=0.9,1.1", "benchmark"),
                      parse_scale("stiffness_high_pressure_mean=0.8,1.25", "benchmark")), (0,), 2)
    result = run_study(plan, chunk=3, scheduler="serial", log=None)
    base = scenario.plant().params
    for i in range(plan.sets):
        k2, fc, fk = (float(result.columns[n][i]) for n in
                      ("k2", "scale.c", "scale.stiffness_high_pressure_mean"))
        alone = scenario.with_values(
            gains__k2=k2, plant__benchmark__c=base.c * fc,
            plant__benchmark__stiffness_high_pressure_mean=base.stiffness_high_pressure_mean * fk)
        settings = alone.controller()
        metrics = SetMetrics(1, settings.kb1, settings.kb2, alone.position_limit,
                             alone.velocity_limit)
        simulate(alone, 2, check=False, keep_signals=False,
                 progress=lambda it, s: metrics.add(it, {k: v.reshape(v.shape + (1,))
                                                         for k, v in s.items()}))
        for name, values in metrics.result().items():
            assert values[0] == result.columns[name][i] or (
                np.isnan(values[0]) and np.isnan(result.columns[name][i])), (i, name)


def test_per_set_noise_is_the_noise_of_the_set_run_alone():
    noise = SensorNoise(position_std=1e-5, velocity_std=2e-4, seed=0)
    seeds = [7, 0, 12345]
    draw = noise.source_per_set(seeds, block=7)  # blocks cut across the 20 samples
    batch = [draw() for _ in range(20)]
    for s, seed in enumerate(seeds):
        alone = SensorNoise(1e-5, 2e-4, seed).source()
        for k in range(20):
            p, v = alone()
            assert (batch[k][0][s], batch[k][1][s]) == (p, v), (seed, k)


def test_a_set_that_fails_is_marked_and_changes_no_other_set(monkeypatch, serial_rows):
    real = study.simulate

    def failing_for_k2_60_seed_4(scenario, iterations, settings, batch_shape, noise_seeds,
                                 **kwargs):
        bad = (np.asarray(settings.k2) == 60.0) & (np.asarray(noise_seeds) == 4)
        if np.any(bad):
            raise ValueError("non-finite input to the law: (a test's stand-in)")
        return real(scenario, iterations, settings=settings, batch_shape=batch_shape,
                    noise_seeds=noise_seeds, **kwargs)

    monkeypatch.setattr(study, "simulate", failing_for_k2_60_seed_4)
    result = run_study(_noisy_plan(), chunk=5, scheduler="serial", log=None)
    bad = (result.columns["k2"] == 60.0) & (result.columns["seed"] == 4)
    assert sorted(i for i, _m in result.errors) == list(np.flatnonzero(bad))
    assert np.all(result.columns["diverged"] == bad.astype(int))
    assert np.all(np.isnan(result.columns["final_rms_e1_true"][bad]))
    for name, _h, _u in STUDY_COLUMNS:
        if name != "diverged":
            np.testing.assert_array_equal(result.columns[name][~bad],
                                          serial_rows.columns[name][~bad])


def test_run_chunk_refuses_a_span_outside_the_study():
    with pytest.raises(ValueError, match=r"chunk \[6, 9\) outside the study's 8 sets"):
        run_chunk(_noisy_plan(), 6, 9)


# --- bad input: one clear error naming the value and the rule ------------------------------

@pytest.mark.parametrize("text, expected", [
    ("K=1", r"'K' is not a coefficient of the scenario's plant \(plant.model = benchmark\); "
            r"scalable: .*stiffness_low_pressure_mean"),
    ("plant.physical.load_weight=1,2", r"'plant.physical.load_weight' is not a coefficient"),
    ("nominal_pressure_kpa=1,2", r"'nominal_pressure_kpa' is not a coefficient"),
    ("c", r"--scale 'c': expected NAME=START:STOP:COUNT or NAME=F1,F2"),
    ("c=1:2", r"--scale 'c=1:2': a range is START:STOP:COUNT"),
    ("c=x,y", r"--scale 'c=x,y': not numbers"),
    ("c=0.5,-1", r"--scale 'c=0.5,-1': factor -1 must be > 0"),
    ("c=1,1", r"--scale 'c=1,1': repeated values"),
])
def test_a_bad_scale_is_refused_by_name(text, expected):
    with pytest.raises(StudyError, match=expected):
        parse_scale(text, "benchmark")


def test_a_scale_names_the_field_with_or_without_its_prefix():
    assert parse_scale("plant.benchmark.c=0.5:1.5:3", "benchmark").values == (0.5, 1.0, 1.5)
    assert parse_scale("load_weight=2", "physical").name == "load_weight"


@pytest.mark.parametrize("text, expected", [
    ("0:3", (0, 1, 2)), ("5,1,9", (5, 1, 9)), ("7", (7,)),
])
def test_seed_specs(text, expected):
    assert parse_seeds(text) == expected


@pytest.mark.parametrize("text, expected", [
    ("3:3", r"--seeds '3:3': STOP = 3 must be > START = 3"),
    ("0:2:5", r"--seeds '0:2:5': expected START:STOP"),
    ("a,b", r"--seeds 'a,b': expected START:STOP .* \(whole numbers >= 0\)"),
    ("1.5", r"--seeds '1.5': expected"),
    ("-1,2", r"--seeds '-1,2': seed -1 must be >= 0"),
    ("2,2", r"--seeds '2,2': repeated seeds"),
    (",", r"--seeds ',': no seeds"),
])
def test_a_bad_seed_spec_is_refused(text, expected):
    with pytest.raises(StudyError, match=expected):
        parse_seeds(text)


@pytest.mark.parametrize("text", ["serial", "local", "tcp://10.0.0.5:8786", "localhost:8786",
                                  "tls://sched.example:443"])
def test_scheduler_addresses(text):
    assert parse_scheduler(text) == text


@pytest.mark.parametrize("text", ["tcp://host", "http:/x:1", "cluster", "tcp://h:0",
                                  "tcp://h:70000", ""])
def test_a_malformed_scheduler_is_refused_with_the_rule(text):
    with pytest.raises(StudyError, match=r"--scheduler .*: expected 'serial' .* 'local' .* "
                                         r"\[SCHEME://\]HOST:PORT"):
        parse_scheduler(text)


def test_an_unreachable_scheduler_is_one_clear_error():
    with socket.socket() as probe:  # a port nothing listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    with pytest.raises(StudyError, match=rf"--scheduler '{address}': no Dask scheduler answered "
                                         r"within 1 s"):
        run_study(_noisy_plan(), scheduler=address, connect_timeout=1.0, log=None)


def test_seeds_without_noise_are_refused():
    plan = StudyPlan(load_scenario(paper_scenario_path("paper_case1")), (), (), (0, 1), 1)
    with pytest.raises(StudyError, match=r"--seeds gives 2 seeds but the scenario's sensor "
                                         r"noise is off"):
        run_study(plan, scheduler="serial", log=None)


def test_a_grid_point_that_breaks_a_precondition_is_named():
    plan = StudyPlan(load_scenario(paper_scenario_path("paper_case1")),
                     (parse_axis("k1=10,30"),), (), (0,), 1)
    with pytest.raises(StudyError, match=r"study refused: .*Remark 2.*\(grid point k1 = 30\)"):
        run_study(plan, scheduler="serial", log=None)


@pytest.mark.parametrize("argv, expected", [
    (["--chunk", "0"], "--chunk 0 must be a whole number >= 1"),
    (["--workers", "0"], "--workers 0 must be a whole number >= 1"),
    (["--scale", "K=2"], "'K' is not a coefficient"),
    (["--scheduler", "nowhere"], "--scheduler 'nowhere': expected"),
    (["--grid", "k9=1,2"], "unknown setting 'k9' in --grid"),
    (["--grid", "k2=40,60", "--grid", "gains.k2=50"], "--grid names each setting once"),
    (["--scale", "c=1,2", "--scale", "plant.benchmark.c=3"], "--scale names each coefficient"),
    (["--grid", "k2=1:2:100", "--grid", "k1=1:2:100", "--max-sets", "9999"],
     "the study has 10000 sets, more than --max-sets 9999"),
    (["--iterations", "0"], "--iterations 0 must be >= 1"),
])
def test_the_command_refuses_bad_arguments_in_one_line(argv, expected, capsys):
    assert study_cli.main(argv + ["--scheduler", "serial"] * ("--scheduler" not in argv)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("pm_ilc_study: error: ") and expected in err[-1], err


# --- table, CSV, figure ---------------------------------------------------------------------

def test_the_command_prints_the_table_and_writes_csv_and_figure(tmp_path, capsys):
    out = tmp_path / "study"
    assert study_cli.main(["--scenario", str(CONFIG / "paper_case1_length_sensor.yaml"),
                           "--grid", "k2=40,60", "--scale", "c=0.8,1.2", "--seeds", "3:5",
                           "--iterations", "2", "--scheduler", "serial", "--chunk", "3",
                           "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "[pm_ilc_study] chunk 3/3 done: 8/8 sets" in captured.err
    lines = [line for line in captured.out.splitlines() if line.startswith("| ")]
    assert [line.split("|")[1].strip() for line in lines[1:]] == ["k2=40", "k2=60", "all"]
    with (out / "study.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    reference = run_study(_noisy_plan(), chunk=8, scheduler="serial", log=None)
    assert len(rows) == 8
    assert list(rows[0])[:5] == ["set", "k2", "scale.c", "seed", "final_rms_e1_true"]
    for name, _h, _u in STUDY_COLUMNS:
        parsed = np.array([float(r[name]) for r in rows])
        np.testing.assert_array_equal(parsed, reference.columns[name].astype(float))
    assert (out / "study.png").stat().st_size > 10_000


def test_the_summary_is_the_percentiles_of_the_sets(serial_rows):
    rows = study.summary_rows(serial_rows, per_grid_point=True)
    assert [(label, n) for label, n, _v in rows] == [("k2=40", 4), ("k2=60", 4), ("all", 8)]
    headers = [h for h, _f in study.SUMMARY]
    columns = serial_rows.columns
    for label, _n, values in rows:
        mask = (np.ones(8, bool) if label == "all"
                else columns["k2"] == float(label.split("=")[1]))
        got = dict(zip(headers, values))
        rms, margin = columns["final_rms_e1_true"][mask], columns["min_margin"][mask]
        assert got["rms e1 p50 [m]"] == np.percentile(rms, 50)
        assert got["rms e1 max [m]"] == np.max(rms)
        assert got["margin min"] == np.min(margin)
        assert got["margin p5"] == np.percentile(margin, 5)
        assert got["at barrier"] == np.mean(columns["barrier_samples"][mask] > 0)


def test_the_figure_draws_the_distributions(drawn):
    rms = np.array([1e-4, 2e-4, 4e-4, np.nan, 3e-4, 1.5e-4])
    margin = np.array([0.2, -0.1, 0.05, np.nan, 0.3, 0.1])
    groups = {"c x 0.8": np.array([1, 1, 1, 1, 0, 0], bool),
              "c x 1.2": np.array([0, 0, 0, 0, 1, 1], bool)}
    figures.study_distributions(rms, margin, Path("s.png"), groups=groups, title="t")
    (fig,) = drawn
    ax_rms, ax_margin = fig.axes
    assert ax_rms.get_xscale() == "log"
    assert "1 diverged" in ax_rms.get_title()
    assert len(ax_rms.patches) == 2  # one step histogram per group, each with sets in it
    assert all(patch.get_path().vertices[:, 1].max() >= 1 for patch in ax_rms.patches)
    ecdfs = {line.get_label(): line for line in ax_margin.get_lines()}
    first = ecdfs["c x 0.8 (3)"]
    np.testing.assert_array_equal(first.get_xdata(), [-0.1, 0.05, 0.2])
    np.testing.assert_allclose(first.get_ydata(), [1 / 3, 2 / 3, 1.0])
    np.testing.assert_array_equal(ecdfs["c x 1.2 (2)"].get_xdata(), [0.1, 0.3])
    barrier = ecdfs["barrier (margin 0)"]
    assert list(barrier.get_xdata()) == [0.0, 0.0]
    assert ax_margin.get_legend() is not None


# --- the example in docs/studies.md ---------------------------------------------------------

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "docs" / "studies" / "example" / "study.csv"


def _example_plan() -> StudyPlan:
    """Return the plan of the docs' example command (docs/studies.md)."""
    return StudyPlan(load_scenario(paper_scenario_path("paper_case1")),
                     (parse_axis("k2=30:70:5"),),
                     (parse_scale("c=0.2:1.8:5", "benchmark"),
                      parse_scale("stiffness_low_pressure_mean=0.5:1.5:5", "benchmark")),
                     (0,), 20)


def _example_result() -> study.StudyResult:
    plan = _example_plan()
    with EXAMPLE.open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == plan.sets
    columns = {}
    for name in rows[0]:
        if name == "set":
            continue
        integer = name == "seed" or name in ("barrier_samples", "constraint_samples", "diverged")
        columns[name] = np.array([int(r[name]) if integer else float(r[name]) for r in rows])
    for name, values in plan.columns(0, plan.sets).items():
        np.testing.assert_array_equal(columns[name], values)
    return study.StudyResult(plan, columns, [], 0.0, 1, 0.0, "serial")


def test_the_docs_example_table_is_the_committed_csv():
    table = study_cli.format_summary(_example_result())
    page = (ROOT / "docs" / "studies.md").read_text()
    assert table in page, table


def test_the_docs_example_csv_is_what_the_study_computes_now():
    """A few sets of the committed CSV, recomputed (first, middle, last)."""
    plan, committed = _example_plan(), _example_result().columns
    for start in (0, plan.sets // 2, plan.sets - 1):
        now = run_chunk(plan, start, start + 1)
        for name, _h, _u in STUDY_COLUMNS:
            assert now[name][0] == committed[name][start] or (
                np.isnan(now[name][0]) and np.isnan(committed[name][start])), (start, name)
