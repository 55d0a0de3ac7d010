"""The pressure-jump term of "fe" with mixed incompressibility (fftmre/discretization/fe/pressure_jumps.py):
its algebra, its tangent, its preconditioner block, and what it does and does not change in a solve."""
import warnings

import numpy as np
import pytest

import fftmre
from fftmre import Material, Step
from fftmre.cell import DEFAULT_DELTA, STAB_PENALTY, build_cell_problem
from fftmre.discretization.fe.pressure_jumps import face_jumps, face_weights

pytestmark = pytest.mark.filterwarnings("ignore:.*voxelised volume fraction")

UNIAXIAL = dict(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.98]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                increments=1)


def _dense_jumps(w):
    """G assembled face by face (the definition), for a small grid."""
    shape = w.shape[1:]
    n = int(np.prod(shape))
    idx = np.arange(n).reshape(shape)
    G = np.zeros((n, n))
    for a in range(3):
        nb = np.roll(idx, -1, axis=a).ravel()
        for v, m, c in zip(idx.ravel(), nb, w[a].ravel()):
            G[v, v] += c
            G[m, m] += c
            G[v, m] -= c
            G[m, v] -= c
    return G


def test_face_term_is_the_symmetric_semidefinite_face_laplacian_blind_to_phasewise_constants():
    rng = np.random.default_rng(4)
    shape = (4, 5, 3)
    label = rng.integers(-1, 2, size=shape)  # two phases and voxels without a pressure unknown
    c = np.where(label == 0, 0.02, 0.5)
    w = face_weights(label, c)
    # a face carries a weight exactly when both its voxels have one label >= 0
    for a in range(3):
        same = (label >= 0) & (label == np.roll(label, -1, axis=a))
        assert np.array_equal(w[a] > 0, same)
    G = _dense_jumps(w)
    p = rng.standard_normal(shape)
    out = np.empty(shape)
    face_jumps(w, p, out)
    assert np.allclose(out.ravel(), G @ p.ravel(), rtol=0, atol=1e-13)
    assert np.allclose(G, G.T) and np.linalg.eigvalsh(G).min() > -1e-12
    # a pressure constant in each phase (any values where no pressure is an unknown) has no jump
    q = np.where(label == 0, 3.0, np.where(label == 1, -7.0, rng.standard_normal(shape)))
    face_jumps(w, q, out)
    assert np.abs(out).max() == 0.0


def test_preconditioner_block_inverts_the_term_on_a_homogeneous_matrix():
    """On one incompressible phase with a uniform diagonal scaling d the pressure block is exactly
    (1/d + G)^-1 (the Fourier multiplier 1 / (1/d + c g(k)))."""
    pb = build_cell_problem(np.zeros((8, 6, 4), np.int64), np.ones(3) * 1e-3, [Material(mu=1e3)])
    jumps = pb.jumps
    assert jumps is not None and jumps.fourier.all() and pb.jumps_delta == DEFAULT_DELTA
    d = pb.precond.pdiag
    r = np.random.default_rng(1).standard_normal(pb.nv)
    z = np.empty(pb.nv)
    jumps.precondition(r, z, d)
    Gz = np.empty(pb.nv)
    jumps.apply(z, Gz)
    assert np.allclose(z / d + Gz, r, rtol=0, atol=1e-12 * np.abs(r).max())


def test_newton_operator_matches_finite_differences_of_the_residual():
    """SC 20 % at contrast 10 (both phases stabilised), at a deformed state with a random pressure
    field: the operator's action is the directional derivative of the residual."""
    rve = fftmre.lattice("sc", 0.2, 6)
    pb = build_cell_problem(rve.phase, rve.size, [Material(mu=1.0), Material(mu=10.0)])
    assert pb.jumps is not None and (pb.jumps.label >= 0).all()
    free = np.zeros((3, 3), bool)
    free[0, 0] = free[1, 1] = True
    pb.set_control(free, np.zeros((3, 3)))
    rng = np.random.default_rng(2)
    h = min(pb.grid.voxel_size)
    u0 = 0.02 * h * rng.standard_normal(pb.u.shape)
    p0 = 0.3 * rng.standard_normal(pb.nv)
    F0 = np.diag([0.97 ** -0.5, 0.97 ** -0.5, 0.97])
    x = rng.standard_normal(pb.size)
    s = pb.slices
    du = 0.01 * h * x[s[0]].reshape(u0.shape)
    x[s[0]] = du.ravel()
    dF = np.zeros(9)
    dF[pb.free_idx] = x[s[2]] * 1e-2
    x[s[2]] *= 1e-2

    def residual(e):
        return pb.evaluate(u0 + e * du, p0 + e * x[s[1]], F0 + e * dF.reshape(3, 3))[0].copy()

    eps = 1e-6
    fd = (residual(eps) - residual(-eps)) / (2 * eps)
    pb.u[...], pb.p[...], pb.Fbar = u0, p0, F0  # the operator linearizes at the problem's state
    pb.evaluate(pb.u, pb.p, pb.Fbar)
    Ax = pb.apply(x)
    assert np.abs(fd - Ax).max() < 1e-6 * np.abs(Ax).max()
    # and the pressure rows carry the term: -dJ - G dp
    Gdp = np.empty(pb.nv)
    pb.jumps.apply(x[s[1]], Gdp)
    assert np.abs(Gdp).max() > 1e-3 * np.abs(Ax[s[1]]).max()


