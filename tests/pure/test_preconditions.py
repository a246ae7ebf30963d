"""Preconditions of Theorem 1 and the scenario-file loader (ROS 2 params YAML).

The preconditions are those of Remark 2, Property 2, Assumption 1 and Section III-A.
"""

from __future__ import annotations

import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from pm_description.plant import BenchmarkPlant, Friction, PhysicalPlant
from pm_description.scenario import (CONTROLLER_NODE, SHARED, SIM_NODE, ControllerSettings,
                                     ScenarioError, load_scenario, parse_scenario)
from pm_description.trajectory import sinusoid
from pm_ilc_controller.law import settings_from_arrays
from pm_ilc_controller.preconditions import check_preconditions, suggest_bounds

CONFIG = Path(__file__).resolve().parents[2] / "src" / "pm_description" / "config"
CASES = {"paper_case1": (0.0048, 0.006), "paper_case2": (0.0038, 0.0045)}
KS1, KS2 = 0.02, 0.15
A, B, C = 0.5e-4, 0.6e-2, 0.05  # Section V


@pytest.fixture(scope="module")
def reference():
    return sinusoid(0.015, 1.0, 1000.0)


@pytest.fixture(scope="module")
def plant():
    return BenchmarkPlant()


def refuse(settings, reference, plant=None, initial_state=None, ks1=KS1, ks2=KS2):
    with pytest.raises(ScenarioError) as exc:
        check_preconditions(settings, reference, ks1, ks2, plant, initial_state=initial_state)
    return str(exc.value)


def sup_desired_input_by_hand(reference):
    """Compute sup |u_r| along the reference by hand, worst over the branches (Fig. 2).

    u_r solves x2r' = -K x1r - B x2r + (a x2r + b x1r + c) u_r; the worst is taken over
    the inflation/deflation and K branches.
    """
    t = reference.times
    s = np.sin(4 * np.pi * t)
    worst = 0.0
    for bb in (0.69 + 0.069 * s, 0.72 + 0.072 * s):
        for kk in (5.27 + 0.53 * s, 4.01 + 0.4 * s):
            u = (reference.x2_dot + kk * reference.x1 + bb * reference.x2) / (
                A * reference.x2 + B * reference.x1 + C)
            worst = max(worst, float(np.max(np.abs(u))))
    return worst


# -- both shipped paper cases are accepted ---------------------------------------

@pytest.mark.parametrize("case", sorted(CASES))
def test_shipped_paper_cases_are_accepted(case):
    sc = load_scenario(CONFIG / f"{case}.yaml")
    s = sc.controller()
    assert (s.kb1, s.kb2) == CASES[case]
    assert (s.p, s.q, s.k1, s.k2) == (100.0, 100.0, 10.0, 50.0)  # Section V
    ref = sc.reference()
    assert sc.position_limit == KS1 and sc.velocity_limit == KS2
    check_preconditions(s, ref, sc.position_limit, sc.velocity_limit, sc.plant(),
                        initial_state=sc.initial_state(ref))
    # Section V's own arithmetic: |x1| <= 0.015 + kb1 < 0.02, |x2| <= 0.03 pi + 10 kb1 + kb2 < 0.15
    assert 0.015 + s.kb1 < KS1
    assert 0.03 * math.pi + 10 * s.kb1 + s.kb2 < KS2


def test_shipped_bounds_cover_the_model(reference):
    s = load_scenario(CONFIG / "paper_case1.yaml").controller()
    assert s.g_min <= C - A * KS2 - B * KS1
    assert s.alpha >= math.hypot(A, B)
    assert s.u_ilc_bound >= sup_desired_input_by_hand(reference)
    assert s.theta_bound[0] >= 5.27 + 0.53 and s.theta_bound[1] >= 0.72 + 0.072


# -- Remark 2 --------------------------------------------------------------------

def test_refuses_kb1_beyond_position_room(reference):
    msg = refuse(replace(ControllerSettings(), kb1=0.0055, kb2=0.001), reference)
    assert "Remark 2 requires kb1 < ks1 - sup|x1r|" in msg
    assert "kb1 = 0.0055" in msg
    assert "0.02 - 0.015 = 0.005 m" in msg


def test_kb1_rule_is_strict_and_just_inside_is_accepted(reference):
    limit = KS1 - 0.015
    msg = refuse(replace(ControllerSettings(), kb1=limit, kb2=0.001), reference)
    assert "kb1 < ks1 - sup|x1r|" in msg
    check_preconditions(replace(ControllerSettings(), kb1=0.00499, kb2=0.005), reference, KS1, KS2)


