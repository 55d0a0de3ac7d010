"""Load specifications are checked before any computation, with the component named."""
import numpy as np
import pytest

import fftmre
from fftmre import LoadError, Material, Step

OK_F = [["x", "x", "x"], [0, "x", "x"], [0, 0, 0.9]]
OK_P = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]


def solve(step, mats=None):
    return fftmre.solve(np.zeros((4, 4, 4), np.int8), mats or [Material(mu=1e3)], step)


@pytest.mark.parametrize("F,P,msg", [
    ([["x", "x", "x"], [0, "x", "x"], [0, 0, 0.9]], [[0, 0, 0], ["x", 0, 0], ["x", "x", 0]], "33 is prescribed twice"),
    ([["x", "x", "x"], [0, "x", "x"], [0, 0, "x"]], [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]], "33 is prescribed neither"),
    ([["x", "x", "x"], ["x", "x", "x"], [0, 0, 0.9]], [[0, 0, 0], [0, 0, 0], ["x", "x", "x"]], "rotation about axis 3"),
    ([["x", "x", "x"], [0, "x", "x"], [0, 0, float("nan")]], OK_P, "F33 = nan is not finite"),
    ([["x", "x"], [0, "x", "x"], [0, 0, 0.9]], OK_P, "row 1 must have 3 entries"),
    ([["x", "x", "x"], [0, "x", "x"], [0, 0, "0.9"]], OK_P, "F33 must be a number"),
])
def test_bad_mixed_control(F, P, msg):
    with pytest.raises(LoadError, match=msg):
        solve(Step(F=F, P=P))


def test_bad_step_fields():
    with pytest.raises(LoadError, match="duration"):
        solve(Step(F=OK_F, P=OK_P, duration=0))
    with pytest.raises(LoadError, match="increments"):
        solve(Step(F=OK_F, P=OK_P, increments=0))
    with pytest.raises(LoadError, match="at most one magnetic"):
        solve(Step(F=OK_F, P=OK_P, H=[0, 0, 1], b=[0, 0, 0.01]))
    with pytest.raises(LoadError, match="3-vector"):
        solve(Step(F=OK_F, P=OK_P, b=[0, 0.01]))
    with pytest.raises(LoadError, match="no steps"):
        solve([])


def test_incompressible_fully_prescribed_needs_unit_determinant():
    with pytest.raises(LoadError, match="det F = 0.9"):
        solve(Step(F=[[1, 0, 0], [0, 1, 0], [0, 0, 0.9]], P=[["x"] * 3] * 3))
    # a compressible phase can follow it
    r = solve(Step(F=[[1, 0, 0], [0, 1, 0], [0, 0, 0.9]], P=[["x"] * 3] * 3), [Material(mu=1e3, kappa=3e3)])
    assert r.F[-1][2, 2] == pytest.approx(0.9)


@pytest.mark.parametrize("kw,msg", [
    (dict(mu=-1.0), "mu must be > 0"), (dict(mu=1.0, mu_v=1.0, tau_v=0.0), "tau_v must be > 0"),
    (dict(mu=1.0, chi=2.0), "mu0_ms must be > 0"), (dict(mu=1.0, kappa=0.0), "kappa must be > 0"),
    (dict(mu=1.0, law="svk"), "needs a bulk modulus K"), (dict(mu=float("inf")), "finite"),
    (dict(mu=1.0, law="foo"), "unknown law"),
])
def test_bad_material(kw, msg):
    with pytest.raises(ValueError, match=msg):
        Material(**kw)


def test_phase_map_and_materials_must_match():
    with pytest.raises(ValueError, match="ids"):
        fftmre.solve(np.ones((4, 4, 4), np.int8) * 2, [Material(mu=1.0)], Step(F=OK_F, P=OK_P))
    with pytest.raises(ValueError, match="3-D"):
        fftmre.solve(np.zeros((4, 4), np.int8), [Material(mu=1.0)], Step(F=OK_F, P=OK_P))
    with pytest.raises(ValueError, match="integer"):
        fftmre.solve(np.zeros((4, 4, 4)), [Material(mu=1.0)], Step(F=OK_F, P=OK_P))


def test_paper_materials():
    m, p = fftmre.paper_materials()
    assert (m.mu, m.mu_v, m.tau_v, m.chi) == (1.03e3, 1.52e3, 0.22e3, 0.0)
    assert (p.mu, p.chi, p.mu0_ms) == (81.78e9, 30.0, 2.5)
    assert m.incompressible and p.incompressible and m.viscous and p.magnetizable
    assert p.mu / m.mu == pytest.approx(7.94e7, rel=1e-3)


def _mixed(F33=0.9, F12=0):
    return [["x", F12, "x"], [0, "x", "x"], [0, 0, F33]]