def _sc(n, contrast, **kw):
    mats = [fftmre.paper_materials()[0].with_(mu_v=0.0)]
    mats.append(Material(mu=contrast * mats[0].mu))
    return fftmre.solve(fftmre.lattice("sc", 0.2, n), mats, Step(**UNIAXIAL), threads=1, tol=1e-10, **kw)


def test_answer_does_not_depend_on_the_penalty():
    """With stabilised pressures the augmentation is fftmre's fixed STAB_PENALTY, not the user's: SC 20 %
    at 8e7 (rigid particles), 2 % compression, the same P33 at penalty 10 and 1000 to round-off. (Plain
    Q1-P0: also equal, because J = 1 there; the jump term's J - 1 = -G p would bring a user's gamma into
    the answer, 1.2 % at 12^3 from 10 to 1000.)"""
    a, b = _sc(8, 7.94e7, penalty=10.0), _sc(8, 7.94e7, penalty=1000.0)
    assert a.info["pressure_stabilisation"] == DEFAULT_DELTA and a.info["penalty"] == STAB_PENALTY
    assert abs(a.P[-1][2, 2] / b.P[-1][2, 2] - 1.0) < 1e-10


def test_each_phase_region_keeps_its_volume_while_local_j_relaxes():
    """The discrete incompressibility is J - 1 = -G p: its sum over each connected stabilised region
    vanishes (G's rows sum to zero), so the matrix keeps its volume exactly while single voxels change
    theirs by O(delta); with plain pressures every voxel has J = 1."""
    stab = _sc(8, 10.0, fields=True)
    plain = _sc(8, 10.0, fields=True, pressure_stabilisation=0)
    J, phase = stab.fields["J"], stab.fields["phase"]
    for ph in (0, 1):
        assert abs(J[phase == ph].mean() - 1.0) < 1e-9
    assert np.abs(J - 1.0).max() > 1e-5
    assert np.abs(plain.fields["J"] - 1.0).max() < 1e-6
    # the local relaxation is O(delta / mu) times the pressure jumps: the stress moves by O(h), here 0.5 %
    shift = stab.P[-1][2, 2] / plain.P[-1][2, 2] - 1.0
    assert 0.0 < -shift < 0.05


def test_laminate_answer_is_unchanged():
    """Layers of two incompressible phases (contrast 10, both stabilised) sheared along the layers:
    the pressure is uniform in each layer, no face term acts, the stress is plain Q1-P0's."""
    phase = np.zeros((4, 4, 8), np.int64)
    phase[:, :, 4:] = 1
    rve = fftmre.RVE(phase=phase, size=np.ones(3) * 1e-3)
    mats = [Material(mu=1e3), Material(mu=1e4)]
    step = Step(F=[[1, 0, 0.1], [0, 1, 0], [0, 0, 1]], P=[["x"] * 3] * 3, increments=1)
    a = fftmre.solve(rve, mats, step, tol=1e-10, threads=1)
    b = fftmre.solve(rve, mats, step, tol=1e-10, threads=1, pressure_stabilisation=0)
    assert a.info["pressure_stabilisation"] == DEFAULT_DELTA and b.info["pressure_stabilisation"] == 0.0
    assert np.allclose(a.P[-1], b.P[-1], rtol=0, atol=1e-9 * np.abs(b.P[-1]).max())


def test_pressure_stabilisation_option_is_checked():
    rve = fftmre.lattice("sc", 0.2, 6)
    mats = [Material(mu=1.0), Material(mu=10.0)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert fftmre.solve(rve, mats, Step(**UNIAXIAL), discretization="fourier").info["pressure_stabilisation"] == 0.0
        with pytest.raises(ValueError, match="pressure_stabilisation > 0 needs discretization 'fe'"):
            fftmre.solve(rve, mats, Step(**UNIAXIAL), discretization="fourier", pressure_stabilisation=0.01)
