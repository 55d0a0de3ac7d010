"""Q1-P0's spurious pressure modes (plane checkerboards) and the filter that takes them out of the
pressure block (fftmre.discretization.fe.pressure_filter.SpuriousPressureFilter)."""
import warnings

import numpy as np
import pytest

import fftmre
from fftmre import Material
from fftmre.discretization import make_discretization
from fftmre.grid import Grid
from fftmre.materials.model import MechanicsModel
from fftmre.discretization.fe.pressure_filter import SpuriousPressureFilter
from fftmre.preconditioner import MechanicalPreconditioner
from fftmre.solver.increment import CellProblem


def _plane_checkerboards(shape):
    """Dense basis of the spurious family: one column per grid plane (3 orientations)."""
    n1, n2, n3 = shape
    i, j, k = np.meshgrid(*(np.arange(n) for n in shape), indexing="ij")
    cols = []
    for kk in range(n3):
        cols.append(np.where(k == kk, (-1.0) ** (i + j), 0.0).ravel())
    for jj in range(n2):
        cols.append(np.where(j == jj, (-1.0) ** (i + k), 0.0).ravel())
    for ii in range(n1):
        cols.append(np.where(i == ii, (-1.0) ** (j + k), 0.0).ravel())
    return np.array(cols).T


def _problem(phase, pressure_filter):
    mats = [Material(mu=1.0), Material(mu=1e3)]
    disc = make_discretization("fe", Grid(phase.shape, planner="estimate"))
    model = MechanicsModel(mats, phase, disc.nq, disc.weights, 1.0, penalty=50.0)
    pre = MechanicalPreconditioner(disc, 1.0, model.ref_modulus * model.incompressible_mask, lam0=-2.0 / 3.0,
                                   gamma0=50.0)
    pb = CellProblem(disc, model, pre, mixed=True, pressure_filter=pressure_filter)
    pb.set_control(np.zeros((3, 3), bool), np.zeros((3, 3)))
    return pb


def test_plane_checkerboards_exert_no_nodal_force_at_rest_and_some_when_deformed():
    rve = fftmre.lattice("sc", 0.2, 8)
    pb = _problem(rve.phase, False)
    pb.evaluate(pb.u, pb.p, np.eye(3))
    s = pb.slices
    V = _plane_checkerboards(rve.phase.shape)
    x = np.zeros(pb.size)
    x[s[1]] = V[:, 3] + 0.5 * V[:, 8 + 5] - V[:, 16 + 2]
    f = pb.apply(x)[s[0]].copy()
    x2 = np.zeros(pb.size)
    x2[s[1]] = np.random.default_rng(0).standard_normal(pb.nv)  # a generic pressure does push
    g = pb.apply(x2)[s[0]].copy()
    assert np.isfinite(f).all() and np.abs(f).max() < 1e-12 * np.abs(g).max()
    # a deformed cell: B^T is no longer blind to them (that is what makes them near-null modes)
    rng = np.random.default_rng(1)
    pb.u[...] = 0.002 * rng.standard_normal(pb.u.shape)  # unit cell: about 2 % strain per voxel
    pb.evaluate(pb.u, pb.p, np.diag([1.05, 1.0, 1 / 1.05]))
    assert np.abs(pb.apply(x)[s[0]]).max() > 1e-3 * np.abs(pb.apply(x2)[s[0]]).max()


@pytest.mark.parametrize("shape, excluded", [((6, 4, 8), 0), ((4, 5, 6), 0), ((6, 4, 8), 7)])
def test_filter_equals_the_dense_d_weighted_projection(shape, excluded):
    rng = np.random.default_rng(2)
    N = int(np.prod(shape))
    D = rng.uniform(0.1, 1e4, N)  # a particle's scale beside the matrix's
    exclude = np.zeros(N, bool)
    exclude[rng.choice(N, excluded, replace=False)] = True
    f = SpuriousPressureFilter(shape, exclude=exclude.reshape(shape))
    V = _plane_checkerboards(shape)
    even = [n % 2 == 0 for n in shape]
    keep = np.concatenate([np.full(shape[2], even[0] and even[1]), np.full(shape[1], even[0] and even[2]),
                           np.full(shape[0], even[1] and even[2])])
    V = V[:, keep] * ~exclude[:, None]
    Mp = np.diag(D) - V @ np.linalg.pinv(V.T @ (V / D[:, None])) @ V.T
    r = rng.standard_normal(N)
    z = D * r
    f.correct(D, r, z)
    assert np.allclose(z, Mp @ r, rtol=0, atol=1e-10 * np.abs(Mp @ r).max())
    assert np.abs(Mp - Mp.T).max() < 1e-9 * D.max()
    assert np.linalg.eigvalsh(Mp).min() > -1e-9 * D.max()  # positive semi-definite
    assert np.abs(Mp @ (V / D[:, None])).max() < 1e-9 * D.max()  # blind to D^-1 V
    e = f.controlled(D, r)
    assert np.abs(V.T @ e).max() < 1e-10 * np.abs(r).sum()  # nothing left along V
    assert np.allclose(Mp @ e, Mp @ r, atol=1e-8 * np.abs(Mp @ r).max())  # same preconditioned residual


