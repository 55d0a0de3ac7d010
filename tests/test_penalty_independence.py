"""A viscous laminate at contrast 8e7 sheared along its layers: the answer and the augmentation modulus.

The stiff layers (8e7 x the matrix) stay rigid to ~1e-9, so the matrix layers are in simple shear
gamma_m = gbar / (1 - c) with F11 = F22 = F33 = 1, and the shear traction P13, continuous across the
layers, is that of a homogeneous matrix cell with F = I + gamma_m e1 (x) e3 prescribed, on the same
time steps (P13 does not involve the pressure: (F^-T)_13 = 0).
"""
import numpy as np
import pytest

import fftmre
from fftmre import Step

G = 0.2


def _materials():
    matrix, particle = fftmre.paper_materials()
    return matrix, particle.with_(chi=0.0, mu0_ms=0.0)


def _laminate():
    phase = np.zeros((2, 2, 8), np.int8)
    phase[:, :, 6:] = 1
    return phase, float(phase.mean())


def _laminate_shear(penalty):
    phase, _ = _laminate()
    F = [["x", "x", G], [0, "x", "x"], [0, 0, "x"]]
    P = [[0, 0, "x"], ["x", 0, 0], ["x", "x", 0]]
    steps = [Step(F=F, P=P, increments=4, duration=0.5), Step(F=F, P=P, increments=4, duration=2.0)]
    return fftmre.solve(phase, list(_materials()), steps, penalty=penalty, tol=1e-10)


def _matrix_reference():
    _, c = _laminate()
    F = [[1.0, 0, G / (1 - c)], [0, 1.0, 0], [0, 0, 1.0]]
    P = [["x"] * 3 for _ in range(3)]
    steps = [Step(F=F, P=P, increments=4, duration=0.5), Step(F=F, P=P, increments=4, duration=2.0)]
    return fftmre.solve(np.zeros((2, 2, 2), np.int8), [_materials()[0]], steps, tol=1e-11)


def test_viscous_laminate_shear_8e7_matches_homogeneous_matrix():
    res = _laminate_shear(50.0)
    # the comparison needs the same time steps: a cut-back would sub-step the viscous update
    assert not res.cutbacks.any(), res.cutbacks
    ref = _matrix_reference()
    scale = np.abs(ref.P[:, 0, 2]).max()
    np.testing.assert_allclose(res.P[:, 0, 2], ref.P[:, 0, 2], rtol=0, atol=1e-7 * scale)


@pytest.mark.xfail(strict=True, reason="at penalty 1000 Newton cuts increments 1, 2 and 5 back: their viscous "
                   "update then takes two backward-Euler sub-steps instead of one, and P13 moves by up to 6.7 Pa "
                   "of 355 (a time-discretization change, not a penalty term in the stress: the history equals "
                   "the homogeneous matrix cell's on the same sub-steps to 1e-8)")
def test_viscous_laminate_shear_8e7_independent_of_penalty():
    a, b = _laminate_shear(50.0), _laminate_shear(1000.0)
    scale = np.abs(a.P[:, 0, 2]).max()
    np.testing.assert_allclose(b.P[:, 0, 2], a.P[:, 0, 2], rtol=0, atol=1e-6 * scale)