@pytest.mark.parametrize("F,msg", [
    (_mixed(F33=-0.5), r"step 1: F33 = -0.5 <= 0 turns the cell inside out"),
    (_mixed(F33=0), r"step 1: F33 = 0 <= 0 turns the cell inside out"),
    (_mixed(F33=0.01), r"step 1: F33 = 0.01 is a stretch outside \[0.05, 20\]"),
    (_mixed(F33=25.0), r"step 1: F33 = 25 is a stretch outside \[0.05, 20\]"),
    (_mixed(F12=-30.0), r"step 1: F12 = -30 is a shear whose principal stretch"),
])
def test_unreachable_mixed_target_is_named_before_solving(F, msg):
    P = [[0, "x", 0], ["x", 0, 0], ["x", "x", "x"]]
    with pytest.raises(LoadError, match=msg):
        solve(Step(F=F, P=P))
    # the same target in a later step names that step
    with pytest.raises(LoadError, match=msg.replace("step 1", "step 2")):
        solve([Step(F=_mixed(), P=P), Step(F=F, P=P)])


def test_stretch_bounds_are_inclusive():
    P = [[0, "x", 0], ["x", 0, 0], ["x", "x", "x"]]
    lo, hi = fftmre.loading.STRETCH_RANGE
    for F in (_mixed(F33=lo), _mixed(F33=hi), _mixed(F12=hi), _mixed(F12=-hi)):
        Step(F=F, P=P).validate()
    with pytest.raises(LoadError):
        Step(F=_mixed(F33=lo * (1 - 1e-12)), P=P).validate()


@pytest.mark.parametrize("F,msg", [
    ([[1, 0, 0], [0, 1, 0], [0, 0, -0.5]], r"F33 = -0.5 <= 0"),
    ([[0.5, 0.6, 0], [1.0, 0.5, 0], [0, 0, 1]], r"det F = -0.35 <= 0"),      # positive diagonal, inverted
    ([[4, 0, 0], [0, 4, 0], [0, 0, 4]], r"det F = 64, a volume change outside \[0.05, 20\]"),
    ([[10, 0, 0], [0, 0.04, 0], [0, 0, 2.5]], r"principal stretches 0.04 .. 10, outside \[0.05, 20\]"),  # det 1
])
def test_fully_prescribed_target_checks_det_and_principal_stretches(F, msg):
    with pytest.raises(LoadError, match=r"step 1: .*" + msg):
        solve(Step(F=F, P=[["x"] * 3] * 3), [Material(mu=1e3, kappa=3e3)])


def test_material_count_must_match_the_phase_map():
    from fftmre.solver.stepping import _check_materials

    phase = np.zeros((4, 4, 4), np.int8)
    phase[:2] = 1
    m = Material(mu=1e3)
    with pytest.raises(ValueError, match=r"3 materials for a phase map with ids \[0, 1\]: materials\[2:\] match no "
                                         r"phase"):
        fftmre.solve(phase, [m, m, m], Step(F=OK_F, P=OK_P))
    with pytest.raises(ValueError, match=r"ids \[0, 1\] but only 1 materials"):
        fftmre.solve(phase, [m], Step(F=OK_F, P=OK_P))
    # a (matrix, particle) pair on a cell without particles stays allowed (calibration uses it)
    assert len(_check_materials([m, m], np.zeros((4, 4, 4), np.int8))) == 2
    assert len(_check_materials([m, m], phase)) == 2


def test_stop_names_how_far_the_step_got_towards_its_target():
    from fftmre.solver.stepping import _progress_note

    phase = np.zeros((4, 4, 4), np.int8)
    phase[:2] = 1
    step = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.5]], P=OK_P, increments=2)
    with pytest.raises(fftmre.ConvergenceError) as e:
        fftmre.solve(phase, [Material(mu=1e3), Material(mu=1e5)], step, max_newton=1, max_cutbacks=1)
    # increment 1 is half the step, its one cut-back a quarter: F33 = 1 - 0.5 / 4
    assert ("nothing of the step converged, not even its first 25 % (F33 1 -> 0.875 on the way to the target "
            "F33 = 0.5)") in str(e.value)
    assert e.value.increment == 1
    # part of the way: the component that moves the most, where it got, and the failed try
    step.validate()
    F_end = np.where(step.F_given, step.F_value, 0.0)
    note = _progress_note(step, np.eye(3), F_end, np.zeros((3, 3)), np.zeros((3, 3)), np.diag([1.1, 1.1, 0.8]),
                          np.zeros((3, 3)), 0.4, 0.05)
    assert note == "F33 got from 1 to 0.8 (40 % of the step) on the way to the target 0.5; the last try, 5 % of " \
                   "the step, failed"
    # a stress-controlled step: the stress component is named, in Pa
    sp = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, "x"]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", -500.0]])
    sp.validate()
    note = _progress_note(sp, np.eye(3), np.zeros((3, 3)), np.zeros((3, 3)), np.where(sp.F_given, 0.0, sp.P_value),
                          np.eye(3), np.diag([0.0, 0.0, -200.0]), 0.4, 0.1)
    assert note.startswith("P33 got from 0 to -200 Pa (40 % of the step) on the way to the target -500 Pa")