def test_odd_axes_pairs_have_no_modes():
    assert not SpuriousPressureFilter.applies((5, 7, 6))  # every plane has an odd axis
    assert SpuriousPressureFilter.applies((5, 4, 6))


def _lattice_compression(pressure_filter):
    """SC 20 % at the paper's contrast, 20 % compression in 4 increments, with the particle split."""
    from bench import cases
    rve, mats, steps, opts = cases.case("contrast8e7_sc_20", "quick")
    # the filter's own effect: without the predictor, which cuts both counts (4819 against 6736)
    opts = dict(opts, pressure_filter=pressure_filter, particle_split=True, threads=1, predictor="none",
                pressure_stabilisation=0)
    return fftmre.solve(rve, mats, steps, **opts)


def test_filter_halves_the_krylov_work_of_a_real_contrast_lattice_and_keeps_its_answer():
    on = _lattice_compression(True)
    off = _lattice_compression(False)
    assert on.converged and off.converged
    assert on.krylov_iterations.sum() < 0.7 * off.krylov_iterations.sum()
    # the same stress to the solver's tolerance (1e-7 on equilibrium; the split runs differ by 1e-6)
    assert abs(on.P[-1][2, 2] / off.P[-1][2, 2] - 1.0) < 1e-5
    assert on.max_J_error[-1] <= 1e-6
    assert len(on.info["max_J_raw"]) == len(on.time)


def _locked_draw(pressure_filter):
    """12^3, 4 spheres at contrast 1e3 whose sub-voxel gaps lock 26 matrix voxels; 5 % compression."""
    from bench import cases
    rve = fftmre.random_spheres(12, 4, 0.2, min_gap=0.3, seed=3)
    assert cases.locked_voxels(rve) == 26
    mats = [Material(mu=1.0), Material(mu=1e3)]
    steps = [fftmre.Step(F=[["x", 0, 0], [0, "x", 0], [0, 0, 0.95]], P=[[0, "x", "x"], ["x", 0, "x"], ["x", "x", "x"]],
                         duration=1.0, increments=1)]
    return fftmre.solve(rve, mats, steps, tol=1e-7, max_newton=25, max_krylov=3000, max_cutbacks=0,
                        pressure_filter=pressure_filter, threads=1, pressure_stabilisation=0)


def test_filter_leaves_locked_voxels_alone_and_converges_a_random_draw_faster():
    on = _locked_draw(True)
    off = _locked_draw(False)
    assert on.krylov_iterations.sum() < 0.3 * off.krylov_iterations.sum()
    # a different discrete constraint set: the stress moves by well under the voxel resolution's error
    assert abs(on.P[-1][2, 2] / off.P[-1][2, 2] - 1.0) < 1e-2
    assert on.max_J_error[-1] <= 1e-6 and off.max_J_error[-1] <= 1e-6
    assert on.info["max_J_raw"][-1] > on.max_J_error[-1]  # the plane checkerboards of J it leaves free


def test_pressure_filter_option_is_checked():
    rve = fftmre.lattice("sc", 0.2, 8)
    mats = [Material(mu=1.0), Material(mu=10.0)]
    steps = [fftmre.Step(F=[["x", 0, 0], [0, "x", 0], [0, 0, 0.99]], P=[[0, "x", "x"], ["x", 0, "x"], ["x", "x", "x"]],
                         duration=1.0, increments=1)]
    with pytest.raises(ValueError, match="pressure_filter"):
        fftmre.solve(rve, mats, steps, pressure_filter="yes")
    with pytest.raises(ValueError, match="pressure_filter=True needs"):
        fftmre.solve(rve, mats, steps, pressure_filter=True, discretization="fourier")


def test_auto_uses_the_filter_exactly_where_it_applies():
    """"auto": on for fe / mixed / all incompressible / an even axis pair with unstabilised pressures,
    off elsewhere; off and on reach the same lattice stress. The default stabilises the pressures
    (fe / mixed), and then the filter is off: the plane checkerboards are no null modes."""
    mats = [Material(mu=1.0), Material(mu=10.0)]
    steps = [fftmre.Step(F=[["x", 0, 0], [0, "x", 0], [0, 0, 0.99]], P=[[0, "x", "x"], ["x", 0, "x"], ["x", "x", "x"]],
                         duration=1.0, increments=1)]

    def used(rve, materials=mats, **kw):
        kw.setdefault("pressure_stabilisation", 0)
        r = fftmre.solve(rve, materials, steps, threads=1, planner="estimate", **kw)
        return r.info["pressure_filter"], r

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        even, odd = fftmre.lattice("sc", 0.2, 6), fftmre.lattice("sc", 0.2, 5)
    on, r_on = used(even)
    assert on
    off, r_off = used(even, pressure_filter=False)
    assert not off
    assert r_on.P[-1][2, 2] == pytest.approx(r_off.P[-1][2, 2], rel=1e-6)
    assert not used(odd)[0]  # no even pair of axes: no plane checkerboard modes
    assert not used(even, discretization="fourier")[0]
    assert not used(even, incompressibility="penalty")[0]
    assert not used(even, [Material(mu=1.0), Material(mu=10.0, kappa=100.0)])[0]
    assert not used(even, pressure_stabilisation="auto")[0]
    with pytest.raises(ValueError, match="no pressure stabilisation"):
        used(even, pressure_filter=True, pressure_stabilisation="auto")
