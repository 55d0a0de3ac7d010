"""The held-field response (fftmre.pull_in): the classification of a curve, and its stress-free
state against a direct stress-free magnetostriction."""
import numpy as np
import pytest

import fftmre
from fftmre.pull_in import classify_held_field_curve, held_field_response

X = "x"


def test_a_linear_curve_gives_its_zero_exactly():
    lam = np.array([1.0, 0.97, 0.94, 0.91])
    P = 5000.0 * (lam - 0.955)  # positive stiffness, zero at 0.955
    verdict, free, unstable = classify_held_field_curve(lam, P)
    assert verdict == "stable" and unstable is None
    assert free == pytest.approx(0.955, abs=1e-12)


def test_negative_stiffness_before_a_zero_is_pull_in():
    lam = np.array([1.0, 0.95, 0.9, 0.85])
    P = np.array([3690.7, 3634.8, 3789.5, -50.0])  # the stiffness turns negative at 0.95 -> 0.9
    verdict, free, unstable = classify_held_field_curve(lam, P)
    assert verdict == "pull_in" and free is None
    assert unstable == (0.95, 0.9)
    rising = np.array([8300.8, 8695.1])  # already unstable at rest under the field
    assert classify_held_field_curve(lam[:2], rising)[0] == "pull_in"


def test_a_curve_that_neither_crosses_nor_turns_is_undetermined():
    lam = np.array([1.0, 0.98, 0.96])
    assert classify_held_field_curve(lam, np.array([900.0, 600.0, 300.0]))[0] == "undetermined"
    assert classify_held_field_curve(lam[:1], np.array([900.0]))[0] == "undetermined"


def test_no_field_no_stress_is_the_rest_state():
    assert classify_held_field_curve(np.array([1.0, 0.9]), np.array([0.0, -400.0])) == ("stable", 1.0, None)


def test_bad_curves_and_stretches_are_refused_before_a_solve():
    with pytest.raises(ValueError, match="decrease"):
        classify_held_field_curve(np.array([1.0, 1.02]), np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match="same length"):
        classify_held_field_curve(np.array([1.0, 0.9]), np.array([1.0]))
    rve = fftmre.lattice("sc", 0.2, 6)
    mats = list(fftmre.paper_materials())
    for bad in ([1.0, 0.9], [0.9, 0.95], []):
        with pytest.raises(ValueError, match="stretches"):
            held_field_response(rve, mats, 0.03, bad)
    with pytest.raises(ValueError, match="axis"):
        held_field_response(rve, mats, 0.03, [0.9], axis=3)


def _cell():
    matrix, particle = fftmre.paper_materials()
    return fftmre.lattice("sc", 0.2, 6), matrix, particle.with_(mu=100.0 * matrix.mu)


def test_the_curves_zero_is_the_stress_free_magnetostriction():
    """The stable zero of P33(F33) at a held 30 mT is the state a stress-free solve at 30 mT reaches
    (relaxed: the viscous matrix's branch dropped, compared with the elastic matrix), to the
    interpolation error of the samples around it."""
    rve, matrix, particle = _cell()
    b = 0.03
    direct = fftmre.solve(rve, [matrix.with_(mu_v=0.0), particle],
                          [fftmre.Step(F=[[X, X, X], [0, X, X], [0, 0, X]], P=[[0, 0, 0], [X, 0, 0], [X, X, 0]],
                                       duration=1.0, increments=2, b=[0.0, 0.0, b])], tol=1e-8)
    F33 = float(direct.F[-1][2, 2])
    assert F33 < 0.99  # the field contracts the cell along itself
    shrink = 1.0 - F33
    curve = held_field_response(rve, [matrix, particle], b, [1 - 0.8 * shrink, 1 - 1.2 * shrink], tol=1e-8)
    assert curve.complete and "viscosity" not in " ".join(curve.result.info["physics"])
    assert curve.stress[0] > 0  # held at rest the field needs a tension
    assert np.all(curve.stiffness > 0)
    assert curve.verdict == "stable"
    # linear interpolation between samples 20 % of the contraction on either side: 1.25e-3 of it measured
    assert abs(curve.stress_free_stretch - F33) < 2e-3 * shrink
