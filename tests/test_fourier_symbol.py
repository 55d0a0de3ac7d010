"""The "fourier" scheme's symbols, and the real symbol of its Nyquist lines (docs/physics.md 8.2)."""
import numpy as np
import pytest

from fftmre.discretization import make_discretization
from fftmre.discretization.fourier import FourierCollocation
from fftmre.grid import Grid
from fftmre.preconditioner import invert_hermitian3, reference_stiffness

SHAPES = [(10, 10, 10), (8, 6, 4), (2, 2, 8), (9, 7, 5), (6, 5, 4)]


def _disc(shape, size=None):
    grid = Grid(shape, size=size, planner="estimate") if size else Grid(shape, planner="estimate")
    return make_discretization("fourier", grid)


@pytest.mark.parametrize("shape", SHAPES)
def test_gradient_is_the_symbol_and_the_divergence_its_transpose(shape):
    d = _disc(shape)
    rng = np.random.default_rng(1)
    u = rng.standard_normal((3,) + shape)
    F = np.empty((u[0].size, 1, 3, 3))
    d.gradient(u, F)
    D = d.symbols()[0]
    Fh = np.einsum("i...,j...->ij...", np.fft.rfftn(u, axes=(1, 2, 3)), D)
    expected = np.fft.irfftn(Fh, s=shape, axes=(2, 3, 4))
    got = F[:, 0].reshape(shape + (3, 3)).transpose(3, 4, 0, 1, 2)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * np.abs(expected).max())
    P = rng.standard_normal(F.shape)
    div = np.empty((3,) + shape)
    d.divergence(P, div)
    assert np.sum(F * P) == pytest.approx(np.sum(u * div), rel=1e-12)


@pytest.mark.parametrize("symbol", ["real", "zero"])
def test_nyquist_line_mode_is_a_layer_pattern(monkeypatch, symbol):
    """u = a (-1)^(i_d) on an even axis d has the gradient (pi / h_d) a (x) e_d (-1)^(i_d) with the
    real symbol, and none with the zero one; a mode on a Nyquist plane that also varies along
    another axis keeps the common symbol (no component along d)."""
    monkeypatch.setattr(FourierCollocation, "nyquist_symbol", symbol)
    shape, size = (8, 6, 5), (2.0, 3.0, 1.0)
    d = _disc(shape, size)
    h = np.array(size) / np.array(shape)
    a = np.array([0.3, -1.1, 0.7])
    idx = np.indices(shape)
    for axis in (0, 1):
        sign = (-1.0) ** idx[axis]
        u = a[:, None, None, None] * sign
        F = np.empty((sign.size, 1, 3, 3))
        d.gradient(u, F)
        expected = np.zeros(shape + (3, 3))
        if symbol == "real":
            expected[..., :, axis] = np.pi / h[axis] * a * sign[..., None]
        np.testing.assert_allclose(F[:, 0].reshape(shape + (3, 3)), expected, rtol=0, atol=1e-12)
    # the Nyquist frequency of axis 0 times a smooth wave along axis 1: only the axis-1 derivative
    k = 2 * np.pi / size[1]
    x1 = (idx[1] + 0.5) * h[1]
    u = np.zeros((3,) + shape)
    u[2] = (-1.0) ** idx[0] * np.sin(k * x1)
    F = np.empty((u[0].size, 1, 3, 3))
    d.gradient(u, F)
    F = F[:, 0].reshape(shape + (3, 3))
    np.testing.assert_allclose(F[..., 2, 1], (-1.0) ** idx[0] * k * np.cos(k * x1), rtol=0, atol=1e-12)
    assert np.abs(F[..., 2, 0]).max() < 1e-12


@pytest.mark.parametrize("shape", [(8, 6, 4), (2, 2, 8), (9, 7, 5)])
def test_closed_form_reference_inverse_matches_the_dense_one(shape):
    """The isotropic reference inverse the Fourier scheme applies by formula equals the inverse of
    K0 = sum w D^H C0 D built from its symbols, Nyquist lines included."""
    from fftmre.preconditioner import apply_isotropic_fourier, apply_isotropic_nyquist_lines
    d = _disc(shape)
    mu0, lam0 = 1.3, 2.0
    K0 = reference_stiffness(d.symbols(), d.weights, mu0, lam0)
    Kinv = invert_hermitian3(K0)
    Kinv[:, :, 0, 0, 0] = 0.0
    rng = np.random.default_rng(2)
    x = rng.standard_normal((3,) + d.grid.cshape) + 1j * rng.standard_normal((3,) + d.grid.cshape)
    expected = np.einsum("ij...,j...->i...", Kinv, x)
    out = np.empty_like(x)
    apply_isotropic_fourier(*d._xi, mu0, mu0 + lam0, x.view(np.float64), out.view(np.float64))
    apply_isotropic_nyquist_lines(d._nyq_lines, d._nyq_sigma, mu0, mu0 + lam0, x.view(np.float64),
                                  out.view(np.float64))
    out[:, 0, 0, 0] = 0.0
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-12 * np.abs(expected).max())