def test_refuses_kb2_beyond_velocity_room(reference):
    kb1 = 0.0048
    limit2 = KS2 - 0.03 * math.pi - 10.0 * kb1
    msg = refuse(replace(ControllerSettings(), kb2=0.008), reference)
    assert "Remark 2 requires kb2 < ks2 - sup|x2r| - k1 kb1" in msg
    assert "kb2 = 0.008" in msg
    assert f"0.15 - {0.03 * math.pi:.6g} - 10 x 0.0048 = {limit2:.6g} m/s" in msg
    # k1 enters the rule: a larger kappa_1 leaves no room at all
    msg = refuse(replace(ControllerSettings(), k1=12.0), reference)
    assert "k1 kb1" in msg and "12 x 0.0048" in msg
    check_preconditions(replace(ControllerSettings(), kb2=limit2 * 0.999), reference, KS1, KS2)


def test_remark_2_in_a_sweep_names_the_set(reference):
    s = settings_from_arrays(ControllerSettings(), kb1=[0.0048, 0.0055], kb2=[0.006, 0.001])
    msg = refuse(s, reference)
    assert "parameter set 1" in msg and "0.0055" in msg


# -- bounds the paper leaves open (docs/paper_decisions.md, decision 4) ---------------------------

def test_refuses_g_min_above_inf_g(reference, plant):
    inf_g = C - abs(A) * KS2 - abs(B) * KS1  # g = a x2 + b x1 + c over the constraint box
    msg = refuse(replace(ControllerSettings(), g_min=0.0499), reference, plant)
    assert "robust.g_min = 0.0499 must be <= " + f"{inf_g:.6g}" in msg
    assert "inf g" in msg and "Property 2" in msg
    check_preconditions(replace(ControllerSettings(), g_min=inf_g * 0.9999), reference, KS1, KS2,
                        plant)


def test_refuses_alpha_below_lipschitz_constant(reference, plant):
    lip = math.sqrt(A * A + B * B)  # |a e2 + b e1| <= sqrt(a^2 + b^2) ||e||
    msg = refuse(replace(ControllerSettings(), alpha=0.006), reference, plant)
    assert f"robust.alpha = 0.006 must be >= {lip:.6g}" in msg
    assert "sqrt(a^2 + b^2)" in msg


def test_refuses_beta_below_friction_lipschitz_constant(reference):
    plant = BenchmarkPlant(friction=Friction(coulomb=0.1, viscous=0.5, velocity_scale=0.01))
    msg = refuse(replace(ControllerSettings(), beta=1.0), reference, plant)
    assert "robust.beta = 1 must be >= 10.5" in msg
    check_preconditions(replace(ControllerSettings(), beta=10.5), reference, KS1, KS2, plant)


def test_refuses_u_ilc_bound_below_sup_desired_input(reference, plant):
    sup_u = sup_desired_input_by_hand(reference)
    assert 10.0 < sup_u < 12.0  # about 10.8 kPa (Fig. 6's u_d)
    msg = refuse(replace(ControllerSettings(), u_ilc_bound=0.95 * sup_u), reference, plant)
    assert f"projection.u_ilc_bound = {0.95 * sup_u:.6g} must be >= {sup_u:.6g}" in msg
    assert "sup|u_r(t)|" in msg
    check_preconditions(replace(ControllerSettings(), u_ilc_bound=sup_u * 1.0001), reference,
                        KS1, KS2, plant)


def test_refuses_theta_bounds_below_sup_k_and_sup_b(reference, plant):
    msg = refuse(replace(ControllerSettings(), theta_bound=(5.0, 1.0)), reference, plant)
    assert "projection.theta_bound[0] = 5 must be >= 5.8, sup|K(t)|" in msg
    msg = refuse(replace(ControllerSettings(), theta_bound=(10.0, 0.7)), reference, plant)
    assert "projection.theta_bound[1] = 0.7 must be >= 0.792, sup|B(t)|" in msg


@pytest.mark.parametrize("field,name", [("p", "gains.p"), ("q", "gains.q"), ("k1", "gains.k1"),
                                        ("k2", "gains.k2"), ("kb1", "bounds.kb1"),
                                        ("kb2", "bounds.kb2"), ("g_min", "robust.g_min"),
                                        ("u_ilc_bound", "projection.u_ilc_bound")])
@pytest.mark.parametrize("value", [0.0, -1.5])
def test_refuses_non_positive_gains(reference, field, name, value):
    msg = refuse(replace(ControllerSettings(), **{field: value}), reference)
    assert f"{name} = {value:g} must be > 0" in msg


def test_refuses_non_positive_theta_bound_and_negative_alpha_beta(reference):
    msg = refuse(replace(ControllerSettings(), theta_bound=(10.0, 0.0)), reference)
    assert "projection.theta_bound[1] = 0 must be > 0" in msg
    msg = refuse(replace(ControllerSettings(), alpha=-0.1), reference)
    assert "robust.alpha = -0.1 must be >= 0" in msg
    msg = refuse(replace(ControllerSettings(), beta=-1.0), reference)
    assert "robust.beta = -1 must be >= 0" in msg
    msg = refuse(replace(ControllerSettings(), p=float("nan")), reference)
    assert "gains.p = nan" in msg


# -- the barrier's domain at the first sample (docs/paper_decisions.md, decision 7) ---------------

def test_refuses_rest_start_without_lead_in(reference):
    x2r0 = 0.03 * math.pi
    msg = refuse(ControllerSettings(), reference, initial_state=(0.0, 0.0))
    assert "|gamma2(0)| < kb2" in msg
    assert f"|gamma2(0)| = {x2r0:.6g} m/s (kb2 = 0.006)" in msg
    assert "lead-in" in msg


def test_refuses_e1_off_orbit(reference):
    msg = refuse(ControllerSettings(), reference, initial_state=(0.006, 0.03 * math.pi))
    assert "|e1(0)| = 0.006 m (kb1 = 0.0048)" in msg


def test_accepts_a_start_inside_both_barriers(reference):
    s = ControllerSettings()
    e1 = 0.5 * s.kb1
    sigma = 0.03 * math.pi - math.cos(math.pi * 0.25 / 2) ** 2 * s.k1 * e1
    check_preconditions(s, reference, KS1, KS2, initial_state=(e1, sigma + 0.5 * s.kb2))
    refuse(s, reference, initial_state=(e1, sigma + 1.0001 * s.kb2))


# -- physical plant ----------------------------------------------------------------------

def test_physical_bounds_cover_both_damping_branches(reference):
    plant = PhysicalPlant()
    lim = suggest_bounds(plant, reference, KS1, KS2)
    p = plant.params
    m = p.mass
    x0 = p.equilibrium_contraction()
    b = -0.011 / m * 1000.0
    c = (0.0022 - 0.011 * x0) / m * 1000.0
    for b1 in (2.27e-4, 3.2e-3):
        a = -b1 / m * 1000.0
        assert lim["g_min_at_most"] <= c - abs(a) * KS2 - abs(b) * KS1 + 1e-12
        assert lim["alpha_at_least"] >= math.hypot(a, b) - 1e-12


# -- scenario files (ROS 2 params YAML) ---------------------------------------------------

def parse(text):
    return parse_scenario(text)


def test_unknown_parameter_with_suggestion():
    with pytest.raises(ScenarioError) as exc:
        parse("pm_ilc_controller:\n  ros__parameters:\n    gains: {pp: 100.0}\n")
    msg = str(exc.value)
    assert "unknown parameter 'gains.pp'" in msg and "did you mean 'gains.p'?" in msg
    with pytest.raises(ScenarioError, match=r"did you mean 'bounds.kb2'"):
        parse("pm_ilc_controller:\n  ros__parameters:\n    bounds: {kb_2: 0.006}\n")


def test_integer_where_double_required_says_write_float():
    with pytest.raises(ScenarioError) as exc:
        parse("pm_ilc_controller:\n  ros__parameters:\n    gains: {p: 100}\n")
    msg = str(exc.value)
    assert "gains.p = 100 must be a double" in msg
    assert "write 100.0" in msg
    with pytest.raises(ScenarioError, match="write 1000.0"):
        parse("/**:\n  ros__parameters:\n    sample_rate: 1000\n")


def test_double_where_integer_required():
    with pytest.raises(ScenarioError, match="plant.substeps = 2.0 must be an integer"):
        parse("pm_sim:\n  ros__parameters:\n    plant: {substeps: 2.0}\n")
    with pytest.raises(ScenarioError, match="must be an integer"):
        parse("pm_sim:\n  ros__parameters:\n    plant: {substeps: true}\n")


def test_parameter_in_wrong_section_names_the_right_one():
    with pytest.raises(ScenarioError) as exc:
        parse("pm_sim:\n  ros__parameters:\n    gains: {p: 100.0}\n")
    assert "it belongs in section 'pm_ilc_controller'" in str(exc.value)
    with pytest.raises(ScenarioError, match="it belongs in section '/\\*\\*'"):
        parse("pm_ilc_controller:\n  ros__parameters:\n    sample_rate: 1000.0\n")


@pytest.mark.parametrize("text,choices", [
    ("pm_sim:\n  ros__parameters:\n    plant: {model: benchmrk}\n", "benchmark, physical"),
    ("pm_ilc_controller:\n  ros__parameters:\n    robust: {switching: sat}\n",
     "sign, boundary_layer"),
    ("pm_sim:\n  ros__parameters:\n    initial_state: {mode: resting}\n",
     "on_orbit, rest, explicit"),
    ("/**:\n  ros__parameters:\n    trajectory: {kind: spline}\n", "sinusoid, file"),
])
def test_bad_choice_string(text, choices):
    with pytest.raises(ScenarioError, match=re.escape(f"must be one of {choices}")):
        parse(text)


def test_structure_refusals():
    with pytest.raises(ScenarioError, match=r"unknown section 'pm_simm' \(did you mean 'pm_sim'"):
        parse("pm_simm:\n  ros__parameters: {}\n")
    with pytest.raises(ScenarioError, match="must hold exactly 'ros__parameters'"):
        parse("pm_sim:\n  plant: {model: benchmark}\n")
    with pytest.raises(ScenarioError, match="must hold exactly 'ros__parameters'"):
        parse("pm_sim:\n  ros__parameters: {}\n  extra: 1\n")
    with pytest.raises(ScenarioError, match="map of node sections"):
        parse("- a\n- b\n")
    with pytest.raises(ScenarioError, match="not valid YAML"):
        parse("a: [\n")
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(CONFIG / "no_such_case.yaml")


@pytest.mark.parametrize("case", sorted(CASES))
def test_shipped_files_are_ros2_params_yaml(case):
    text = (CONFIG / f"{case}.yaml").read_text()
    doc = yaml.safe_load(text)
    assert isinstance(doc, dict)
    assert SHARED in doc and "/**" == SHARED
    assert {SIM_NODE, CONTROLLER_NODE} <= set(doc)
    for section, body in doc.items():
        assert set(body) == {"ros__parameters"}, section
        assert isinstance(body["ros__parameters"], dict)
    shared = doc["/**"]["ros__parameters"]
    assert shared["sample_rate"] == 1000.0 and isinstance(shared["sample_rate"], float)
    assert doc[CONTROLLER_NODE]["ros__parameters"]["bounds"] == {"kb1": CASES[case][0],
                                                                 "kb2": CASES[case][1]}

    # every leaf is a ROS 2 parameter value type (bool, int, double, string, homogeneous list)
    def leaves(node):
        if isinstance(node, dict):
            for v in node.values():
                yield from leaves(v)
        else:
            yield node
    for leaf in leaves(doc):
        assert isinstance(leaf, (bool, int, float, str)) or (
            isinstance(leaf, list) and len({type(v) for v in leaf}) == 1), leaf


@pytest.mark.parametrize("case", sorted(CASES))
def test_scenario_to_yaml_round_trip(case):
    sc = load_scenario(CONFIG / f"{case}.yaml")
    text = sc.to_yaml()
    doc = yaml.safe_load(text)
    for body in doc.values():
        assert set(body) == {"ros__parameters"}
    again = parse_scenario(text)
    assert dict(again.values) == dict(sc.values)


def test_with_values_checks_names_and_types():
    sc = load_scenario(CONFIG / "paper_case1.yaml")
    assert sc.with_values(gains__p=50.0).controller().p == 50.0
    with pytest.raises(ScenarioError, match="unknown parameter 'gains.pp'"):
        sc.with_values(gains__pp=1.0)
    with pytest.raises(ScenarioError, match="write 50.0"):
        sc.with_values(gains__p=50)
    with pytest.raises(ScenarioError, match="must be one of"):
        sc.with_values(initial_state__mode="nowhere")


def test_exponent_floats_accepted_like_ros2():
    sc = parse("/**:\n  ros__parameters:\n    sample_rate: 1.0e3\n"
               "    alignment: {position_tolerance: 1e-6}\n")
    assert sc.sample_rate == 1000.0
    assert sc.get("alignment.position_tolerance") == 1e-6
